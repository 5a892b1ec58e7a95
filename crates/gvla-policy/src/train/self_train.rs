//! Self-training of π_s (issue 9: "keep those whose waypoints are good"; rejection sampling
//! in the manner of STaR / ReST). After the supervised run, π_s rolls out N chains of thought
//! on every decision its mix trains in slow mode (`train::rollouts`); where the best
//! rollout's plan beats π_b's plan on that decision, that chain replaces the labeller's in
//! the next round's example. The waypoint targets stay the expert's, and the mix keeps its
//! decisions and its fast examples. A round trains from the previous round's weights under
//! the same checkpoint selection, and the reasoner keeps the round with the best selection
//! score (the supervised run is round 0), so a round that does not help is not kept.
//!
//! Why: at test time π_s conditions its waypoints on the chain it wrote itself, which it
//! never saw in training (teacher forcing on the labeller's text). Its own best chains with
//! the expert's waypoints teach the plan that follows from what it actually writes.

use crate::api::PolicyError;
use crate::inputs::Prepared;
use crate::model::params::Params;
use crate::train::config::{TrainConfig, TrainReport};
use crate::train::reasoner::{slow_items, Runs};
use crate::train::rollouts::{best_rollouts, RolloutSpec, Rollouts};
use crate::vla::micro_vla::{MicroVla, WEIGHTS_FILE};
use candle_core::Device;
use gvla_core::{Progress, Waypoint};
use gvla_data::Decision;
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::path::Path;
use std::time::Instant;

/// The self-training rounds of the reasoner (`ReasonerConfig::self_train`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SelfTrainConfig {
    /// Rounds after the supervised run; 0 = off (the reasoner is the supervised run).
    pub rounds: usize,
    /// Rollouts per slow decision (rollout 0 greedy, the rest sampled).
    pub rollouts: usize,
    /// Sampling temperature of the rollouts after the first.
    pub temperature: f64,
    /// Epochs of each round (no step floor: a round continues a trained model).
    pub epochs: usize,
    /// Peak learning rate of each round.
    pub lr: f64,
    pub warmup_steps: usize,
    /// Rank chains by the greedy plan that follows each sampled chain (else the rollout's
    /// plan is sampled too, and its ADE measures the sampling luck of the waypoints as
    /// much as the chain).
    pub greedy_plans: bool,
}

impl Default for SelfTrainConfig {
    fn default() -> Self {
        Self {
            rounds: 0,
            rollouts: 4,
            temperature: 1.0,
            epochs: 2,
            lr: 3e-4,
            warmup_steps: 10,
            greedy_plans: true,
        }
    }
}

/// What one round's rollouts found and what the round reached.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct SelfTrainRound {
    pub round: usize,
    /// Decisions rolled out: those with a slow example in the mix.
    pub decisions: usize,
    /// Decisions whose chain was replaced (the best rollout's plan beat π_b's).
    pub replaced: usize,
    /// The greedy rollout's mean plan ADE where it parsed, and on how many decisions.
    pub greedy_ade: Option<f64>,
    pub greedy_parsed: usize,
    /// The best rollout's mean plan ADE where any parsed.
    pub best_ade: Option<f64>,
    /// π_b's mean ADE on the decisions rolled out.
    pub base_ade: f64,
    pub rollout_s: f64,
    /// The round's validation selection score at its kept epoch (lower is better).
    pub selection_score: Option<f64>,
}

/// The rounds of a self-trained reasoner (in `train_report.json`).
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct SelfTrainReport {
    /// The supervised run's selection score at its kept epoch.
    pub supervised_score: Option<f64>,
    pub rounds: Vec<SelfTrainRound>,
    /// The round whose weights the reasoner is (0: the supervised run).
    pub kept_round: usize,
}

/// The validation selection score at a run's kept epoch (its last without selection).
pub(crate) fn kept_score(r: &TrainReport) -> Option<f64> {
    let e = r.selected_epoch.unwrap_or(r.epochs.len());
    r.epochs.get(e.checked_sub(1)?)?.selection_score
}

/// The round to keep: the lowest selection score, the earliest on a tie; the last round
/// where no run has a score (selection off).
pub(crate) fn round_to_keep(reports: &[TrainReport]) -> usize {
    let scores: Vec<Option<f64>> = reports.iter().map(kept_score).collect();
    if scores.iter().all(Option::is_none) {
        return reports.len().saturating_sub(1);
    }
    let mut kept = 0;
    for (i, s) in scores.iter().enumerate() {
        let better = match (s, scores[kept]) {
            (Some(a), Some(b)) => *a < b,
            (Some(_), None) => true,
            _ => false,
        };
        if better {
            kept = i;
        }
    }
    kept
}

