//! Best-of-N rollouts of a slow policy, ranked by the plan's ADE against the expert's future:
//! the search behind the latent student's τ⁺ (Fast-ThinkAct Eq. 3, `latent::teacher`) and
//! π_s's self-training (`train::self_train`). Rollout 0 is greedy, the others sampled; a
//! rollout whose output does not parse into a plan of the right length is skipped.

use crate::api::{DecodeOptions, Mode, PolicyError};
use crate::inputs::Prepared;
use crate::vla::micro_vla::MicroVla;
use gvla_core::Waypoint;

/// How many rollouts, how they are sampled.
#[derive(Debug, Clone, Copy)]
pub(crate) struct RolloutSpec {
    /// Rollouts per decision (at least 1: the greedy one).
    pub n: usize,
    /// Sampling temperature of rollouts 1..n.
    pub temperature: f64,
    /// Rollout `k` samples with `seed + k`.
    pub seed: u64,
    /// Sample the chain only and decode its plan greedily (`DecodeOptions::greedy_actions`).
    pub greedy_actions: bool,
}

/// A row's best (or worst) rollout so far: its plan ADE and its thought tokens.
pub(crate) type Ranked = Option<(f64, Vec<u32>)>;

/// Rollouts of one chunk, per row.
pub(crate) struct Rollouts {
    pub best: Vec<Ranked>,
    pub worst: Vec<Ranked>,
    /// The greedy rollout's plan ADE, where it parsed.
    pub greedy: Vec<Option<f64>>,
}

/// The best and worst parsed rollout of each row by plan ADE, and the greedy one's ADE.
pub(crate) fn best_rollouts(
    policy: &MicroVla,
    refs: &[&Prepared],
    future: &[Vec<Waypoint>],
    spec: RolloutSpec,
) -> Result<Rollouts, PolicyError> {
    let mut best: Vec<Ranked> = vec![None; refs.len()];
    let mut worst: Vec<Ranked> = vec![None; refs.len()];
    let mut greedy = vec![None; refs.len()];
    for n in 0..spec.n.max(1) {
        let opts = DecodeOptions {
            temperature: if n == 0 { 0.0 } else { spec.temperature },
            seed: spec.seed.wrapping_add(n as u64),
            greedy_actions: spec.greedy_actions,
            ..DecodeOptions::default()
        };
        let g = policy.generate(refs, Mode::Slow, &opts)?;
        for (i, row) in g.rows.iter().enumerate() {
            let plan = policy.row_waypoints(row, refs[i]);
            let Some(a) = plan.and_then(|w| gvla_core::ade(&w, &future[i])) else {
                continue;
            };
            if n == 0 {
                greedy[i] = Some(a);
            }
            if best[i].as_ref().is_none_or(|(b, _)| a < *b) {
                best[i] = Some((a, row.thought.clone()));
            }
            if worst[i].as_ref().is_none_or(|(w, _)| a > *w) {
                worst[i] = Some((a, row.thought.clone()));
            }
        }
    }
    Ok(Rollouts {
        best,
        worst,
        greedy,
    })
}
