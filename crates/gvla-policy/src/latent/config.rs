//! The latent tier's settings: the network-side [`LatentConfig`] (saved as `latent.json`
//! beside the weights) and the training-side [`LatentTrainConfig`] with its presets.

use crate::api::PolicyError;
use crate::latent::verbalizer::VerbalizerConfig;
use crate::model::net::ModelConfig;
use crate::train::config::TrainConfig;
use serde::{Deserialize, Serialize};

/// File of the latent tier's settings in a student checkpoint directory.
pub const LATENT_FILE: &str = "latent.json";

/// Shape of the latent tier on top of the micro-VLA backbone.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LatentConfig {
    /// M: latent reasoning steps (the last hidden state fed back as the next input).
    pub latents: usize,
    /// K: learned spatial query tokens read out in one parallel forward (= H waypoints).
    pub queries: usize,
    /// Per-waypoint scale (metres, x then y) of the head's residual to constant velocity:
    /// the standard deviation of that residual on the training decisions, so the head's
    /// targets are O(1) at every step although the residual grows with the horizon.
    pub readout_scale: Vec<[f64; 2]>,
    /// The verbalizer V_ψ's shape; `None`: the student has none.
    pub verbalizer: Option<VerbalizerConfig>,
}

impl Default for LatentConfig {
    fn default() -> Self {
        Self {
            latents: 6,
            queries: 24,
            readout_scale: vec![[1.0, 1.0]; 24],
            verbalizer: None,
        }
    }
}

impl LatentConfig {
    /// Checks the tier against the backbone: the readout scale has one entry per query, and
    /// every latent and query position fits `max_seq` (see `latent::net::layout`).
    pub fn validate(&self, model: &ModelConfig) -> Result<(), String> {
        if self.latents == 0 || self.queries == 0 {
            return Err("latents and queries must be >= 1".into());
        }
        if self.readout_scale.len() != self.queries {
            return Err(format!(
                "readout_scale has {} entries, queries is {}",
                self.readout_scale.len(),
                self.queries
            ));
        }
        if self
            .readout_scale
            .iter()
            .flatten()
            .any(|s| !s.is_finite() || *s <= 0.0)
        {
            return Err("readout_scale entries must be finite and > 0".into());
        }
        if let Some(v) = &self.verbalizer {
            v.validate()?;
        }
        let (lat, read) = crate::latent::net::layout(model, self);
        let max = lat.iter().chain(&read).copied().max().unwrap_or(0) as usize;
        if max >= model.max_seq {
            return Err(format!(
                "position {max} of {} latents and {} queries exceeds max_seq {}",
                self.latents, self.queries, model.max_seq
            ));
        }
        Ok(())
    }

    /// Names, shapes and init std of the tier's own parameters (beside the backbone's).
    /// `latent.in_proj` is overwritten at init by a scaled identity (see `train`).
    pub fn param_specs(&self, model: &ModelConfig) -> Vec<(String, Vec<usize>, f32)> {
        let d = model.d_model;
        vec![
            ("latent.in_proj".into(), vec![d, d], 0.02),
            ("latent.queries".into(), vec![self.queries, d], 0.02),
            // Small: the first plans are (nearly) constant velocity, not noise.
            ("latent.head".into(), vec![2, d], 0.002),
        ]
    }

    /// The verbalizer's parameters (saved apart, `verbalizer.safetensors`), if it has one.
    pub fn verbalizer_specs(&self, model: &ModelConfig) -> Option<Vec<(String, Vec<usize>, f32)>> {
        self.verbalizer
            .as_ref()
            .map(|v| v.param_specs(model.d_model, self.latents, model.vocab_size))
    }
}

