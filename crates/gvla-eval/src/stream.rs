//! Evaluation of tables larger than memory (issue 16): [`evaluate_streamed`] takes the
//! tables' rows read without their embeddings ([`gvla_data::ScoredColumns::NoEmbedding`]:
//! the per-decision scalars every strategy, the bootstrap and the report need, plus the
//! small `scene_embedding` AESOP reads) and reads the embeddings only where a router
//! needs them, in a pass over the table on disk, one record batch at a time: the
//! governor's scores on the test and calibration tables, the Mahalanobis fit (mean, then
//! the Gram matrix, then its in-sample scores) and its test scores.
//!
//! The passes hand the routers chunks of 4096 consecutive rows — the chunks the
//! whole-table path's `Governor::score_batch` and Mahalanobis Gram accumulation and
//! scoring use — so every score, and so every number of `metrics.json`, is bit for bit
//! the whole-table path's (a test checks it). AESOP on `embedding` (tables without
//! `scene_embedding`) is not streamed: it is refused, naming the reason.

use std::cell::RefCell;
use std::path::Path;

use gvla_core::NoProgress;
use gvla_data::{for_each_scored_batch, ScoredColumns, ScoredDecision};
use gvla_governor::{
    FitRouter, Governor, GovernorError, Mahalanobis, MahalanobisConfig, Router, RouterInput,
};

use crate::calibration::CalibrationData;
use crate::report::EvalReport;
use crate::{EvalConfig, EvalError};

/// Rows per chunk a pass hands a router (`Governor::score_batch`'s chunk, twice the
/// Mahalanobis Gram chunk).
const CHUNK: usize = 4096;

/// The tables on disk behind the rows given to [`evaluate_streamed`] (each read with
/// `ScoredColumns::NoEmbedding` from the same source).
#[derive(Debug, Clone, Copy)]
pub struct EmbeddingSources<'a> {
    pub train: &'a Path,
    pub test: &'a Path,
    pub us_val: Option<&'a Path>,
    pub de_cal: Option<&'a Path>,
}

/// Which table a pass reads.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Table {
    Train,
    Test,
    UsVal,
    DeCal,
}

/// How the evaluation reaches the routers' inputs: in the rows themselves (the
/// whole-table path) or by a pass over each table's source.
pub(crate) struct Embeddings<'a> {
    sources: Option<EmbeddingSources<'a>>,
    d: usize,
    cost_samples: usize,
    /// The test table's first rows with their embeddings, kept by its first pass: the
    /// rows the routers' single-decision cost is timed on (the whole-table path times the
    /// same first rows).
    cost_rows: RefCell<Vec<ScoredDecision>>,
}

impl<'a> Embeddings<'a> {
    pub fn in_rows() -> Self {
        Self {
            sources: None,
            d: 0,
            cost_samples: 0,
            cost_rows: RefCell::new(Vec::new()),
        }
    }

    pub fn streamed(sources: EmbeddingSources<'a>, d: usize, cost_samples: usize) -> Self {
        Self {
            sources: Some(sources),
            d,
            cost_samples,
            cost_rows: RefCell::new(Vec::new()),
        }
    }

    pub fn is_streamed(&self) -> bool {
        self.sources.is_some()
    }

    fn path(&self, s: &EmbeddingSources<'a>, table: Table) -> Option<&'a Path> {
        match table {
            Table::Train => Some(s.train),
            Table::Test => Some(s.test),
            Table::UsVal => s.us_val,
            Table::DeCal => s.de_cal,
        }
    }

    /// Hands `f` the rows of `table` (whose rows without embeddings are `rows`) with their
    /// embeddings, in chunks of [`CHUNK`] consecutive rows.
    pub fn pass(
        &self,
        table: Table,
        rows: &[ScoredDecision],
        f: &mut dyn FnMut(&[ScoredDecision]) -> Result<(), GovernorError>,
    ) -> Result<(), GovernorError> {
        let Some(path) = self.sources.as_ref().and_then(|s| self.path(s, table)) else {
            return rows.chunks(CHUNK).try_for_each(f);
        };
        let (mut buf, mut n) = (Vec::with_capacity(CHUNK), 0usize);
        let keep_cost = table == Table::Test && self.cost_rows.borrow().is_empty();
        for_each_scored_batch(path, ScoredColumns::All, |batch| {
            for r in batch {
                if r.embedding.len() != self.d {
                    return Err(GovernorError::Dimension {
                        row: n,
                        decision_id: r.decision_id,
                        len: r.embedding.len(),
                        expected: self.d,
                    });
                }
                if keep_cost && n < self.cost_samples {
                    self.cost_rows.borrow_mut().push(r.clone());
                }
                buf.push(r);
                n += 1;
                if buf.len() == CHUNK {
                    f(&buf)?;
                    buf.clear();
                }
            }
            Ok(())
        })?;
        if !buf.is_empty() {
            f(&buf)?;
        }
        if n != rows.len() {
            // The table changed between the passes.
            return Err(GovernorError::Length {
                scores: n,
                labels: rows.len(),
            });
        }
        Ok(())
    }

    /// `router`'s scores on `table`.
    pub fn score(
        &self,
        router: &dyn Router,
        rows: &[ScoredDecision],
        table: Table,
    ) -> Result<Vec<f64>, GovernorError> {
        // `scene_embedding` is in the rows even where the embeddings are not.
        if !self.is_streamed() || router.input() == RouterInput::SceneEmbedding {
            return router.score_rows(rows);
        }
        let mut out = Vec::with_capacity(rows.len());
        self.pass(table, rows, &mut |c| {
            out.extend(router.score_rows(c)?);
            Ok(())
        })?;
        Ok(out)
    }

    /// The rows a router's single-decision cost is timed on.
    pub fn cost_rows(&self, test: &[ScoredDecision]) -> Vec<ScoredDecision> {
        if self.is_streamed() {
            self.cost_rows.borrow().clone()
        } else {
            test.to_vec()
        }
    }

    /// The Mahalanobis detector of the training rows `train`, calibrated in-sample.
    pub fn fit_mahalanobis(
        &self,
        train: &[ScoredDecision],
        y: &[bool],
        cfg: &MahalanobisConfig,
    ) -> Result<Mahalanobis, GovernorError> {
        if !self.is_streamed() {
            return Mahalanobis::fit(train, y, cfg, &NoProgress);
        }
        if train.len() != y.len() {
            return Err(GovernorError::Length {
                scores: train.len(),
                labels: y.len(),
            });
        }
        let m = Mahalanobis::from_passes(&mut |f| {
            self.pass(Table::Train, train, &mut |c| {
                let xs: Vec<&[f32]> = c.iter().map(|r| r.embedding.as_slice()).collect();
                f(&xs)
            })
        })?;
        let scores = self.score(&m, train, Table::Train)?;
        m.calibrated_in_sample(&scores, y, cfg)
    }
}

/// [`crate::evaluate`] on tables whose rows were read without their embeddings, reading
/// the embeddings from `sources` batch by batch where a router needs them (module docs).
/// The report is the one the whole-table [`crate::evaluate`] writes for the same tables.
pub fn evaluate_streamed(
    train: &[ScoredDecision],
    test: &[ScoredDecision],
    governor: &Governor,
    calibration: &CalibrationData,
    sources: EmbeddingSources,
    cfg: &EvalConfig,
) -> Result<EvalReport, EvalError> {
    let emb = Embeddings::streamed(sources, governor.dim(), cfg.router_cost_samples);
    crate::evaluate::evaluate_with(train, test, governor, calibration, cfg, &emb)
}
