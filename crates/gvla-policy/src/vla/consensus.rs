//! Self-consistency of the slow mode (issue 9: a slow policy worth calling): π_s writes
//! `samples` chains of thought for one decision — the first greedy, the others sampled at
//! `temperature` — each followed by its greedy plan (`DecodeOptions::greedy_actions`), and
//! answers with their combination: the mean plan (default) or the medoid (the sample plan
//! nearest all others). The reasoning returned is the chain whose own plan is nearest the
//! answer.
//!
//! Why: π_s's plan follows its chain, and its chains vary (on the slow decisions of the full
//! demo's reasoner mix, the best of four sampled chains' greedy plans has a mean ADE of 2.84 m
//! against the greedy chain's 4.24 m; docs/policy.md). One greedy chain is one draw from that
//! spread; the mean over several is the plan π_s expects under its own reasoning. All samples of a decision decode
//! in one batch of rows (the shared-weight row step), so K chains cost well under K single
//! calls; every generated token is counted in the plan's token counts, and every latency
//! reported is measured with them.
//!
//! Only a deterministic call (`temperature` 0) is a consensus call; a sampling call (the
//! rollouts of self-training and of the latent teacher) draws the one chain it asks for.

use crate::api::{DecodeOptions, Mode, PlanOutput, PolicyError, StageTimings, TokenCounts};
use crate::inputs::Prepared;
use crate::vla::decode::RowOut;
use crate::vla::micro_vla::MicroVla;
use gvla_core::Waypoint;
use serde::{Deserialize, Serialize};

/// How a sample set becomes one plan.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum Combine {
    /// Waypoint-wise mean of the sample plans.
    #[default]
    Mean,
    /// The sample plan with the least total ADE to the others (a plan π_s wrote; safer
    /// where the samples split between two manoeuvres).
    Medoid,
}

/// The slow mode's decoding: one greedy chain (`samples` 1, the paper's π_s), or several.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Consensus {
    /// Chains per slow decision (the first greedy); 1 = one greedy chain.
    pub samples: usize,
    /// Sampling temperature of the chains after the first.
    pub temperature: f64,
    pub combine: Combine,
}

impl Default for Consensus {
    fn default() -> Self {
        Self {
            samples: 1,
            temperature: 1.0,
            combine: Combine::Mean,
        }
    }
}

impl Consensus {
    /// How many samples (decode rows) a call with `opts` in `mode` makes.
    pub(crate) fn rows(&self, mode: Mode, opts: &DecodeOptions) -> usize {
        if mode == Mode::Slow && opts.temperature == 0.0 {
            self.samples.max(1)
        } else {
            1
        }
    }

    /// The options of each sample a call with `opts` makes: `samples` of them for a
    /// deterministic slow call (the first the call itself, the rest sampled chains with
    /// greedy plans), else the call alone.
    pub(crate) fn sample_options(&self, mode: Mode, opts: &DecodeOptions) -> Vec<DecodeOptions> {
        let k = self.rows(mode, opts);
        let mut out = vec![opts.clone()];
        out.extend((1..k).map(|s| DecodeOptions {
            temperature: self.temperature,
            seed: opts.seed ^ (0xC0_5E45 + s as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15),
            greedy_actions: true,
            ..opts.clone()
        }));
        out
    }
}

/// The answer of a consensus call from its samples' rows: a missed deadline fails the call;
/// where no sample parses, the first sample's error is the call's.
pub(crate) fn combine(
    vla: &MicroVla,
    rows: Vec<Result<RowOut, PolicyError>>,
    item: &Prepared,
    embedding: &[f32],
    timings: StageTimings,
) -> Result<PlanOutput, PolicyError> {
    let mut plans = Vec::with_capacity(rows.len());
    let mut first_err = None;
    let mut tokens = TokenCounts::default();
    for row in rows {
        let row = row?;
        tokens.reasoning += row.thought.len() + 1;
        tokens.action += row.codes.len();
        match vla.to_plan(&row, item, Mode::Slow, embedding.to_vec(), timings) {
            Ok(p) => plans.push(p),
            Err(e) => {
                first_err.get_or_insert(e);
            }
        }
    }
    if plans.is_empty() {
        return Err(first_err.unwrap_or(PolicyError::Model("no consensus samples".into())));
    }
    let sets: Vec<&[Waypoint]> = plans.iter().map(|p| p.waypoints.as_slice()).collect();
    let waypoints = match vla.meta.consensus.combine {
        Combine::Mean => mean_plan(&sets),
        Combine::Medoid => sets[medoid(&sets)].to_vec(),
    };
    let nearest = nearest(&sets, &waypoints);
    let mut out = plans.swap_remove(nearest);
    tokens.prompt = out.tokens.prompt;
    out.tokens = tokens;
    out.waypoints = waypoints;
    Ok(out)
}

