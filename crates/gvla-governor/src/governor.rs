//! The trained governor r_φ(x) = σ(f_φ(x)) (eq. 7), its configuration and its artifact
//! (`governor.safetensors` + `governor.json` in one directory).

use std::collections::HashMap;
use std::path::Path;

use candle_core::{DType, Device, Tensor};
use gvla_data::ScoredDecision;
use serde::{Deserialize, Serialize};

use crate::artifact::{bad, read_json, write_json, write_tensors, Tensors};
use crate::calibrate::{calibrate_conformal, calibrate_fpr, calibrate_rate, Calibration};
use crate::labels::labels;
use crate::mlp::{sigmoid, FlatMlp, MlpTensors};
use crate::router::{Router, RouterInput, RouterKind, GOVERNOR_META};
use crate::GovernorError;

/// Largest hidden width h a governor may have: at the largest embedding dimension the
/// first layer is then 134 M weights (0.5 GiB), the most a single-machine run allocates
/// on purpose; beyond it an allocation would abort the process instead of erroring.
pub const MAX_HIDDEN: usize = 8192;
/// Largest embedding dimension d a governor accepts (the paper's d is 2560).
pub const MAX_EMBEDDING_DIM: usize = 16384;

/// Training settings; saved inside `governor.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct GovernorConfig {
    /// Width h of both hidden layers (d → h → h → 1). 256: at d = 2560 that is 0.72 M
    /// parameters, ~0.7 M multiply-adds per decision (tens of µs on one core), wide enough
    /// to fit a non-linear failure surface and small enough not to memorise ~10 k positives.
    pub hidden: usize,
    pub epochs: usize,
    pub batch_size: usize,
    pub lr: f64,
    pub weight_decay: f64,
    /// Stop after this many epochs without a better validation AUROC.
    pub patience: usize,
    /// Fraction of the training *scenes* held out for validation and calibration.
    pub val_fraction: f64,
    pub seed: u64,
    /// Loss weight of a positive; `None`: n_negatives / n_positives (≈ 9 for ε_90 labels).
    pub pos_weight: Option<f64>,
    /// FPR target of the threshold calibrated on the validation split after training.
    pub target_fpr: f64,
    /// ε_90 of eq. 10 given from outside (the deployed base policy's, on the `us` training
    /// scenes) when the rows' `base_ade` are other errors of the same decisions, e.g.
    /// cross-fitted out-of-fold errors; `None`: the 90th percentile of the rows' `base_ade`.
    #[serde(default)]
    pub epsilon_90: Option<f64>,
}

impl Default for GovernorConfig {
    fn default() -> Self {
        Self {
            hidden: 256,
            epochs: 40,
            batch_size: 256,
            lr: 1e-3,
            weight_decay: 1e-4,
            patience: 6,
            val_fraction: 0.2,
            seed: 0,
            pos_weight: None,
            target_fpr: 0.05,
            epsilon_90: None,
        }
    }
}

/// One epoch of training.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpochLog {
    pub epoch: usize,
    pub train_loss: f64,
    pub val_auroc: f64,
}

/// What training did (provenance, saved inside `governor.json`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrainReport {
    pub n_train: usize,
    pub n_val: usize,
    pub train_scenes: usize,
    pub val_scenes: usize,
    pub train_positives: usize,
    pub val_positives: usize,
    pub pos_weight: f64,
    pub epsilon_90: f64,
    pub best_epoch: usize,
    pub best_val_auroc: f64,
    pub epochs_run: usize,
    pub seconds: f64,
    pub history: Vec<EpochLog>,
}

/// Everything in `governor.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct GovernorMeta {
    pub format: String,
    pub d: usize,
    pub hidden: usize,
    /// ε_90 of the training region (eq. 10), metres.
    pub epsilon_90: f64,
    /// The threshold α in use and how it was obtained.
    pub calibration: Calibration,
    pub config: GovernorConfig,
    pub training: TrainReport,
    /// Where the training data came from (a table path, a demo stage…), set by the caller.
    #[serde(default)]
    pub provenance: Option<String>,
    /// gvla-governor version that trained it.
    #[serde(default)]
    pub version: String,
}

const WEIGHTS: &str = "governor.safetensors";
const FORMAT: &str = "gvla-governor/1";

/// A trained, calibrated governor.
#[derive(Debug, Clone)]
pub struct Governor {
    meta: GovernorMeta,
    /// Unfolded weights and normalisation, as saved.
    raw: MlpTensors,
    mean: Vec<f32>,
    std: Vec<f32>,
    flat: FlatMlp,
    folded: MlpTensors,
}

