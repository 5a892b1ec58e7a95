//! A seeded synthetic scored-decisions table with a *known* failure function, for testing
//! routers without a policy. Documented in `docs/governor.md`.
//!
//! Each scene draws a latent c ~ N(0, I_q); a decision's embedding is x = A c + e with
//! e ~ N(0, I_d) and a fixed random A (d×q, entries N(0, 1/q)). The base ADE is
//! `exp(0.3 + 0.5·s·g(x) + 0.35·n)`, n ~ N(0, 1), with the failure function
//! `g(x) = 1.5·relu(u₁·x) + 0.75·|u₂·x|` for fixed random unit vectors u₁, u₂ and signal
//! strength s (s = 0: the ADE does not depend on the embedding at all). The withheld
//! region (`de`) is shifted by `shift` along a unit direction orthogonal to u₁ and u₂ and
//! has 1.3× wider scene latents: an anomaly detector sees every decision there as novel,
//! while the failure function is unchanged. The slow policy is worse on easy decisions and
//! better on hard ones: `slow_ade = 0.6·base_ade + 1.2 + 0.3·|n'|`. Latencies mimic Table I:
//! base N(3530, 150) ms (prefill 62%), slow N(4630, 580) ms. `scene_embedding` = c + 0.1·noise.

use gvla_data::ScoredDecision;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
use serde::{Deserialize, Serialize};

/// Settings of the synthetic table.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SyntheticConfig {
    pub d: usize,
    pub scene_dim: usize,
    pub n_train: usize,
    pub n_test: usize,
    pub decisions_per_scene: usize,
    /// Strength s of the failure signal in the embedding (0: none).
    pub signal: f64,
    /// Mean shift of the withheld region, in units of the per-coordinate noise.
    pub shift: f64,
    pub seed: u64,
}

impl Default for SyntheticConfig {
    fn default() -> Self {
        Self {
            d: 64,
            scene_dim: 16,
            n_train: 8000,
            n_test: 4000,
            decisions_per_scene: 10,
            signal: 1.0,
            shift: 3.0,
            seed: 0,
        }
    }
}

fn normal(rng: &mut ChaCha8Rng) -> f64 {
    StandardNormal.sample(rng)
}

fn unit(rng: &mut ChaCha8Rng, d: usize, orthogonal_to: &[Vec<f64>]) -> Vec<f64> {
    let mut v: Vec<f64> = (0..d).map(|_| normal(rng)).collect();
    for u in orthogonal_to {
        let p: f64 = v.iter().zip(u).map(|(a, b)| a * b).sum();
        v.iter_mut().zip(u).for_each(|(a, b)| *a -= p * b);
    }
    let n = v.iter().map(|a| a * a).sum::<f64>().sqrt().max(1e-12);
    v.iter_mut().for_each(|a| *a /= n);
    v
}

struct World {
    a: Vec<f64>, // d×q
    u1: Vec<f64>,
    u2: Vec<f64>,
    shift_dir: Vec<f64>,
}

fn dot(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

/// Decisions `range` of one region (scene latent `c` carried between calls: a scene may
/// straddle two chunks).
struct Region<'a> {
    cfg: &'a SyntheticConfig,
    w: &'a World,
    name: &'a str,
    shifted: bool,
}