/// Waypoint-wise mean of plans of one length.
fn mean_plan(sets: &[&[Waypoint]]) -> Vec<Waypoint> {
    let n = sets.len().max(1) as f64;
    let len = sets.first().map_or(0, |s| s.len());
    (0..len)
        .map(|t| {
            let sum = |f: fn(&Waypoint) -> f64| sets.iter().map(|s| f(&s[t])).sum::<f64>() / n;
            Waypoint {
                dx: sum(|w| w.dx),
                dy: sum(|w| w.dy),
                dtheta: sum(|w| w.dtheta),
            }
        })
        .collect()
}

/// ADE between two plans (`f64::INFINITY` where they cannot be compared).
fn dist(a: &[Waypoint], b: &[Waypoint]) -> f64 {
    gvla_core::ade(a, b).unwrap_or(f64::INFINITY)
}

/// The plan with the least total ADE to the others (the first on a tie).
fn medoid(sets: &[&[Waypoint]]) -> usize {
    let cost = |i: usize| sets.iter().map(|s| dist(sets[i], s)).sum::<f64>();
    (0..sets.len())
        .min_by(|&a, &b| cost(a).total_cmp(&cost(b)))
        .unwrap_or(0)
}

/// The plan nearest `target` (the first on a tie).
fn nearest(sets: &[&[Waypoint]], target: &[Waypoint]) -> usize {
    (0..sets.len())
        .min_by(|&a, &b| dist(sets[a], target).total_cmp(&dist(sets[b], target)))
        .unwrap_or(0)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn plan(dx: &[f64]) -> Vec<Waypoint> {
        dx.iter()
            .map(|&x| Waypoint {
                dx: x,
                dy: 0.5 * x,
                dtheta: 0.0,
            })
            .collect()
    }

    #[test]
    fn the_mean_medoid_and_nearest_plan_are_the_textbook_ones() {
        let (a, b, c) = (plan(&[1.0, 2.0]), plan(&[3.0, 4.0]), plan(&[8.0, 9.0]));
        let sets: Vec<&[Waypoint]> = vec![&a, &b, &c];
        let m = mean_plan(&sets);
        assert!((m[0].dx - 4.0).abs() < 1e-12 && (m[1].dx - 5.0).abs() < 1e-12);
        assert!((m[1].dy - 2.5).abs() < 1e-12);
        // b is 2.24 m from a and 5.59 m from c: the least total distance.
        assert_eq!(medoid(&sets), 1);
        assert_eq!(nearest(&sets, &m), 1);
        assert_eq!(nearest(&sets, &plan(&[0.0, 1.0])), 0);
    }

    #[test]
    fn only_deterministic_slow_calls_take_several_samples() {
        let c = Consensus {
            samples: 4,
            ..Consensus::default()
        };
        let greedy = DecodeOptions::default();
        let sampled = DecodeOptions {
            temperature: 0.8,
            ..DecodeOptions::default()
        };
        assert_eq!(c.sample_options(Mode::Slow, &greedy).len(), 4);
        assert_eq!(c.sample_options(Mode::Fast, &greedy).len(), 1);
        assert_eq!(c.sample_options(Mode::Slow, &sampled).len(), 1);
        let o = c.sample_options(Mode::Slow, &greedy);
        assert_eq!(o[0].temperature, 0.0);
        assert!(!o[0].greedy_actions);
        assert!(o[1].greedy_actions && o[1].temperature == 1.0);
        assert_ne!(o[1].seed, o[2].seed);
    }
}