impl Governor {
    pub(crate) fn from_parts(
        meta: GovernorMeta,
        raw: MlpTensors,
        mean: Vec<f32>,
        std: Vec<f32>,
    ) -> Result<Self, GovernorError> {
        let flat = FlatMlp::fold(&raw, &mean, &std)?;
        let folded = flat.tensors()?;
        Ok(Self {
            meta,
            raw,
            mean,
            std,
            flat,
            folded,
        })
    }

    pub fn meta(&self) -> &GovernorMeta {
        &self.meta
    }
    /// The input standardisation (per-feature mean, std) fitted on the training split.
    pub fn norm(&self) -> (&[f32], &[f32]) {
        (&self.mean, &self.std)
    }
    /// Embedding length d the governor expects.
    pub fn dim(&self) -> usize {
        self.meta.d
    }
    /// α: route to the slow policy where r_φ > α (eq. 8).
    pub fn threshold(&self) -> f32 {
        self.meta.calibration.threshold as f32
    }
    pub fn calibration(&self) -> &Calibration {
        &self.meta.calibration
    }
    pub fn epsilon_90(&self) -> f64 {
        self.meta.epsilon_90
    }
    /// Records where the training data came from (saved in `governor.json`).
    pub fn set_provenance(&mut self, provenance: impl Into<String>) {
        self.meta.provenance = Some(provenance.into());
    }
    /// Replaces the threshold in use (after [`Governor::calibrate`] or a manual choice).
    pub fn set_calibration(&mut self, c: Calibration) {
        self.meta.calibration = c;
    }

    /// r_φ of one decision: plain f32 on cached folded weights (the online hot path).
    pub fn score(&self, embedding: &[f32]) -> Result<f32, GovernorError> {
        Ok(sigmoid(self.flat.logit(embedding)?))
    }

    /// Whether a decision goes to the slow policy: r_φ > α.
    pub fn route(&self, embedding: &[f32]) -> Result<bool, GovernorError> {
        Ok(self.score(embedding)? > self.threshold())
    }

    /// r_φ of many embeddings (candle gemm, chunks of 4096).
    pub fn score_batch(&self, embeddings: &[&[f32]]) -> Result<Vec<f32>, GovernorError> {
        let d = self.meta.d;
        let mut out = Vec::with_capacity(embeddings.len());
        for chunk in embeddings.chunks(4096) {
            let mut x = Vec::with_capacity(chunk.len() * d);
            for e in chunk {
                if e.len() != d {
                    return Err(GovernorError::InputDim {
                        len: e.len(),
                        expected: d,
                    });
                }
                x.extend_from_slice(e);
            }
            let t = Tensor::from_slice(&x, (chunk.len(), d), &Device::Cpu)?;
            let z = self.folded.logits(&t)?.to_vec1::<f32>()?;
            out.extend(z.into_iter().map(sigmoid));
        }
        Ok(out)
    }

    /// Scores and eq.-10 labels (ε_90 of the training region) of scored decisions.
    pub fn scores_and_labels(
        &self,
        rows: &[ScoredDecision],
    ) -> Result<(Vec<f64>, Vec<bool>), GovernorError> {
        let s = Router::score_rows(self, rows)?;
        Ok((s, labels(rows, self.meta.epsilon_90)))
    }

    /// Calibrates α on `rows` for the chosen target (labels from the governor's ε_90) and
    /// returns the calibration; it is not applied (use [`Governor::set_calibration`]).
    pub fn calibrate(
        &self,
        rows: &[ScoredDecision],
        target: CalibrationTarget,
        set: &str,
    ) -> Result<Calibration, GovernorError> {
        let (s, y) = self.scores_and_labels(rows)?;
        match target {
            CalibrationTarget::Fpr(f) => calibrate_fpr(&s, &y, f, set),
            CalibrationTarget::Rate(r) => calibrate_rate(&s, Some(&y), r, set),
            CalibrationTarget::Conformal(delta) => calibrate_conformal(&s, &y, delta, set),
        }
    }

