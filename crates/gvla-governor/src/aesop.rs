//! AESOP-style baseline (Sinha et al.): a decision is anomalous when its embedding is far,
//! in cosine similarity, from the nominal experience seen in training. Score = 1 − mean
//! cosine similarity to the k most similar embeddings of the nominal memory bank.
//! Higher = more anomalous.

use candle_core::{Device, Tensor};

use crate::linalg::matmul_f32;
use crate::GovernorError;

/// A fitted nearest-neighbour memory bank of unit-normalised nominal embeddings.
#[derive(Debug, Clone)]
pub struct Aesop {
    d: usize,
    k: usize,
    m: usize,
    /// m×d, row-major, unit rows (zero rows stay zero: similarity 0 to everything).
    bank: Vec<f32>,
}

fn normalise(x: &[f32]) -> Vec<f32> {
    let n = x.iter().map(|v| v * v).sum::<f32>().sqrt();
    if n > 0.0 {
        x.iter().map(|v| v / n).collect()
    } else {
        x.to_vec()
    }
}

/// Mean of the `k` largest values of `sims`, skipping the indices where `skip(j)`.
fn top_k_mean(sims: &[f32], k: usize, skip: impl Fn(usize) -> bool) -> f64 {
    let mut top: Vec<f32> = Vec::with_capacity(k + 1);
    for (j, &s) in sims.iter().enumerate() {
        if skip(j) {
            continue;
        }
        if top.len() < k {
            top.push(s);
            top.sort_by(|a, b| b.total_cmp(a));
        } else if top.last().is_some_and(|&last| s > last) {
            top.pop();
            let pos = top.partition_point(|&t| t >= s);
            top.insert(pos, s);
        }
    }
    top.iter().map(|&v| f64::from(v)).sum::<f64>() / top.len().max(1) as f64
}

impl Aesop {
    /// A bank of the nominal embeddings `nominal` (all one length), k nearest neighbours.
    pub fn fit(nominal: &[&[f32]], k: usize) -> Result<Self, GovernorError> {
        let d = nominal
            .first()
            .map(|r| r.len())
            .ok_or_else(|| GovernorError::Empty {
                what: "AESOP nominal memory bank".into(),
            })?;
        if k == 0 || k >= nominal.len() {
            return Err(GovernorError::Config {
                field: "aesop_k",
                problem: format!("k = {k} must be in 1..{} (bank size)", nominal.len()),
            });
        }
        let mut bank = Vec::with_capacity(nominal.len() * d);
        for (row, r) in nominal.iter().enumerate() {
            if r.len() != d {
                return Err(GovernorError::Dimension {
                    row,
                    decision_id: String::new(),
                    len: r.len(),
                    expected: d,
                });
            }
            bank.extend(normalise(r));
        }
        Ok(Self {
            d,
            k,
            m: nominal.len(),
            bank,
        })
    }

    pub fn bank_size(&self) -> usize {
        self.m
    }

    /// Scores many queries. With `groups = Some((bank_groups, query_groups))`, bank entries
    /// of the query's own group are skipped: leave-one-scene-out scoring of training
    /// decisions, whose scene neighbours are near duplicates of themselves.
    pub fn score_batch(
        &self,
        queries: &[&[f32]],
        groups: Option<(&[u32], &[u32])>,
    ) -> Result<Vec<f64>, GovernorError> {
        if let Some((b, q)) = groups {
            if b.len() != self.m || q.len() != queries.len() {
                return Err(GovernorError::Length {
                    scores: q.len(),
                    labels: queries.len(),
                });
            }
        }
        let bank_t = Tensor::from_slice(&self.bank, (self.m, self.d), &Device::Cpu)?
            .t()?
            .contiguous()?;
        let mut out = Vec::with_capacity(queries.len());
        let chunk = 512;
        for (c, qs) in queries.chunks(chunk).enumerate() {
            let mut q = Vec::with_capacity(qs.len() * self.d);
            for r in qs {
                if r.len() != self.d {
                    return Err(GovernorError::InputDim {
                        len: r.len(),
                        expected: self.d,
                    });
                }
                q.extend(normalise(r));
            }
            let sims = matmul_f32(&q, qs.len(), self.d, &bank_t)?;
            for (i, row) in sims.chunks(self.m).enumerate() {
                let qi = c * chunk + i;
                let skip = |j: usize| groups.is_some_and(|(b, q)| b[j] == q[qi]);
                out.push(1.0 - top_k_mean(row, self.k, skip));
            }
        }
        Ok(out)
    }

    /// Score of one query without candle (the per-decision cost online).
    pub fn score(&self, x: &[f32]) -> Result<f64, GovernorError> {
        if x.len() != self.d {
            return Err(GovernorError::InputDim {
                len: x.len(),
                expected: self.d,
            });
        }
        let q = normalise(x);
        let sims: Vec<f32> = self
            .bank
            .chunks(self.d)
            .map(|b| b.iter().zip(&q).map(|(a, c)| a * c).sum())
            .collect();
        Ok(1.0 - top_k_mean(&sims, self.k, |_| false))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn top_k_and_leave_one_out_by_hand() {
        assert!((top_k_mean(&[0.1, 0.9, 0.5, 0.7], 2, |_| false) - 0.8).abs() < 1e-6);
        assert!((top_k_mean(&[0.1, 0.9, 0.5, 0.7], 2, |j| j == 1) - 0.6).abs() < 1e-6);
        let bank: Vec<Vec<f32>> = vec![vec![1.0, 0.0], vec![0.0, 1.0], vec![1.0, 1.0]];
        let refs: Vec<&[f32]> = bank.iter().map(|v| v.as_slice()).collect();
        let a = Aesop::fit(&refs, 1).unwrap();
        // Query along x: nearest is [1, 0] with similarity 1 → score 0; scaled copies equal.
        assert!(a.score(&[3.0, 0.0]).unwrap().abs() < 1e-6);
        let b = a
            .score_batch(&[&[3.0, 0.0]], Some((&[7, 8, 9], &[7])))
            .unwrap();
        // Without itself, the nearest is [1,1]/√2: similarity 1/√2.
        assert!((b[0] - (1.0 - 0.5f64.sqrt())).abs() < 1e-6);
    }
}
