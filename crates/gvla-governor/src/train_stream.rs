//! Training the governor from a table on disk that need not fit in memory (issue 16): the
//! same ε_90, scene split, standardisation, epoch loop, early stopping and calibration as
//! [`crate::train_governor`], with the rows read in record batches
//! ([`gvla_data::for_each_scored_batch`]).
//!
//! Passes over the table: (1) per-decision scalars only, the embedding never decoded:
//! ε_90, the eq.-10 labels and the scene-level split, computed by the very functions the
//! in-memory path uses on the same rows, so they are equal; (2, 3) the standardisation
//! mean and then std, adding the same numbers in the same (table) order as the in-memory
//! fit, so the same bits; then per epoch one pass over the training rows and one over the
//! validation rows (their AUROC for early stopping).
//!
//! The one difference is the minibatch order: the in-memory path reshuffles all training
//! rows each epoch; here the rows fill a buffer of `buffer_rows` in table order, the
//! buffer is shuffled (seeded, the same seed) and trained on, then refilled. Rows of
//! different buffers never share a minibatch, so the weights differ from the in-memory
//! path's; validation AUROC and loss come out comparable (checked in a test). A table of
//! at most `buffer_rows` training rows is shuffled as a whole, as in memory.
//!
//! Peak memory: the buffer (`buffer_rows` × d f32, 640 MiB at 65 536 × 2560), one record
//! batch, and a few scalars per decision (the light rows, labels, split, val scores).

use std::path::Path;
use std::time::Instant;

use candle_core::{Device, Tensor};
use candle_nn::AdamW;
use gvla_core::Progress;
use gvla_data::{for_each_scored_batch, read_scored_columns, ScoredColumns, ScoredDecision};
use rand::seq::SliceRandom;
use rand_chacha::ChaCha8Rng;

use crate::governor::{Governor, GovernorConfig};
use crate::mlp::MlpTensors;
use crate::report::TrainReport;
use crate::train::{finish, on_one_thread, run_members, run_minibatches, EpochData, Prepared};
use crate::train_data::{loss_weight, pos_weight, standardise_into, Moments};
use crate::vars::{probabilities, Vars};
use crate::GovernorError;

/// Settings of a streamed training run (not part of the saved governor: they change only
/// how the rows are read).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct StreamConfig {
    /// Training rows shuffled together (the bound on the rows held at once).
    pub buffer_rows: usize,
}

impl Default for StreamConfig {
    fn default() -> Self {
        Self {
            buffer_rows: 65_536,
        }
    }
}

/// Which rows of a table take part: every row a filter keeps, numbered in table order.
#[derive(Clone, Copy)]
pub struct StreamSource<'a> {
    pub path: &'a Path,
    pub keep: &'a (dyn Fn(&ScoredDecision) -> bool + Sync),
}

impl StreamSource<'_> {
    /// `f(i, row)` for every kept row, `i` its number among the kept rows.
    fn each(
        &self,
        columns: ScoredColumns,
        mut f: impl FnMut(usize, &ScoredDecision) -> Result<(), GovernorError>,
    ) -> Result<(), GovernorError> {
        let mut i = 0;
        for_each_scored_batch(self.path, columns, |batch| {
            for r in batch.iter().filter(|r| (self.keep)(r)) {
                f(i, r)?;
                i += 1;
            }
            Ok(())
        })
    }

    /// The kept rows without their embeddings (pass 1).
    fn light_rows(&self) -> Result<Vec<ScoredDecision>, GovernorError> {
        let mut rows = read_scored_columns(self.path, ScoredColumns::NoEmbedding)?;
        rows.retain(|r| (self.keep)(r));
        Ok(rows)
    }
}

/// [`crate::train_governor`] on the rows of `source` read in batches (module docs).
pub fn train_governor_streamed(
    source: StreamSource,
    cfg: &GovernorConfig,
    stream: &StreamConfig,
    progress: &dyn Progress,
) -> Result<(Governor, TrainReport), GovernorError> {
    on_one_thread(|| train_streamed_inner(source, cfg, stream, progress))
}

