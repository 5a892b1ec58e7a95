//! One interface for every score-based router of eq. 8 (route to the slow policy where
//! score > α): the governor r_φ and the anomaly-detector baselines (Mahalanobis, AESOP).
//! A router reads one input of a decision, scores one decision or a batch, carries its
//! calibrated α, and saves itself into a directory that [`load_router`] loads back whatever
//! its kind, so the evaluation and the runtime never name a concrete router.

use std::path::Path;

use gvla_core::Progress;
use gvla_data::ScoredDecision;
use serde::{Deserialize, Serialize};

use crate::artifact::{bad, read_json};
use crate::{Aesop, Calibration, Governor, GovernorError, Mahalanobis};

/// Meta file of a saved detector router; its `kind` field tags the router's kind.
pub const ROUTER_META: &str = "router.json";
/// Weights of a saved detector router.
pub const ROUTER_WEIGHTS: &str = "router.safetensors";
/// Meta file of a saved governor (its `format` names it); weights in `governor.safetensors`.
pub const GOVERNOR_META: &str = "governor.json";

/// Which input of a scored decision a router reads.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RouterInput {
    /// The base policy's terminal embedding h_last^(L) (`ScoredDecision::embedding`): the
    /// only input the online runtime has after its prefill.
    Embedding,
    /// A scene-level embedding (`ScoredDecision::scene_embedding`), AESOP's input in §V-A.
    SceneEmbedding,
}

impl RouterInput {
    /// The column name, as reported in Table I (`RouterMetrics::input`).
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Embedding => "embedding",
            Self::SceneEmbedding => "scene_embedding",
        }
    }

    /// This input of `r`; `None` where the row has none (no scene embedding).
    pub fn of(self, r: &ScoredDecision) -> Option<&[f32]> {
        match self {
            Self::Embedding => Some(r.embedding.as_slice()),
            Self::SceneEmbedding => r.scene_embedding.as_deref(),
        }
    }

    /// This input of every row, each of length `dim` (`None`: the first row's length).
    pub fn rows(
        self,
        rows: &[ScoredDecision],
        dim: Option<usize>,
    ) -> Result<Vec<&[f32]>, GovernorError> {
        let dim = dim.or_else(|| rows.first().and_then(|r| self.of(r)).map(<[f32]>::len));
        let mut out = Vec::with_capacity(rows.len());
        for (row, r) in rows.iter().enumerate() {
            let x = self.of(r).ok_or_else(|| GovernorError::MissingInput {
                row,
                decision_id: r.decision_id.clone(),
                input: self.as_str(),
            })?;
            if let Some(expected) = dim.filter(|&d| d != x.len()) {
                return Err(GovernorError::Dimension {
                    row,
                    decision_id: r.decision_id.clone(),
                    len: x.len(),
                    expected,
                });
            }
            out.push(x);
        }
        Ok(out)
    }
}

/// The kind of a router, saved with it so that any saved router loads back.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RouterKind {
    Governor,
    Mahalanobis,
    Aesop,
}

impl RouterKind {
    /// The kind saved in `dir`: the `kind` of `router.json`, or a governor where there is
    /// only `governor.json` (the governor's own layout, which predates `router.json`).
    pub fn saved_in(dir: &Path) -> Result<Self, GovernorError> {
        /// Only the tag: the full meta is read by the kind's own `load`.
        #[derive(Deserialize)]
        struct Tag {
            kind: RouterKind,
        }
        let meta = dir.join(ROUTER_META);
        if meta.exists() {
            return Ok(read_json::<Tag>(&meta)?.kind);
        }
        if dir.join(GOVERNOR_META).exists() {
            return Ok(Self::Governor);
        }
        Err(bad(
            dir,
            format!("no router here: neither `{ROUTER_META}` nor `{GOVERNOR_META}`"),
        ))
    }
}