/// π_s's own chain (word tokens) for each slow decision of the mix where its best rollout's
/// plan beats π_b's (`base_ade`, per training decision), and the round's rollout figures.
#[allow(clippy::too_many_arguments)]
pub(crate) fn own_chains(
    policy: &MicroVla,
    items: &[Prepared],
    train: &[Decision],
    slow_items: &[usize],
    base_ade: &[f64],
    spec: RolloutSpec,
    round: usize,
    progress: &dyn Progress,
) -> Result<(HashMap<usize, Vec<u32>>, SelfTrainRound), PolicyError> {
    let t0 = Instant::now();
    let task = progress.task(
        &format!("self-training round {round}: rollouts"),
        slow_items.len() as u64,
    );
    let mut chains = HashMap::new();
    let mut st = SelfTrainRound {
        round,
        decisions: slow_items.len(),
        ..SelfTrainRound::default()
    };
    let (mut greedy_sum, mut best_sum, mut n_best, mut base_sum) = (0.0, 0.0, 0usize, 0.0);
    for chunk in slow_items.chunks(64) {
        let refs: Vec<&Prepared> = chunk.iter().map(|&i| &items[i]).collect();
        let future: Vec<Vec<Waypoint>> = chunk.iter().map(|&i| train[i].future.clone()).collect();
        let Rollouts { best, greedy, .. } = best_rollouts(policy, &refs, &future, spec)?;
        for ((&i, b), g) in chunk.iter().zip(best).zip(greedy) {
            base_sum += base_ade[i];
            if let Some(g) = g {
                st.greedy_parsed += 1;
                greedy_sum += g;
            }
            let Some((a, thought)) = b else { continue };
            n_best += 1;
            best_sum += a;
            if a < base_ade[i] {
                chains.insert(i, thought);
            }
        }
        task.advance(chunk.len() as u64);
    }
    st.replaced = chains.len();
    st.greedy_ade = (st.greedy_parsed > 0).then(|| greedy_sum / st.greedy_parsed as f64);
    st.best_ade = (n_best > 0).then(|| best_sum / n_best as f64);
    st.base_ade = base_sum / slow_items.len().max(1) as f64;
    st.rollout_s = t0.elapsed().as_secs_f64();
    Ok((chains, st))
}

/// Copies the model files of a round's directory (not its checkpoint) into `out`, each
/// written atomically.
pub(crate) fn copy_model(round_dir: &Path, out: &Path) -> Result<(), PolicyError> {
    let err = crate::io::io_err;
    for entry in std::fs::read_dir(round_dir).map_err(|e| err(round_dir, e))? {
        let path = entry.map_err(|e| err(round_dir, e))?.path();
        if !path.is_file() {
            continue;
        }
        let Some(name) = path.file_name() else {
            continue;
        };
        let bytes = std::fs::read(&path).map_err(|e| err(&path, e))?;
        crate::io::write_atomic(&out.join(name), &bytes)?;
    }
    Ok(())
}