fn train_streamed_inner(
    src: StreamSource,
    cfg: &GovernorConfig,
    stream: &StreamConfig,
    progress: &dyn Progress,
) -> Result<(Governor, TrainReport), GovernorError> {
    let t0 = Instant::now();
    crate::train::check_config(cfg)?;
    if stream.buffer_rows == 0 {
        return Err(GovernorError::Config {
            field: "buffer_rows",
            problem: "must be ≥ 1".into(),
        });
    }
    let rows = src.light_rows()?;
    if rows.is_empty() {
        return Err(GovernorError::Empty {
            what: "training table".into(),
        });
    }
    let mut prep = Prepared::new(&rows, None, cfg, 0)?;
    let mut is_train = vec![false; rows.len()];
    prep.split.tr.iter().for_each(|&i| is_train[i] = true);
    let (mean, std, d) = streamed_norm(src, &is_train, prep.split.tr.len())?;
    prep.d = d;
    let pw = pos_weight(cfg, &prep.split);
    let mut data = Streamed {
        src,
        y_va: prep.split.va.iter().map(|&i| prep.y[i]).collect(),
        y: prep.y.clone(),
        is_train,
        mean,
        std,
        pos_weight: pw,
        buffer_rows: stream.buffer_rows,
        orders: Vec::new(),
    };
    let fits = run_members(&mut data, cfg, d, progress)?;
    let norm = (pw, data.mean, data.std);
    finish(&rows, &prep, fits, norm, cfg, t0)
}

/// The standardisation of the training rows in two passes (mean, then std), and d.
fn streamed_norm(
    src: StreamSource,
    is_train: &[bool],
    n_train: usize,
) -> Result<(Vec<f32>, Vec<f32>, usize), GovernorError> {
    let mut mo: Option<Moments> = None;
    src.each(ScoredColumns::All, |i, r| {
        if is_train[i] {
            mo.get_or_insert_with(|| Moments::new(r.embedding.len()))
                .add_to_mean(&r.embedding);
        }
        Ok(())
    })?;
    let Some(mut mo) = mo else {
        return Err(GovernorError::Empty {
            what: "training split".into(),
        });
    };
    mo.divide_mean(n_train);
    src.each(ScoredColumns::All, |i, r| {
        if is_train[i] {
            mo.add_to_var(&r.embedding);
        }
        Ok(())
    })?;
    let (mean, std) = mo.finish(n_train);
    let d = mean.len();
    Ok((mean, std, d))
}

/// The epochs' passes over the table.
struct Streamed<'a> {
    src: StreamSource<'a>,
    is_train: Vec<bool>,
    y: Vec<bool>,
    y_va: Vec<bool>,
    mean: Vec<f32>,
    std: Vec<f32>,
    pos_weight: f64,
    buffer_rows: usize,
    /// Each buffer position's minibatch order, kept from epoch to epoch.
    orders: Vec<Vec<u32>>,
}

/// Standardised training rows waiting for their shuffled minibatches.
struct Buffer {
    x: Vec<f32>,
    y: Vec<f32>,
    w: Vec<f32>,
    d: usize,
}

impl Buffer {
    /// AdamW steps over the buffer in the order `order` reshuffled (the permutation this
    /// buffer position had last epoch, as the in-memory path reshuffles its order), then
    /// empties it; (loss sum, minibatches).
    fn flush(
        &mut self,
        vars: &Vars,
        opt: &mut AdamW,
        (rng, order): (&mut ChaCha8Rng, &mut Vec<u32>),
        batch_size: usize,
    ) -> Result<(f64, usize), GovernorError> {
        let n = self.y.len();
        if n == 0 {
            return Ok((0.0, 0));
        }
        let dev = &Device::Cpu;
        // The tensor takes the buffer's storage (no second copy of buffer × d floats).
        let x = Tensor::from_vec(std::mem::take(&mut self.x), (n, self.d), dev)?;
        let y = Tensor::from_slice(&self.y, n, dev)?;
        let w = Tensor::from_slice(&self.w, n, dev)?;
        if order.len() != n {
            *order = (0..n as u32).collect();
        }
        order.shuffle(rng);
        let out = run_minibatches(vars, opt, (&x, &y, &w), order, batch_size)?;
        drop(x);
        self.x.reserve_exact(n * self.d);
        self.y.clear();
        self.w.clear();
        Ok(out)
    }
}

