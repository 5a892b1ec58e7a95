//! The trained governor r_φ(x) = σ(f_φ(x)) (eq. 7), its configuration and its artifact
//! (`governor.safetensors` + `governor.json` in one directory).
//!
//! r_φ may be a deep ensemble: `members` networks of the paper's shape trained on the same
//! rows and split from different initialisations and minibatch orders, r_φ(x) their mean
//! probability (Lakshminarayanan et al., 2017). One network is the paper's governor exactly.

use std::collections::HashMap;
use std::path::Path;

use candle_core::{DType, Device, Tensor};
use gvla_data::ScoredDecision;
use serde::{Deserialize, Serialize};

use crate::artifact::{bad, read_json, write_json, write_tensors, Tensors};
use crate::calibrate::{calibrate_conformal, calibrate_fpr, calibrate_rate, Calibration};
use crate::labels::labels;
use crate::mlp::{mean_probabilities, mean_probability, sigmoid, FlatMlp, MlpTensors};
use crate::report::TrainReport;
use crate::router::{Router, RouterInput, RouterKind, GOVERNOR_META};
use crate::GovernorError;

/// Largest hidden width h a governor may have: at the largest embedding dimension the
/// first layer is then 134 M weights (0.5 GiB), the most a single-machine run allocates
/// on purpose; beyond it an allocation would abort the process instead of erroring.
pub const MAX_HIDDEN: usize = 8192;
/// Largest embedding dimension d a governor accepts (the paper's d is 2560).
pub const MAX_EMBEDDING_DIM: usize = 16384;
/// Most networks in one governor: each costs a network's scoring time per decision.
pub const MAX_MEMBERS: usize = 64;

/// Training settings; saved inside `governor.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct GovernorConfig {
    /// Width h of both hidden layers (d → h → h → 1). 256: at d = 2560 that is 0.72 M
    /// parameters per network, ~0.7 M multiply-adds per network and decision (tens of µs
    /// on one core; `members` networks cost `members` times that), wide enough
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
    /// Networks in the ensemble (module docs): the same rows and split (from `seed`), member
    /// k's initialisation and minibatch order from [`member_seed`]`(seed, k)`, so member 0
    /// is the one network that `members = 1` trains. 3: the smallest count within 0.005 of
    /// the best mean `us` validation AUROC over the full demo's three seeds (docs/governor.md
    /// "Ensemble"); 3 × ~90 k multiply-adds per decision at d = 96.
    pub members: usize,
}

/// The seed of ensemble member `k` (its initialisation; its minibatch order draws from the
/// seed + 1, as a single network's does): member 0 keeps `seed`, the others step by the
/// 64-bit golden ratio so that no two members share a stream.
pub fn member_seed(seed: u64, k: usize) -> u64 {
    seed.wrapping_add((k as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15))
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
            members: 3,
        }
    }
}

/// Everything in `governor.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct GovernorMeta {
    pub format: String,
    pub d: usize,
    pub hidden: usize,
    /// Networks in `governor.safetensors` (1 in files from before ensembles).
    #[serde(default = "one")]
    pub members: usize,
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

fn one() -> usize {
    1
}

const WEIGHTS: &str = "governor.safetensors";
const FORMAT: &str = "gvla-governor/1";

/// The name of member `k`'s tensor `name` in a file of `members` networks: a single
/// network keeps the PyTorch `nn.Linear` names (`fc1.weight` …), an ensemble prefixes
/// them (`member0.fc1.weight` …) so that a one-network reader fails on it loudly.
fn tensor_name(members: usize, k: usize, name: &str) -> String {
    if members == 1 {
        name.to_string()
    } else {
        format!("member{k}.{name}")
    }
}

/// One network: its weights as saved, and folded with the standardisation for scoring.
#[derive(Debug, Clone)]
struct Net {
    raw: MlpTensors,
    flat: FlatMlp,
    folded: MlpTensors,
}

/// A trained, calibrated governor.
#[derive(Debug, Clone)]
pub struct Governor {
    meta: GovernorMeta,
    /// The networks in member order (at least one).
    nets: Vec<Net>,
    /// The input standardisation the networks share.
    mean: Vec<f32>,
    std: Vec<f32>,
}