/// The supervised run into `out/round-0`, then each self-training round into
/// `out/round-R` from the previous round's weights; the kept round's model is copied
/// into `out` (`train::self_train` says why and how).
pub(crate) fn self_trained(
    runs: &Runs<'_>,
    tcfg: &TrainConfig,
    out: &Path,
    progress: &dyn Progress,
) -> Result<TrainReport, PolicyError> {
    let st = &runs.cfg.self_train;
    let dir = |r: usize| out.join(format!("round-{r}"));
    let (examples, mix) = runs.mix(tcfg.seed, &|_, d| runs.labelled(d));
    let slow = slow_items(&examples);
    let mut reports = vec![runs.run(
        tcfg,
        runs.initial_params(tcfg)?,
        examples,
        mix,
        &dir(0),
        progress,
    )?];
    let mut rounds = Vec::with_capacity(st.rounds);
    for r in 1..=st.rounds {
        let prev = MicroVla::load(&dir(r - 1))?;
        let spec = RolloutSpec {
            n: st.rollouts,
            temperature: st.temperature,
            seed: tcfg.seed ^ (0x5E1F_0000 + r as u64),
            greedy_actions: st.greedy_plans,
        };
        let (chains, mut stats) = own_chains(
            &prev, runs.items, runs.train, &slow, runs.ades, spec, r, progress,
        )?;
        tracing::info!(?stats, "self-training round {r}: rollouts");
        let (examples, mix) = runs.mix(tcfg.seed, &|i, d| {
            chains.get(&i).cloned().unwrap_or_else(|| runs.labelled(d))
        });
        let mix = format!(
            "{mix}; self-training round {r}: {} of {} slow decisions train on pi_s's own best chain",
            chains.len(),
            slow.len()
        );
        let rcfg = TrainConfig {
            epochs: st.epochs,
            lr: st.lr,
            warmup_steps: st.warmup_steps,
            min_steps: 0,
            seed: tcfg.seed.wrapping_add(r as u64),
            ..tcfg.clone()
        };
        let params = Params::load(
            &dir(r - 1).join(WEIGHTS_FILE),
            &rcfg.model.param_specs(),
            &Device::Cpu,
        )?;
        let rep = runs.run(&rcfg, params, examples, mix, &dir(r), progress)?;
        stats.selection_score = kept_score(&rep);
        reports.push(rep);
        rounds.push(stats);
    }
    let kept = round_to_keep(&reports);
    tracing::info!(
        kept,
        "self-training: kept round {kept} by the validation selection score"
    );
    copy_model(&dir(kept), out)?;
    let supervised_score = kept_score(&reports[0]);
    let mut report = reports.swap_remove(kept);
    report.self_train = Some(SelfTrainReport {
        supervised_score,
        rounds,
        kept_round: kept,
    });
    crate::train::checkpoint::write_json(&out.join("train_report.json"), &report)?;
    Ok(report)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::train::config::EpochReport;

    fn report(scores: &[Option<f64>], selected: Option<usize>) -> TrainReport {
        TrainReport {
            epochs: scores
                .iter()
                .map(|&s| EpochReport {
                    selection_score: s,
                    ..EpochReport::default()
                })
                .collect(),
            selected_epoch: selected,
            ..TrainReport::default()
        }
    }

    #[test]
    fn the_kept_round_has_the_lowest_score_at_its_kept_epoch() {
        let sft = report(&[Some(0.9), Some(0.8), Some(0.85)], Some(2));
        let worse = report(&[Some(0.82), Some(0.81)], Some(2));
        let better = report(&[Some(0.79), Some(0.7)], Some(1));
        assert_eq!(kept_score(&sft), Some(0.8));
        assert_eq!(kept_score(&better), Some(0.79));
        assert_eq!(round_to_keep(&[sft.clone(), worse.clone()]), 0);
        assert_eq!(round_to_keep(&[sft.clone(), worse, better]), 2);
        // A tie keeps the earlier round.
        assert_eq!(round_to_keep(&[sft.clone(), sft]), 0);
    }

    #[test]
    fn a_self_trained_reasoner_is_its_kept_round() {
        use crate::tokens::cot::TemplateLabeller;
        use crate::train::reasoner::{train_reasoner, ReasonerConfig};
        let dir = tempfile::tempdir().unwrap();
        let data = crate::testutil::synthetic(240, 7, 16);
        let (train, val) = data.split_at(200);
        let base = dir.path().join("base");
        let h = gvla_core::Horizons::default();
        let np = gvla_core::NoProgress;
        crate::train::base::train_base(&TrainConfig::tiny(), &h, train, val, &base, &np).unwrap();
        let cfg = ReasonerConfig {
            self_train: SelfTrainConfig {
                rounds: 1,
                rollouts: 2,
                ..SelfTrainConfig::default()
            },
            ..ReasonerConfig::tiny()
        };
        let out = dir.path().join("reasoner");
        let (rep, _) =
            train_reasoner(&cfg, &base, train, None, val, &TemplateLabeller, &out, &np).unwrap();
        let st = rep.self_train.clone().unwrap();
        assert_eq!(st.rounds.len(), 1);
        let r = &st.rounds[0];
        assert!(r.decisions > 0, "{r:?}");
        assert!(
            r.replaced <= r.decisions && r.greedy_parsed <= r.decisions,
            "{r:?}"
        );
        // Selection is on in the tiny preset, so both runs have a score and the lower is kept.
        let (s0, s1) = (st.supervised_score.unwrap(), r.selection_score.unwrap());
        assert_eq!(st.kept_round, usize::from(s1 < s0), "{s0} {s1}");
        let read = |p: &Path| std::fs::read(p).unwrap();
        let kept = out.join(format!("round-{}", st.kept_round));
        assert_eq!(
            read(&out.join(WEIGHTS_FILE)),
            read(&kept.join(WEIGHTS_FILE))
        );
        let disk: TrainReport =
            serde_json::from_slice(&read(&out.join("train_report.json"))).unwrap();
        assert_eq!(disk.self_train.unwrap().kept_round, st.kept_round);
        assert!(MicroVla::load(&out).is_ok());
    }

    #[test]
    fn without_selection_the_last_round_is_kept() {
        let a = report(&[None, None], None);
        assert_eq!(kept_score(&a), None);
        assert_eq!(round_to_keep(&[a.clone(), a.clone(), a]), 2);
    }
}