/// A score-based router: a decision goes to the slow policy where `score > threshold()`
/// (eq. 8: fast where r ≤ α). Higher scores mean "more likely long-tail".
pub trait Router: Send + Sync + std::fmt::Debug {
    fn kind(&self) -> RouterKind;
    /// A short name for logs and `/healthz`.
    fn name(&self) -> String;
    /// The input of a decision the router scores.
    fn input(&self) -> RouterInput;
    /// Length of that input.
    fn dim(&self) -> usize;
    /// The score of one input (the per-decision cost online).
    fn score(&self, x: &[f32]) -> Result<f64, GovernorError>;
    /// [`Router::score`] of each input, bit for bit (the online batch scores the decisions
    /// it admits together, and a decision must route as it does alone); a router may share
    /// its weight reads across them. One result per input.
    fn score_each(&self, xs: &[&[f32]]) -> Vec<Result<f64, GovernorError>> {
        xs.iter().map(|x| self.score(x)).collect()
    }
    /// Scores of many inputs (batched; equal to [`Router::score`] up to rounding).
    fn score_batch(&self, xs: &[&[f32]]) -> Result<Vec<f64>, GovernorError>;
    /// The α in use and how it was obtained.
    fn calibration(&self) -> &Calibration;
    /// Replaces the α in use (a recalibration or a manual choice).
    fn set_calibration(&mut self, calibration: Calibration);
    /// α exactly as [`Router::route`] applies it.
    fn threshold(&self) -> f64 {
        self.calibration().threshold
    }
    /// Whether a decision with input `x` goes to the slow policy.
    fn route(&self, x: &[f32]) -> Result<bool, GovernorError> {
        Ok(self.score(x)? > self.threshold())
    }
    /// Scores of scored decisions, each read through [`Router::input`].
    fn score_rows(&self, rows: &[ScoredDecision]) -> Result<Vec<f64>, GovernorError> {
        let xs = self.input().rows(rows, Some(self.dim()))?;
        self.score_batch(&xs)
    }
    /// Saves the router into `dir` (each file atomically); [`load_router`] reads it back.
    fn save(&self, dir: &Path) -> Result<(), GovernorError>;
}

/// A router fitted and calibrated on a scored training table.
pub trait FitRouter: Router + Sized {
    /// Fitting settings (the calibration target among them).
    type Config;
    /// Fits on `train`, whose long-tail labels (eq. 10) are `labels`, and calibrates α.
    fn fit(
        train: &[ScoredDecision],
        labels: &[bool],
        cfg: &Self::Config,
        progress: &dyn Progress,
    ) -> Result<Self, GovernorError>;
}

/// Errors unless there is one label per training row.
pub(crate) fn check_labels(train: &[ScoredDecision], labels: &[bool]) -> Result<(), GovernorError> {
    if train.len() != labels.len() {
        return Err(GovernorError::Length {
            scores: train.len(),
            labels: labels.len(),
        });
    }
    Ok(())
}

/// Loads a router of any kind saved by [`Router::save`] (see [`RouterKind::saved_in`]).
pub fn load_router(dir: &Path) -> Result<Box<dyn Router>, GovernorError> {
    Ok(match RouterKind::saved_in(dir)? {
        RouterKind::Governor => Box::new(Governor::load(dir)?),
        RouterKind::Mahalanobis => Box::new(Mahalanobis::load(dir)?),
        RouterKind::Aesop => Box::new(Aesop::load(dir)?),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn row(id: &str, emb: Vec<f32>, scene: Option<Vec<f32>>) -> ScoredDecision {
        ScoredDecision {
            decision_id: id.into(),
            embedding: emb,
            scene_embedding: scene,
            ..Default::default()
        }
    }

    #[test]
    fn inputs_are_read_and_checked() {
        let rows = vec![
            row("a", vec![1.0, 2.0], Some(vec![3.0])),
            row("b", vec![4.0, 5.0], None),
        ];
        let e = RouterInput::Embedding.rows(&rows, None).unwrap();
        assert_eq!(e[1], &[4.0, 5.0]);
        let err = RouterInput::SceneEmbedding.rows(&rows, None).unwrap_err();
        assert!(
            matches!(&err, GovernorError::MissingInput { row: 1, decision_id, .. } if decision_id == "b"),
            "{err}"
        );
        let err = RouterInput::Embedding.rows(&rows, Some(3)).unwrap_err();
        assert!(matches!(
            err,
            GovernorError::Dimension {
                row: 0,
                len: 2,
                expected: 3,
                ..
            }
        ));
        assert_eq!(RouterInput::SceneEmbedding.as_str(), "scene_embedding");
    }

    #[test]
    fn an_empty_directory_is_no_router() {
        let dir = tempfile::tempdir().unwrap();
        let err = load_router(dir.path()).unwrap_err();
        assert!(err.to_string().contains("no router"), "{err}");
    }
}