impl EpochData for Streamed<'_> {
    fn train_epoch(
        &mut self,
        vars: &Vars,
        opt: &mut AdamW,
        rng: &mut ChaCha8Rng,
        batch_size: usize,
    ) -> Result<f64, GovernorError> {
        let (mean, std, cap) = (&self.mean, &self.std, self.buffer_rows);
        let (is_train, y, pw) = (&self.is_train, &self.y, self.pos_weight);
        let orders = &mut self.orders;
        let mut k = 0usize;
        let mut order_of = |k: usize| {
            if orders.len() <= k {
                orders.resize_with(k + 1, Vec::new);
            }
            std::mem::take(&mut orders[k])
        };
        let d = mean.len();
        let mut buf = Buffer {
            x: Vec::with_capacity(cap.min(y.len()) * d),
            y: Vec::new(),
            w: Vec::new(),
            d,
        };
        let (mut sum, mut batches) = (0.0f64, 0usize);
        let mut done = Vec::new();
        self.src.each(ScoredColumns::All, |i, r| {
            if !is_train[i] {
                return Ok(());
            }
            standardise_into(&mut buf.x, &r.embedding, mean, std);
            buf.y.push(f32::from(u8::from(y[i])));
            buf.w.push(loss_weight(y[i], pw));
            if buf.y.len() >= cap {
                let mut order = order_of(k);
                let (s, b) = buf.flush(vars, opt, (rng, &mut order), batch_size)?;
                done.push((k, order));
                (sum, batches, k) = (sum + s, batches + b, k + 1);
            }
            Ok(())
        })?;
        let mut order = order_of(k);
        let (s, b) = buf.flush(vars, opt, (rng, &mut order), batch_size)?;
        done.push((k, order));
        for (k, order) in done {
            self.orders[k] = order;
        }
        Ok((sum + s) / (batches + b).max(1) as f64)
    }

    fn val_scores(&mut self, snap: &MlpTensors) -> Result<Vec<f64>, GovernorError> {
        let (mean, std) = (&self.mean, &self.std);
        let d = mean.len();
        // 4096 rows a chunk, as `probabilities` chunks the in-memory validation tensor.
        let chunk = 4096;
        let mut x = Vec::with_capacity(chunk * d);
        let mut out = Vec::with_capacity(self.y_va.len());
        let score = |x: &mut Vec<f32>, out: &mut Vec<f64>| -> Result<(), GovernorError> {
            let n = x.len() / d.max(1);
            if n > 0 {
                out.extend(probabilities(
                    snap,
                    &Tensor::from_slice(x, (n, d), &Device::Cpu)?,
                )?);
            }
            x.clear();
            Ok(())
        };
        let is_train = &self.is_train;
        self.src.each(ScoredColumns::All, |i, r| {
            if !is_train[i] {
                standardise_into(&mut x, &r.embedding, mean, std);
                if x.len() >= chunk * d {
                    score(&mut x, &mut out)?;
                }
            }
            Ok(())
        })?;
        score(&mut x, &mut out)?;
        Ok(out)
    }

    fn y_val(&self) -> &[bool] {
        &self.y_va
    }

    fn reset_order(&mut self) {
        self.orders.clear();
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{synthetic_scored, train_governor, SyntheticConfig};
    use gvla_core::NoProgress;

    #[test]
    fn streamed_training_matches_the_in_memory_split_norm_and_quality() {
        let (train, _) = synthetic_scored(&SyntheticConfig {
            d: 24,
            n_train: 9000,
            n_test: 0,
            ..Default::default()
        });
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("train.parquet");
        gvla_data::write_scored(&path, &train).unwrap();
        let cfg = GovernorConfig {
            hidden: 32,
            epochs: 6,
            ..Default::default()
        };
        let (g_mem, r_mem) = train_governor(&train, &cfg, &NoProgress).unwrap();
        let src = StreamSource {
            path: &path,
            keep: &|_| true,
        };
        let stream = StreamConfig { buffer_rows: 1500 };
        let (g_str, r_str) = train_governor_streamed(src, &cfg, &stream, &NoProgress).unwrap();
        assert_eq!(r_str.epsilon_90, r_mem.epsilon_90);
        let split = |r: &TrainReport| (r.n_train, r.n_val, r.train_scenes, r.val_scenes);
        assert_eq!(split(&r_str), split(&r_mem));
        assert_eq!(r_str.train_positives, r_mem.train_positives);
        assert_eq!(r_str.pos_weight, r_mem.pos_weight);
        assert_eq!(g_str.norm(), g_mem.norm(), "same mean and std, bit for bit");
        let (a, b) = (r_str.best_val_auroc, r_mem.best_val_auroc);
        assert!(
            a > 0.7 && (a - b).abs() < 0.03,
            "streamed {a} vs in memory {b}"
        );
        let loss = |r: &TrainReport| r.members[0].history.last().unwrap().train_loss;
        let (la, lb) = (loss(&r_str), loss(&r_mem));
        assert!(
            (la - lb).abs() < 0.1 * lb,
            "loss streamed {la} vs in memory {lb}"
        );
        // One buffer holding the whole split: no difference in order left, the same bits
        // for every network of the ensemble (each starts from the identity order).
        let whole = StreamConfig { buffer_rows: 9000 };
        let (_, r_one) = train_governor_streamed(src, &cfg, &whole, &NoProgress).unwrap();
        assert_eq!(r_mem.members.len(), cfg.members);
        assert_eq!(r_one.members, r_mem.members);
    }
}