impl Governor {
    pub(crate) fn from_parts(
        meta: GovernorMeta,
        raws: Vec<MlpTensors>,
        mean: Vec<f32>,
        std: Vec<f32>,
    ) -> Result<Self, GovernorError> {
        // `score` keeps the members' probabilities in a MAX_MEMBERS array.
        if raws.is_empty() || raws.len() != meta.members || raws.len() > MAX_MEMBERS {
            return Err(GovernorError::Config {
                field: "members",
                problem: format!("{} networks for a governor of {}", raws.len(), meta.members),
            });
        }
        let nets = raws
            .into_iter()
            .map(|raw| {
                let flat = FlatMlp::fold(&raw, &mean, &std)?;
                let folded = flat.tensors()?;
                Ok(Net { raw, flat, folded })
            })
            .collect::<Result<_, GovernorError>>()?;
        Ok(Self {
            meta,
            nets,
            mean,
            std,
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
    /// Networks whose mean probability is r_φ.
    pub fn members(&self) -> usize {
        self.nets.len()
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
        let mut p = [0.0f32; MAX_MEMBERS];
        for (slot, net) in p.iter_mut().zip(&self.nets) {
            *slot = sigmoid(net.flat.logit(embedding)?);
        }
        Ok(mean_probability(&p[..self.nets.len()]))
    }

    /// [`Governor::score`] of each embedding, bit for bit, the networks' weights read once
    /// for two embeddings at a time ([`FlatMlp::logits_each`]): how the online batch
    /// scores the decisions it admits together. An embedding of the wrong length gets its
    /// own error; the others are scored.
    pub fn score_each(&self, embeddings: &[&[f32]]) -> Vec<Result<f32, GovernorError>> {
        let mut p = vec![[0.0f32; MAX_MEMBERS]; embeddings.len()];
        let mut out: Vec<Result<f32, GovernorError>> = embeddings.iter().map(|_| Ok(0.0)).collect();
        for (m, net) in self.nets.iter().enumerate() {
            let z = net.flat.logits_each(embeddings);
            for ((slot, pi), z) in out.iter_mut().zip(&mut p).zip(z) {
                match z {
                    Ok(z) => pi[m] = sigmoid(z),
                    Err(e) if slot.is_ok() => *slot = Err(e),
                    Err(_) => {}
                }
            }
        }
        for (slot, pi) in out.iter_mut().zip(&p) {
            if slot.is_ok() {
                *slot = Ok(mean_probability(&pi[..self.nets.len()]));
            }
        }
        out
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
            let per_net = self
                .nets
                .iter()
                .map(|n| {
                    let z = n.folded.logits(&t)?.to_vec1::<f32>()?;
                    Ok(z.into_iter().map(sigmoid).collect())
                })
                .collect::<Result<Vec<_>, GovernorError>>()?;
            out.extend(mean_probabilities(&per_net));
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
        let dev = Device::Cpu;
        let mut map: HashMap<String, Tensor> = HashMap::new();
        let members = self.nets.len();
        for (k, net) in self.nets.iter().enumerate() {
            let t = &net.raw;
            for (name, x) in [
                ("fc1.weight", &t.w1),
                ("fc1.bias", &t.b1),
                ("fc2.weight", &t.w2),
                ("fc2.bias", &t.b2),
                ("fc3.weight", &t.w3),
                ("fc3.bias", &t.b3),
            ] {
                map.insert(tensor_name(members, k, name), x.clone());
            }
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
        if meta.members == 0 || meta.members > MAX_MEMBERS {
            return Err(bad(
                &mpath,
                format!("members {} is not in 1..={MAX_MEMBERS}", meta.members),
            ));
        }
        let w = Tensors::read(&dir.join(WEIGHTS))?;
        let (d, h, m) = (meta.d, meta.hidden, meta.members);
        let raws = (0..m)
            .map(|k| {
                let get = |name: &str, shape: &[usize]| {
                    w.get(&tensor_name(m, k, name), shape, DType::F32)
                };
                Ok(MlpTensors {
                    w1: get("fc1.weight", &[h, d])?,
                    b1: get("fc1.bias", &[h])?,
                    w2: get("fc2.weight", &[h, h])?,
                    b2: get("fc2.bias", &[h])?,
                    w3: get("fc3.weight", &[1, h])?,
                    b3: get("fc3.bias", &[1])?,
                })
            })
            .collect::<Result<Vec<_>, GovernorError>>()?;
        let mean = w.f32s("norm.mean", &[d])?;
        let std = w.f32s("norm.std", &[d])?;
        if std.iter().any(|s| !(s.is_finite() && *s > 0.0)) {
            return Err(bad(w.path(), "norm.std has a non-positive entry"));
        }
        Self::from_parts(meta, raws, mean, std)
    }
}

impl Router for Governor {
    fn kind(&self) -> RouterKind {
        RouterKind::Governor
    }
    fn name(&self) -> String {
        format!(
            "governor(d={}, networks={}, alpha={:.4})",
            self.dim(),
            self.members(),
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
    fn score_each(&self, xs: &[&[f32]]) -> Vec<Result<f64, GovernorError>> {
        let s = Governor::score_each(self, xs);
        s.into_iter().map(|r| r.map(f64::from)).collect()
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

    fn small(members: usize) -> (Governor, Vec<ScoredDecision>) {
        let (train, test) = crate::synthetic_scored(&crate::SyntheticConfig {
            d: 6,
            n_train: 600,
            n_test: 20,
            ..Default::default()
        });
        let cfg = GovernorConfig {
            hidden: 8,
            epochs: 3,
            members,
            ..Default::default()
        };
        let (g, rep) = crate::train_governor(&train, &cfg, &gvla_core::NoProgress).unwrap();
        assert_eq!((g.members(), rep.members.len()), (members, members));
        (g, test)
    }

    #[test]
    fn an_ensemble_is_its_networks_mean_and_its_first_network_is_the_single_one() {
        let (one, test) = small(1);
        let (three, _) = small(3);
        let x: Vec<&[f32]> = test.iter().map(|r| r.embedding.as_slice()).collect();
        for e in &x {
            let p: Vec<f32> = three
                .nets
                .iter()
                .map(|n| sigmoid(n.flat.logit(e).unwrap()))
                .collect();
            assert_eq!(three.score(e).unwrap(), (p[0] + p[1] + p[2]) / 3.0);
            assert_eq!(one.score(e).unwrap(), p[0], "member 0 = the one network");
        }
        assert_ne!(three.score(x[0]).unwrap(), one.score(x[0]).unwrap());
        // The batch path (candle gemm) scores as the hot path does, to float rounding.
        for (b, e) in three.score_batch(&x).unwrap().iter().zip(&x) {
            assert!((b - three.score(e).unwrap()).abs() < 1e-6);
        }
    }

    /// A group scored together gets each decision's own score bit for bit, through the
    /// governor and through the `Router` interface; a wrong length is that input's error.
    #[test]
    fn decisions_scored_together_get_their_own_scores() {
        let (g, test) = small(3);
        let short = [0.5f32; 5];
        let mut x: Vec<&[f32]> = test.iter().map(|r| r.embedding.as_slice()).collect();
        x.insert(3, &short);
        let each = g.score_each(&x);
        let routed = Router::score_each(&g, &x);
        assert_eq!((each.len(), routed.len()), (x.len(), x.len()));
        for (i, e) in x.iter().enumerate() {
            match g.score(e) {
                Ok(want) => {
                    assert_eq!(each[i].as_ref().unwrap().to_bits(), want.to_bits(), "{i}");
                    assert_eq!(*routed[i].as_ref().unwrap(), f64::from(want), "{i}");
                }
                Err(_) => {
                    let err = each[i].as_ref().unwrap_err().to_string();
                    assert!(err.contains('5') && err.contains('6'), "{err}");
                    assert!(routed[i].is_err());
                }
            }
        }
        assert!(each[3].is_err(), "the short input");
    }

    #[test]
    fn an_ensemble_saves_and_loads_and_a_file_missing_a_network_is_refused() {
        let (g, test) = small(3);
        let dir = tempfile::tempdir().unwrap();
        g.save(dir.path()).unwrap();
        let back = Governor::load(dir.path()).unwrap();
        assert_eq!(back.members(), 3);
        for r in &test {
            assert_eq!(
                back.score(&r.embedding).unwrap(),
                g.score(&r.embedding).unwrap()
            );
        }
        // A governor.json that claims a fourth network the weights file does not hold.
        let mut meta = g.meta.clone();
        meta.members = 4;
        write_json(&dir.path().join(GOVERNOR_META), &meta).unwrap();
        let e = Governor::load(dir.path()).unwrap_err().to_string();
        assert!(e.contains("member3.fc1.weight"), "{e}");
        meta.members = 0;
        write_json(&dir.path().join(GOVERNOR_META), &meta).unwrap();
        let e = Governor::load(dir.path()).unwrap_err().to_string();
        assert!(e.contains("members 0"), "{e}");
    }

    #[test]
    fn a_member_count_outside_its_range_is_refused() {
        let (train, _) = crate::synthetic_scored(&crate::SyntheticConfig {
            d: 4,
            n_train: 200,
            n_test: 0,
            ..Default::default()
        });
        for members in [0, MAX_MEMBERS + 1] {
            let cfg = GovernorConfig {
                members,
                ..Default::default()
            };
            let e = crate::train_governor(&train, &cfg, &gvla_core::NoProgress).unwrap_err();
            assert!(e.to_string().contains("members"), "{e}");
        }
    }
}
