//! The training settings ([`TrainConfig`] and its presets, the learning-rate schedule) and
//! what a run reports ([`TrainReport`], one [`EpochReport`] per epoch).

use crate::model::net::ModelConfig;
use serde::{Deserialize, Serialize};

/// Optimisation settings; saved as `train_config.json` beside the checkpoint.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TrainConfig {
    pub preset: String,
    pub model: ModelConfig,
    pub epochs: usize,
    /// Train at least this many optimiser steps: where `epochs` passes over a small
    /// dataset take fewer, the run makes ⌈min_steps / steps per epoch⌉ passes instead
    /// (0: exactly `epochs`). Resolved into `epochs` before training ([`Self::resolved`]),
    /// so the saved `train_config.json` names the passes that ran.
    pub min_steps: usize,
    pub batch_size: usize,
    pub lr: f64,
    /// Cosine decay ends at `lr · min_lr_frac`.
    pub min_lr_frac: f64,
    pub warmup_steps: usize,
    pub weight_decay: f64,
    pub grad_clip: f64,
    pub seed: u64,
    /// Validation decisions decoded per epoch (a fixed prefix of the validation set).
    pub val_max: usize,
    /// Bin width of the waypoint codebook, metres.
    pub codebook_step: f64,
    /// Use at most this many training decisions (0 = all).
    pub max_train: usize,
    /// Each step's batch is split into this many shards whose gradients run in parallel
    /// and are summed (`train::shards`); a setting, not the thread count, so the arithmetic
    /// is the same on every machine (1: the whole batch in one forward, as every run
    /// saved before this field existed trained — a file without it means 1).
    #[serde(default = "one_shard")]
    pub grad_shards: usize,
}

fn one_shard() -> usize {
    1
}

impl Default for TrainConfig {
    fn default() -> Self {
        Self::full()
    }
}

impl TrainConfig {
    /// The demo's default: 0.41M parameters, 48-token fast sequences; 3 epochs of ~9.5k
    /// decisions (≈ 28k samples at 55–95 samples/s on 2 cores).
    pub fn full() -> Self {
        Self {
            preset: "full".into(),
            model: ModelConfig::default(),
            epochs: 3,
            // The least any full-preset run takes (the reasoner's ≈ 390 steps, each
            // cross-fit fold's ≈ 410), so the full demo's runs keep their 3 epochs; a
            // ~1.2 k-decision set gets 8 passes instead of 3 — in 3 (≈ 115 steps) the
            // quick preset's seed-3 π_b stayed at constant velocity.
            min_steps: 300,
            batch_size: 32,
            lr: 2e-3,
            min_lr_frac: 0.05,
            warmup_steps: 100,
            weight_decay: 0.05,
            grad_clip: 1.0,
            seed: 17,
            val_max: 512,
            codebook_step: 0.05,
            max_train: 0,
            grad_shards: 2,
        }
    }

    /// CI preset: a narrower network and fewer samples (≤ ~45 s on 2 cores).
    pub fn quick() -> Self {
        Self {
            preset: "quick".into(),
            model: ModelConfig {
                d_model: 64,
                n_layers: 2,
                ..ModelConfig::default()
            },
            epochs: 3,
            warmup_steps: 30,
            val_max: 128,
            max_train: 2500,
            ..Self::full()
        }
    }

    /// A test-sized network (seconds).
    pub fn tiny() -> Self {
        Self {
            preset: "tiny".into(),
            model: ModelConfig {
                d_model: 32,
                n_layers: 1,
                n_heads: 2,
                mlp_ratio: 2,
                image_size: 16,
                patch: 8,
                max_seq: 160,
                ..ModelConfig::default()
            },
            epochs: 2,
            min_steps: 0,
            batch_size: 8,
            warmup_steps: 5,
            val_max: 16,
            ..Self::full()
        }
    }

    pub fn preset(name: &str) -> Option<Self> {
        match name {
            "full" => Some(Self::full()),
            "quick" => Some(Self::quick()),
            "tiny" => Some(Self::tiny()),
            _ => None,
        }
    }

    /// The first `max_train` of `items` (all of them where it is 0).
    pub fn capped<'a, T>(&self, items: &'a [T]) -> &'a [T] {
        match self.max_train {
            0 => items,
            n => &items[..items.len().min(n)],
        }
    }

    /// This config with `epochs` raised to meet `min_steps` on `examples` training
    /// examples (and `min_steps` kept, so resolving twice changes nothing).
    pub fn resolved(&self, examples: usize) -> Self {
        let per_epoch = examples.div_ceil(self.batch_size.max(1)).max(1);
        Self {
            epochs: self.epochs.max(self.min_steps.div_ceil(per_epoch)),
            ..self.clone()
        }
    }

    pub(crate) fn lr_at(&self, step: usize, total: usize) -> f64 {
        if step < self.warmup_steps {
            return self.lr * (step + 1) as f64 / self.warmup_steps as f64;
        }
        let span = total.saturating_sub(self.warmup_steps).max(1) as f64;
        let p = ((step - self.warmup_steps) as f64 / span).min(1.0);
        let min = self.lr * self.min_lr_frac;
        min + 0.5 * (self.lr - min) * (1.0 + (std::f64::consts::PI * p).cos())
    }
}