impl Region<'_> {
    fn rows(
        &self,
        range: std::ops::Range<usize>,
        c: &mut [f64],
        rng: &mut ChaCha8Rng,
    ) -> Vec<ScoredDecision> {
        let (cfg, w, name, shifted) = (self.cfg, self.w, self.name, self.shifted);
        let (d, q) = (cfg.d, cfg.scene_dim);
        let per = cfg.decisions_per_scene.max(1);
        let mut out = Vec::with_capacity(range.len());
        for i in range {
            let (scene, k) = (i / per, i % per);
            if k == 0 {
                let spread = if shifted { 1.3 } else { 1.0 };
                c.iter_mut().for_each(|v| *v = spread * normal(rng));
            }
            let x: Vec<f64> = (0..d)
                .map(|j| {
                    let s = if shifted {
                        cfg.shift * w.shift_dir[j]
                    } else {
                        0.0
                    };
                    dot(&w.a[j * q..(j + 1) * q], c) + normal(rng) + s
                })
                .collect();
            let g = 1.5 * dot(&w.u1, &x).max(0.0) + 0.75 * dot(&w.u2, &x).abs();
            let base_ade = (0.3 + 0.5 * cfg.signal * g + 0.35 * normal(rng)).exp();
            let base_latency_ms = (3530.0 + 150.0 * normal(rng)).max(1.0);
            out.push(ScoredDecision {
                decision_id: format!("{name}-s{scene:06}-{k:02}"),
                scene_id: format!("{name}-s{scene:06}"),
                region: name.to_string(),
                base_ade,
                slow_ade: Some(0.6 * base_ade + 1.2 + 0.3 * normal(rng).abs()),
                base_latency_ms,
                slow_latency_ms: Some((4630.0 + 580.0 * normal(rng)).max(1.0)),
                embedding: x.iter().map(|&v| v as f32).collect(),
                scene_embedding: Some(c.iter().map(|&v| (v + 0.1 * normal(rng)) as f32).collect()),
                base_prefill_ms: Some(0.62 * base_latency_ms),
                event: Some("synthetic".into()),
                ..Default::default()
            });
        }
        out
    }
}

/// The synthetic pair generated chunk by chunk, for tables larger than memory (`gvla
/// governor synth`): the training region's chunks, then the test region's, draw the same
/// random numbers in the same order as [`synthetic_scored`], so the rows are identical.
pub struct SyntheticStream {
    cfg: SyntheticConfig,
    w: World,
    rng: ChaCha8Rng,
    c: Vec<f64>,
    /// Decisions of the training and the test region generated so far.
    done: [usize; 2],
}

impl SyntheticStream {
    pub fn new(cfg: &SyntheticConfig) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed);
        let (d, q) = (cfg.d.max(3), cfg.scene_dim.max(1));
        let scale = 1.0 / (q as f64).sqrt();
        let a = (0..d * q).map(|_| scale * normal(&mut rng)).collect();
        let u1 = unit(&mut rng, d, &[]);
        let u2 = unit(&mut rng, d, std::slice::from_ref(&u1));
        let shift_dir = unit(&mut rng, d, &[u1.clone(), u2.clone()]);
        let w = World {
            a,
            u1,
            u2,
            shift_dir,
        };
        let cfg = SyntheticConfig {
            d,
            scene_dim: q,
            ..cfg.clone()
        };
        Self {
            c: vec![0.0; q],
            cfg,
            w,
            rng,
            done: [0, 0],
        }
    }

    /// The next at most `max` decisions of the training region `us`; empty once all
    /// `n_train` are out.
    pub fn next_train(&mut self, max: usize) -> Vec<ScoredDecision> {
        self.next(0, max)
    }

    /// The next at most `max` decisions of the withheld region `de`; empty once all
    /// `n_test` are out. The training region comes first in the random stream: what is
    /// left of it is drawn (and dropped) first.
    pub fn next_test(&mut self, max: usize) -> Vec<ScoredDecision> {
        while !self.next_train(4096).is_empty() {}
        self.next(1, max)
    }

    fn next(&mut self, which: usize, max: usize) -> Vec<ScoredDecision> {
        let n = [self.cfg.n_train, self.cfg.n_test][which];
        let start = self.done[which];
        let end = (start + max).min(n);
        if start == 0 && end > 0 {
            self.c.iter_mut().for_each(|v| *v = 0.0);
        }
        let region = Region {
            cfg: &self.cfg,
            w: &self.w,
            name: ["us", "de"][which],
            shifted: which == 1,
        };
        let rows = region.rows(start..end, &mut self.c, &mut self.rng);
        self.done[which] = end;
        rows
    }
}

/// (training region `us`, withheld shifted region `de`), deterministic in `cfg.seed`.
pub fn synthetic_scored(cfg: &SyntheticConfig) -> (Vec<ScoredDecision>, Vec<ScoredDecision>) {
    let mut s = SyntheticStream::new(cfg);
    let train = s.next_train(cfg.n_train);
    let test = s.next_test(cfg.n_test);
    (train, test)
}
