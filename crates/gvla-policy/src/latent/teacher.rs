//! The teacher side of the distillation: τ⁺ of each training decision — the best of N
//! teacher rollouts by ADE (`train::rollouts`: rollout 0 greedy, the others sampled; no GRPO
//! update of the teacher: Eq. 3's τ⁺ without Eq. 1) — and the teacher's final hidden state at
//! `ACT` (its `<answer>` token) on τ⁺, teacher-forced. A decision where no rollout parsed takes the
//! labeller's chain of thought as τ⁺ (what the teacher was trained on). τ⁻ is the worst
//! parsed rollout by ADE, where it is worse than τ⁺ (L_verb's preference term).

use crate::api::{model_err, PolicyError};
use crate::inputs::Prepared;
use crate::latent::config::LatentTrainConfig;
use crate::tokens::cot::CotLabeller;
use crate::tokens::tokenizer::{ACT, SLOW};
use crate::train::examples::{make_batch, Example};
use crate::train::rollouts::{best_rollouts, RolloutSpec, Rollouts};
use crate::vla::micro_vla::MicroVla;
use gvla_core::{Progress, Waypoint};
use gvla_data::Decision;
use serde::{Deserialize, Serialize};

/// τ⁺ per training decision and the distillation target on it.
pub(crate) struct TeacherTargets {
    /// The teacher's final hidden state at `ACT` on τ⁺, per decision `[d]`.
    pub answer: Vec<Vec<f32>>,
    /// τ⁺'s chain of thought, per decision (the verbalizer's target).
    pub cot: Vec<String>,
    /// τ⁻'s chain of thought, where a parsed rollout has a higher ADE than τ⁺.
    pub cot_neg: Vec<Option<String>>,
    pub stats: TeacherStats,
}

/// How τ⁺ was found (recorded in the training report).
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct TeacherStats {
    pub rollouts: usize,
    /// Decisions whose τ⁺ is a parsed rollout (the rest use the labeller's text).
    pub from_rollouts: usize,
    pub decisions: usize,
    /// Mean ADE of τ⁺'s plan over the decisions where a rollout parsed.
    pub best_ade: Option<f64>,
    /// Mean ADE of the greedy rollout where it parsed, and on how many decisions.
    pub greedy_ade: Option<f64>,
    pub greedy_parsed: usize,
    /// Decisions with a τ⁻ (a parsed rollout worse than τ⁺), and τ⁻'s mean plan ADE.
    #[serde(default)]
    pub with_negative: usize,
    #[serde(default)]
    pub worst_ade: Option<f64>,
}

/// The teacher's final hidden state at `ACT` after each thought, teacher-forced `[d]` each.
fn answer_states(
    teacher: &MicroVla,
    items: &[Prepared],
    idx: &[usize],
    thoughts: &[Vec<u32>],
) -> Result<Vec<Vec<f32>>, PolicyError> {
    let examples: Vec<Example> = idx
        .iter()
        .zip(thoughts)
        .map(|(&item, t)| {
            let mut tokens = vec![SLOW];
            tokens.extend(t);
            tokens.push(ACT);
            let n = tokens.len();
            Example {
                item,
                tokens,
                targets: vec![0; n],
                weights: vec![0.0; n],
            }
        })
        .collect();
    let refs: Vec<&Example> = examples.iter().collect();
    let b = make_batch(&refs, items, teacher.config(), &teacher.tok).map_err(model_err)?;
    let h = teacher
        .net
        .hidden(&b.patches, &b.history, &b.tokens, &b.positions)
        .map_err(model_err)?
        .to_vec3::<f32>()
        .map_err(model_err)?;
    let p = teacher.config().prefix_len();
    Ok(h.into_iter()
        .zip(thoughts)
        .map(|(rows, t)| rows[p + 1 + t.len()].clone())
        .collect())
}

/// The teacher's rollouts: the plan sampled with its chain (τ⁺ is ranked by that plan).
fn rollout_spec(cfg: &LatentTrainConfig) -> RolloutSpec {
    RolloutSpec {
        n: cfg.rollouts,
        temperature: cfg.rollout_temperature,
        seed: cfg.train.seed,
        greedy_actions: false,
    }
}

/// τ⁺ and the teacher's answer state for every training decision (see the module doc).
pub(crate) fn teacher_targets(
    teacher: &MicroVla,
    decisions: &[Decision],
    items: &[Prepared],
    cfg: &LatentTrainConfig,
    labeller: &dyn CotLabeller,
    progress: &dyn Progress,
) -> Result<TeacherTargets, PolicyError> {
    let task = progress.task("teacher rollouts (tau+)", decisions.len() as u64);
    let mut out = TeacherTargets {
        answer: Vec::with_capacity(decisions.len()),
        cot: Vec::with_capacity(decisions.len()),
        cot_neg: Vec::with_capacity(decisions.len()),
        stats: TeacherStats {
            rollouts: cfg.rollouts.max(1),
            decisions: decisions.len(),
            ..TeacherStats::default()
        },
    };
    let (mut best_sum, mut greedy_sum, mut worst_sum) = (0.0, 0.0, 0.0);
    let idx: Vec<usize> = (0..decisions.len()).collect();
    let spec = rollout_spec(cfg);
    for chunk in idx.chunks(64) {
        let refs: Vec<&Prepared> = chunk.iter().map(|&i| &items[i]).collect();
        let future: Vec<Vec<Waypoint>> =
            chunk.iter().map(|&i| decisions[i].future.clone()).collect();
        let Rollouts {
            best,
            worst,
            greedy,
        } = best_rollouts(teacher, &refs, &future, spec)?;
        let mut thoughts = Vec::with_capacity(chunk.len());
        for g in greedy.iter().flatten() {
            out.stats.greedy_parsed += 1;
            greedy_sum += g;
        }
        for (b, w) in best.iter().zip(worst) {
            let neg = match (b, w) {
                (Some((ab, _)), Some((aw, t))) if aw > *ab => {
                    out.stats.with_negative += 1;
                    worst_sum += aw;
                    Some(teacher.tok.decode_text(&t).unwrap_or_default())
                }
                _ => None,
            };
            out.cot_neg.push(neg);
        }
        for (&i, b) in chunk.iter().zip(best) {
            match b {
                Some((a, t)) => {
                    out.stats.from_rollouts += 1;
                    best_sum += a;
                    thoughts.push(t);
                }
                None => thoughts.push(teacher.tok.encode_text(&labeller.label(&decisions[i]))),
            }
        }
        out.answer
            .extend(answer_states(teacher, items, chunk, &thoughts)?);
        out.cot.extend(
            thoughts
                .iter()
                .map(|t| teacher.tok.decode_text(t).unwrap_or_default()),
        );
        task.advance(chunk.len() as u64);
    }
    let n = out.stats.from_rollouts;
    if n > 0 {
        out.stats.best_ade = Some(best_sum / n as f64);
    }
    if out.stats.with_negative > 0 {
        out.stats.worst_ade = Some(worst_sum / out.stats.with_negative as f64);
    }
    let g = out.stats.greedy_parsed;
    if g > 0 {
        out.stats.greedy_ade = Some(greedy_sum / g as f64);
    }
    Ok(out)
}
