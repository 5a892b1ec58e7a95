//! Demo presets: `full` (the README's run, ≤ 20 min on 2 cores) and `quick` (CI, ≤ 4 min).
//! The whole config is saved as `demo_config.json` beside the artifacts it produced.

use super::closed_loop::ClosedLoopPreset;
use gvla_data::SimConfig;
use gvla_eval::EvalConfig;
use gvla_governor::GovernorConfig;
use gvla_policy::{LatentTrainConfig, ReasonerConfig, ScoreOptions, TrainConfig};
use serde::{Deserialize, Serialize};

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DemoConfig {
    pub preset: String,
    pub seed: u64,
    /// Scenes of the training region `us` and of the withheld region `de`.
    pub us_scenes: usize,
    pub de_scenes: usize,
    /// Share of `us` scenes held out from training (policy validation and calibration).
    pub val_fraction: f64,
    /// Target FPR of the governor's threshold α, calibrated on the held-out `us` scenes.
    pub target_fpr: f64,
    /// Share of `de` scenes split off (seeded, by scene) as the governor's `de` calibration
    /// split; Table I is evaluated on the other scenes.
    pub de_calibration_fraction: f64,
    pub sim: SimConfig,
    pub base: TrainConfig,
    pub reasoner: ReasonerConfig,
    /// The latent tier π_z distilled from π_s (`latent.rs`); `null`: no latent stages, and
    /// Table I without the π_z and three-tier rows.
    pub latent: Option<LatentTrainConfig>,
    /// Decisions per scored table whose latent reasoning is verbalised (the first ones;
    /// `null`: all). V_ψ is off the action path and costs more than the latent decision,
    /// so the demo measures its parse rate on a sample; the report's examples are
    /// verbalised on their own.
    pub latent_explain_max: Option<usize>,
    pub governor: GovernorConfig,
    pub eval: EvalConfig,
    pub score: ScoreOptions,
    /// Scoring batch of the withheld region (`de`), whose rows Table I reports. 1 (the
    /// default): every latency there is a measured single call, never the batch model.
    pub de_score_batch: usize,
    /// Example decisions drawn in the report.
    pub examples: usize,
    /// Folds of the cross-fitted (out-of-fold) base errors the governor's labels come from
    /// (`crossfit.rs`); 0 or 1: the deployed base's in-sample errors (the paper's recipe).
    pub governor_label_folds: usize,
    /// Fresh `us` scenes drawn for the routers alone (scene indices after the training
    /// region's, same seed): π_b's errors on scenes no policy trained on join the training
    /// scenes' out-of-fold errors as the governor's rows (docs/governor.md "Training rows");
    /// 0: the training scenes only (the paper's rows).
    pub governor_scenes: usize,
    /// The closed-loop stage (after the report; no earlier stage depends on it).
    pub closed_loop: ClosedLoopPreset,
}

/// The latent student of both presets: `train latent --preset quick` with two epochs (the
/// student's val ADE after 2 of its 6 epochs was within 8 % of the 6th in the measured run,
/// docs/governor.md) on at most 2 500 training decisions (the quick preset's 1 248 all; the
/// full preset's first 2 500), so the stage stays minutes, not the better part of an hour.
fn demo_latent() -> LatentTrainConfig {
    let quick = LatentTrainConfig::quick();
    LatentTrainConfig {
        train: TrainConfig {
            epochs: 2,
            max_train: 2500,
            ..quick.train.clone()
        },
        ..quick
    }
}

impl Default for DemoConfig {
    fn default() -> Self {
        Self::full()
    }
}

impl DemoConfig {
    pub fn full() -> Self {
        Self {
            preset: "full".into(),
            seed: 1,
            us_scenes: 800,
            de_scenes: 400,
            val_fraction: 0.15,
            target_fpr: 0.05,
            de_calibration_fraction: 0.25,
            sim: SimConfig::default(),
            base: TrainConfig::full(),
            reasoner: ReasonerConfig::full(),
            latent: Some(demo_latent()),
            latent_explain_max: Some(64),
            governor: GovernorConfig::default(),
            eval: EvalConfig::default(),
            score: ScoreOptions::default(),
            de_score_batch: 1,
            examples: 4,
            governor_label_folds: 2,
            governor_scenes: 3200,
            closed_loop: ClosedLoopPreset::default(),
        }
    }

    pub fn quick() -> Self {
        Self {
            preset: "quick".into(),
            us_scenes: 120,
            de_scenes: 60,
            val_fraction: 0.2,
            base: TrainConfig::quick(),
            reasoner: ReasonerConfig::quick(),
            latent: Some(demo_latent()),
            governor: GovernorConfig {
                epochs: 20,
                ..GovernorConfig::default()
            },
            score: ScoreOptions {
                calibration_calls: 4,
                ..ScoreOptions::default()
            },
            examples: 2,
            governor_scenes: 480,
            closed_loop: ClosedLoopPreset::quick(),
            ..Self::full()
        }
    }

    /// Whether the governor's labels are cross-fitted (out-of-fold) errors: K ≥ 2 folds; else
    /// the deployed base's in-sample errors (the paper's recipe).
    pub fn cross_fits(&self) -> bool {
        self.governor_label_folds >= 2
    }

    pub fn preset(name: &str) -> Option<Self> {
        match name {
            "full" => Some(Self::full()),
            "quick" => Some(Self::quick()),
            _ => None,
        }
    }

    /// Applies the master seed to every seeded stage, so `--seed` changes the whole run.
    pub fn with_seed(mut self, seed: u64) -> Self {
        self.seed = seed;
        self.base.seed = seed.wrapping_mul(31).wrapping_add(17);
        self.reasoner.train.seed = seed.wrapping_mul(31).wrapping_add(29);
        if let Some(z) = &mut self.latent {
            z.train.seed = seed.wrapping_mul(31).wrapping_add(41);
        }
        self.governor.seed = seed;
        self.eval.seed = seed;
        self
    }
}