/// One epoch's numbers.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct EpochReport {
    pub epoch: usize,
    pub train_loss: f64,
    pub val_ade: f64,
    /// Slow-mode validation ADE (reasoner only), unparseable rows at the base plan's ADE.
    pub val_slow_ade: Option<f64>,
    /// Share of validation rows whose slow output parsed (reasoner only).
    #[serde(default)]
    pub val_slow_parse_rate: Option<f64>,
    /// Checkpoint-selection score (lower is better; see [`Selection`]).
    #[serde(default)]
    pub selection_score: Option<f64>,
    pub seconds: f64,
    pub samples_per_s: f64,
}

/// What a training run produced; saved as `train_report.json`.
#[derive(Debug, Clone, Serialize, Deserialize, Default)]
pub struct TrainReport {
    pub stage: String,
    pub params: usize,
    pub train_decisions: usize,
    pub train_examples: usize,
    pub val_decisions: usize,
    pub epochs: Vec<EpochReport>,
    pub total_s: f64,
    /// Mean quantisation-only ADE of the codebook on the training set (metres).
    pub codebook_ade: f64,
    /// Final validation ADE of the fast mode, and of constant velocity on the same decisions.
    pub final_val_ade: f64,
    pub val_cv_ade: f64,
    pub final_val_slow_ade: Option<f64>,
    /// The reasoner's data mix, in words.
    pub mix: Option<String>,
    pub resumed_from_epoch: Option<usize>,
    /// The epoch whose weights were kept (checkpoint selection), 1-based.
    #[serde(default)]
    pub selected_epoch: Option<usize>,
    /// The reasoner's self-training rounds, where it ran any (`train::self_train`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub self_train: Option<crate::train::self_train::SelfTrainReport>,
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::api::DecodeOptions;
    use crate::score::run::ScoreOptions;
    use crate::train::reasoner::ReasonerConfig;

    #[test]
    fn min_steps_raises_the_epochs_of_small_sets_only() {
        let full = TrainConfig::full();
        // 8 749 decisions (the full demo's π_b): 274 steps per epoch, 3 epochs kept.
        assert_eq!(full.resolved(8749).epochs, 3);
        // 4 166 reasoner examples: 131 steps × 3 = 393 ≥ 300.
        assert_eq!(full.resolved(4166).epochs, 3);
        // 1 222 decisions: 39 steps per epoch → 8 passes (312 steps).
        let small = full.resolved(1222);
        assert_eq!(small.epochs, 8);
        assert_eq!(small.resolved(1222), small);
        assert_eq!(TrainConfig::tiny().resolved(16).epochs, 2);
        let exact = TrainConfig {
            min_steps: 0,
            ..full
        };
        assert_eq!(exact.resolved(1).epochs, 3);
        let xs = [1, 2, 3];
        assert_eq!(exact.capped(&xs), &xs);
        let two = TrainConfig {
            max_train: 2,
            ..exact
        };
        assert_eq!(two.capped(&xs), &xs[..2]);
    }

    #[test]
    fn configs_reject_unknown_keys_and_old_files_still_load() {
        // A `config.json` saved before `action_positions` existed keeps the legacy layout.
        let old = r#"{"d_model": 96, "n_layers": 3, "n_heads": 4, "mlp_ratio": 4,
            "image_size": 48, "patch": 12, "history_tokens": 8, "history_features": 6,
            "vocab_size": 268, "max_seq": 192, "ln_eps": 1e-5}"#;
        let m: ModelConfig = serde_json::from_str(old).unwrap();
        assert_eq!(m.action_positions, 0);
        // ... and the exact GELU; `fast_gelu` is written only where it is on (new models).
        assert!(!m.fast_gelu);
        assert!(ModelConfig::default().fast_gelu);
        let exact = ModelConfig {
            fast_gelu: false,
            ..ModelConfig::default()
        };
        assert!(serde_json::to_value(&exact)
            .unwrap()
            .get("fast_gelu")
            .is_none());
        let fast = ModelConfig::default();
        let back: ModelConfig =
            serde_json::from_str(&serde_json::to_string(&fast).unwrap()).unwrap();
        assert_eq!(back, fast);
        // A `train_config.json` from before gradient shards trained the whole batch at once.
        let old_train: TrainConfig = serde_json::from_str(r#"{"epochs": 3}"#).unwrap();
        assert_eq!(old_train.grad_shards, 1);
        assert_eq!(TrainConfig::full().grad_shards, 2);
        for name in ["full", "quick", "tiny"] {
            let t = TrainConfig::preset(name).unwrap();
            let back: TrainConfig =
                serde_json::from_str(&serde_json::to_string(&t).unwrap()).unwrap();
            assert_eq!(back, t);
            let r = ReasonerConfig::preset(name).unwrap();
            let back: ReasonerConfig =
                serde_json::from_str(&serde_json::to_string(&r).unwrap()).unwrap();
            assert_eq!(back, r);
        }
        // Partial configs fill in the defaults; a misspelt key is an error.
        let t: TrainConfig = serde_json::from_str(r#"{"epochs": 1}"#).unwrap();
        assert_eq!((t.epochs, t.lr), (1, TrainConfig::full().lr));
        assert!(serde_json::from_str::<TrainConfig>(r#"{"epoch": 1}"#).is_err());
        assert!(serde_json::from_str::<ModelConfig>(r#"{"dmodel": 64}"#).is_err());
        assert!(serde_json::from_str::<ReasonerConfig>(r#"{"train": {"lr_": 1}}"#).is_err());
        assert!(serde_json::from_str::<ScoreOptions>(r#"{"batches": 8}"#).is_err());
        assert!(serde_json::from_str::<DecodeOptions>(r#"{"temp": 0.5}"#).is_err());
    }
}