    /// Writes `governor.safetensors` and `governor.json` into `dir`, each atomically.
    pub fn save(&self, dir: &Path) -> Result<(), GovernorError> {
        let t = &self.raw;
        let dev = Device::Cpu;
        let mut map: HashMap<String, Tensor> = HashMap::new();
        for (name, x) in [
            ("fc1.weight", &t.w1),
            ("fc1.bias", &t.b1),
            ("fc2.weight", &t.w2),
            ("fc2.bias", &t.b2),
            ("fc3.weight", &t.w3),
            ("fc3.bias", &t.b3),
        ] {
            map.insert(name.into(), x.clone());
        }
        map.insert(
            "norm.mean".into(),
            Tensor::from_slice(&self.mean, self.mean.len(), &dev)?,
        );
        map.insert(
            "norm.std".into(),
            Tensor::from_slice(&self.std, self.std.len(), &dev)?,
        );
        // Temp files of a killed earlier save into this directory go first.
        gvla_data::remove_stale_temps(dir)?;
        write_tensors(&dir.join(WEIGHTS), &map)?;
        write_json(&dir.join(GOVERNOR_META), &self.meta)
    }

    /// Loads a governor saved by [`Governor::save`], checking every tensor's shape.
    pub fn load(dir: &Path) -> Result<Self, GovernorError> {
        let mpath = dir.join(GOVERNOR_META);
        let meta: GovernorMeta = read_json(&mpath)?;
        if meta.format != FORMAT {
            return Err(bad(
                &mpath,
                format!("format `{}`, expected `{FORMAT}`", meta.format),
            ));
        }
        let w = Tensors::read(&dir.join(WEIGHTS))?;
        let (d, h) = (meta.d, meta.hidden);
        let get = |name: &str, shape: &[usize]| w.get(name, shape, DType::F32);
        let raw = MlpTensors {
            w1: get("fc1.weight", &[h, d])?,
            b1: get("fc1.bias", &[h])?,
            w2: get("fc2.weight", &[h, h])?,
            b2: get("fc2.bias", &[h])?,
            w3: get("fc3.weight", &[1, h])?,
            b3: get("fc3.bias", &[1])?,
        };
        let mean = w.f32s("norm.mean", &[d])?;
        let std = w.f32s("norm.std", &[d])?;
        if std.iter().any(|s| !(s.is_finite() && *s > 0.0)) {
            return Err(bad(w.path(), "norm.std has a non-positive entry"));
        }
        Self::from_parts(meta, raw, mean, std)
    }
}

impl Router for Governor {
    fn kind(&self) -> RouterKind {
        RouterKind::Governor
    }
    fn name(&self) -> String {
        format!(
            "governor(d={}, alpha={:.4})",
            self.dim(),
            Governor::threshold(self)
        )
    }
    fn input(&self) -> RouterInput {
        RouterInput::Embedding
    }
    fn dim(&self) -> usize {
        self.meta.d
    }
    fn score(&self, x: &[f32]) -> Result<f64, GovernorError> {
        Governor::score(self, x).map(f64::from)
    }
    fn score_batch(&self, xs: &[&[f32]]) -> Result<Vec<f64>, GovernorError> {
        let s = Governor::score_batch(self, xs)?;
        Ok(s.into_iter().map(f64::from).collect())
    }
    fn calibration(&self) -> &Calibration {
        &self.meta.calibration
    }
    fn set_calibration(&mut self, calibration: Calibration) {
        self.meta.calibration = calibration;
    }
    /// The f32 α that [`Governor::route`] compares the f32 score with, widened exactly.
    fn threshold(&self) -> f64 {
        f64::from(Governor::threshold(self))
    }
    fn save(&self, dir: &Path) -> Result<(), GovernorError> {
        Governor::save(self, dir)
    }
}

pub(crate) fn meta_format() -> String {
    FORMAT.to_string()
}

/// What to calibrate α for.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum CalibrationTarget {
    /// Target false-positive rate, e.g. 0.05.
    Fpr(f64),
    /// Target activation rate, e.g. 0.14.
    Rate(f64),
    /// Split-conformal FPR bound δ.
    Conformal(f64),
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn saved_configs_load_and_unknown_fields_are_refused() {
        // The `config` of runs/full-s1/governor/governor.json.
        let saved = r#"{"hidden": 256, "epochs": 40, "batch_size": 256, "lr": 0.001,
            "weight_decay": 0.0001, "patience": 6, "val_fraction": 0.2, "seed": 1,
            "pos_weight": null, "target_fpr": 0.05, "epsilon_90": 5.132007879224601}"#;
        let c: GovernorConfig = serde_json::from_str(saved).unwrap();
        assert_eq!(c.epsilon_90, Some(5.132007879224601));
        let old: GovernorConfig = serde_json::from_str(r#"{"hidden": 8}"#).unwrap();
        assert_eq!((old.hidden, old.epsilon_90), (8, None));
        let e = serde_json::from_str::<GovernorConfig>(r#"{"hiden": 8}"#).unwrap_err();
        assert!(e.to_string().contains("unknown field"), "{e}");
    }
}