/// Training settings of the student; saved as `train_config.json` beside the checkpoint.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LatentTrainConfig {
    /// Loop settings; the network shape is always the teacher's. The student's loop runs
    /// each batch whole: `train.grad_shards` must be 1 (its verbalizer loss is a mean over
    /// a batch's words, which shards of unequal word counts would not sum to).
    pub train: TrainConfig,
    /// M (overridden by `--latents`).
    pub latents: usize,
    /// N: teacher rollouts per training decision; τ⁺ is the one with the lowest ADE
    /// (rollout 0 greedy, the others sampled at `rollout_temperature`).
    pub rollouts: usize,
    pub rollout_temperature: f64,
    /// Weight of L_distill (hidden-state MSE at the answer position) beside L_ans (metres).
    pub distill_weight: f64,
    /// The verbalizer to train beside the student (`None`: none).
    pub verbalizer: Option<VerbalizerConfig>,
    /// Weight of V_ψ's language-modelling loss on τ⁺ (its gradient reaches the latents).
    pub verb_weight: f64,
    /// Epochs of V_ψ alone after the student, on its final (frozen) latents.
    pub verb_epochs: usize,
    /// Weight λ_p of L_verb's preference term (Eq. 4: τ⁺ over τ⁻ under the frozen V_ψ);
    /// 0 = off. Where on, the student's last [`Self::pref_epochs`] epochs freeze V_ψ and
    /// replace its LM loss by this term (the supplement's §B.2 schedule: 1 500 of 4 500
    /// iterations).
    pub pref_weight: f64,
    /// β of the preference term (on length-normalised log-likelihoods).
    pub pref_beta: f64,
}

impl Default for LatentTrainConfig {
    fn default() -> Self {
        Self::full()
    }
}

impl LatentTrainConfig {
    pub fn full() -> Self {
        Self {
            train: TrainConfig {
                preset: "full".into(),
                epochs: 4,
                // The student's measured runs made exactly `epochs` passes.
                min_steps: 0,
                lr: 1e-3,
                warmup_steps: 30,
                grad_shards: 1,
                ..TrainConfig::full()
            },
            latents: 6,
            rollouts: 5,
            rollout_temperature: 1.0,
            distill_weight: 1.0,
            verbalizer: Some(VerbalizerConfig::default()),
            verb_weight: 0.1,
            verb_epochs: 4,
            pref_weight: 0.0,
            pref_beta: 2.0,
        }
    }

    /// The student's loop runs each batch whole (see [`Self::train`]): any other
    /// `train.grad_shards` is an error naming the field.
    pub(crate) fn check_whole_batches(&self) -> Result<(), PolicyError> {
        match self.train.grad_shards {
            1 => Ok(()),
            n => Err(PolicyError::Input(format!(
                "latent training runs whole batches: train.grad_shards must be 1, not {n}"
            ))),
        }
    }

    /// Epochs of the preference phase at the end of the student's training: a third of
    /// them (at least one) where the term is on and there is a verbalizer, else none.
    pub fn pref_epochs(&self) -> usize {
        if self.pref_weight > 0.0 && self.verbalizer.is_some() {
            (self.train.epochs as f64 / 3.0).round().max(1.0) as usize
        } else {
            0
        }
    }

    pub fn quick() -> Self {
        Self {
            train: TrainConfig {
                preset: "quick".into(),
                epochs: 6,
                warmup_steps: 10,
                ..Self::full().train
            },
            rollouts: 3,
            ..Self::full()
        }
    }

    /// Test-sized (seconds).
    pub fn tiny() -> Self {
        Self {
            train: TrainConfig {
                epochs: 3,
                lr: 2e-3,
                grad_shards: 1,
                ..TrainConfig::tiny()
            },
            rollouts: 2,
            verbalizer: Some(VerbalizerConfig {
                d_model: 32,
                n_layers: 1,
                n_heads: 2,
                max_tokens: 96,
            }),
            verb_epochs: 40,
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
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every preset trains whole batches; a config asking for shards is refused by name.
    #[test]
    fn the_student_refuses_gradient_shards() {
        for name in ["full", "quick", "tiny"] {
            let cfg = LatentTrainConfig::preset(name).unwrap();
            assert!(cfg.check_whole_batches().is_ok(), "{name}");
        }
        let mut cfg = LatentTrainConfig::tiny();
        cfg.train.grad_shards = 2;
        let err = cfg.check_whole_batches().unwrap_err().to_string();
        assert!(err.contains("train.grad_shards"), "{err}");
    }
}
