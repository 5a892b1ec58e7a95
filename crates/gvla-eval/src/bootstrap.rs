//! Relative changes against π_b, the oracle gap captured, and their scene-level bootstrap
//! 95% intervals.
//!
//! A resample draws as many scenes as the test set has, uniformly with replacement, and
//! keeps every decision of each drawn scene (decisions of one scene are strongly
//! correlated, so resampling decisions would understate the spread). Every statistic of
//! every row is recomputed on the same resamples (paired), and the interval is the 2.5th
//! and 97.5th percentile (numpy's linear interpolation) of the finite resampled values.

use std::collections::HashMap;

use gvla_data::ScoredDecision;
use gvla_governor::RankedScores;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::strategy::{Interval, StrategyKey, StrategyMetrics};
use crate::EvalError;

/// Added to `EvalConfig::seed` for the resampling stream.
const SEED_OFFSET: u64 = 0x0b00_757a;

/// How the intervals were computed (`metrics.json` → `bootstrap`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BootstrapInfo {
    /// Resamples drawn (0: no intervals).
    pub resamples: usize,
    pub seed: u64,
    /// The resampling unit and how many of them the test set has.
    pub unit: String,
    pub scenes: usize,
    /// Two-sided level of the percentile intervals.
    pub level: f64,
}

fn rel(x: Option<f64>, base: Option<f64>) -> Option<f64> {
    match (x, base) {
        (Some(x), Some(b)) if b != 0.0 && x.is_finite() => Some(x / b - 1.0),
        _ => None,
    }
}

/// (ADE_πb − x) / (ADE_πb − ADE_oracle); undefined (`None`) unless the oracle beats π_b: a
/// share of a gap that does not exist (or is negative, where π_s is worse on the long tail
/// than π_b) would flip sign and blow up, and mean nothing.
fn gap(x: f64, base: f64, oracle: f64) -> Option<f64> {
    let d = base - oracle;
    (d > 0.0 && d.is_finite() && x.is_finite()).then_some((base - x) / d)
}

fn index_of(rows: &[StrategyMetrics], key: StrategyKey) -> Option<usize> {
    rows.iter().position(|r| r.key == key)
}

/// Fills `ade_mean_rel`, `ade90_mean_rel` and `gap_captured` of every row from the full test
/// set (π_b only and the oracle must be among `rows` for the relative changes and the gap).
pub(crate) fn point_estimates(rows: &mut [StrategyMetrics]) {
    let base =
        index_of(rows, StrategyKey::BaseOnly).map(|i| (rows[i].ade_mean, rows[i].ade90_mean));
    let oracle = index_of(rows, StrategyKey::Oracle).map(|i| rows[i].ade_mean);
    for r in rows.iter_mut() {
        r.ade_mean_rel = rel(Some(r.ade_mean), base.map(|b| b.0));
        r.ade90_mean_rel = rel(r.ade90_mean, base.and_then(|b| b.1));
        r.gap_captured = match (base, oracle) {
            (Some((b, _)), Some(o)) => gap(r.ade_mean, b, o),
            _ => None,
        };
    }
}

/// 2.5th / 97.5th percentiles of the finite values; `None` where there are none.
pub(crate) fn percentile_interval(xs: &[f64]) -> Option<Interval> {
    let v: Vec<f64> = xs.iter().copied().filter(|x| x.is_finite()).collect();
    let lo = gvla_core::percentile(&v, 2.5)?;
    let hi = gvla_core::percentile(&v, 97.5)?;
    Some([lo, hi])
}

/// Per-scene sums of a per-decision quantity (optionally over a mask).
fn scene_sums(scene_of: &[usize], n_scenes: usize, xs: &[f64], mask: &[bool]) -> Vec<f64> {
    let mut s = vec![0.0; n_scenes];
    for ((&g, &x), &m) in scene_of.iter().zip(xs).zip(mask) {
        if m {
            s[g] += x;
        }
    }
    s
}

fn dot(a: &[f64], w: &[f64]) -> f64 {
    a.iter().zip(w).map(|(x, c)| x * c).sum()
}

/// The resampled statistics of one row: rel, rel90, gap, AUROC, AUPRC.
#[derive(Default)]
struct Draws([Vec<f64>; 5]);

/// Per-scene sums of every row, and the routers' rankings, computed once.
struct Prepared {
    scene_of: Vec<usize>,
    n_scene: Vec<f64>,
    tail_scene: Vec<f64>,
    /// Per row: (Σ ADE, Σ ADE over the long tail) per scene.
    sums: Vec<(Vec<f64>, Vec<f64>)>,
    ranked: Vec<Option<RankedScores>>,
}

fn prepare(
    test: &[ScoredDecision],
    long_tail: &[bool],
    rows: &[StrategyMetrics],
) -> Result<Prepared, EvalError> {
    let mut ids: HashMap<&str, usize> = HashMap::new();
    let scene_of: Vec<usize> = test
        .iter()
        .map(|r| {
            let next = ids.len();
            *ids.entry(r.scene_id.as_str()).or_insert(next)
        })
        .collect();
    let s = ids.len();
    let all = vec![true; test.len()];
    let ones = vec![1.0; test.len()];
    let sums = rows
        .iter()
        .map(|r| {
            (
                scene_sums(&scene_of, s, &r.per_decision_ade, &all),
                scene_sums(&scene_of, s, &r.per_decision_ade, long_tail),
            )
        })
        .collect();
    let ranked = rows
        .iter()
        .map(|r| {
            r.router
                .as_ref()
                .map(|m| RankedScores::new(&m.test_scores, long_tail))
                .transpose()
        })
        .collect::<Result<_, _>>()
        .map_err(|source| EvalError::Router {
            strategy: "bootstrap".into(),
            source,
        })?;
    Ok(Prepared {
        n_scene: scene_sums(&scene_of, s, &ones, &all),
        tail_scene: scene_sums(&scene_of, s, &ones, long_tail),
        scene_of,
        sums,
        ranked,
    })
}

impl Prepared {
    /// Appends every row's statistics on the resample with scene multiplicities `counts`
    /// (`bi`, `oi`: the rows of π_b only and the oracle).
    fn draw(
        &self,
        counts: &[f64],
        weights: &mut [f64],
        (bi, oi): (usize, usize),
        out: &mut [Draws],
    ) {
        let (n, nt) = (dot(&self.n_scene, counts), dot(&self.tail_scene, counts));
        let mean: Vec<f64> = self.sums.iter().map(|(a, _)| dot(a, counts) / n).collect();
        let tail: Vec<f64> = self.sums.iter().map(|(_, t)| dot(t, counts) / nt).collect();
        for (w, &g) in weights.iter_mut().zip(&self.scene_of) {
            *w = counts[g];
        }
        let nan = f64::NAN;
        for (k, d) in out.iter_mut().enumerate() {
            d.0[0].push(rel(Some(mean[k]), Some(mean[bi])).unwrap_or(nan));
            d.0[1].push(rel(Some(tail[k]), Some(tail[bi])).unwrap_or(nan));
            d.0[2].push(gap(mean[k], mean[bi], mean[oi]).unwrap_or(nan));
            if let Some(r) = &self.ranked[k] {
                let (auc, ap) = r.auroc_ap(Some(weights));
                d.0[3].push(auc);
                d.0[4].push(ap);
            }
        }
    }
}

/// Scene-level bootstrap intervals of every row's relative changes and gap, and of each
/// score-based router's test AUROC and AUPRC (module docs). Call after [`point_estimates`].
pub(crate) fn scene_bootstrap(
    test: &[ScoredDecision],
    long_tail: &[bool],
    rows: &mut [StrategyMetrics],
    resamples: usize,
    seed: u64,
) -> Result<BootstrapInfo, EvalError> {
    let prep = prepare(test, long_tail, rows)?;
    let s = prep.n_scene.len();
    let info = BootstrapInfo {
        resamples,
        seed,
        unit: "scene".into(),
        scenes: s,
        level: 0.95,
    };
    let (Some(bi), Some(oi)) = (
        index_of(rows, StrategyKey::BaseOnly),
        index_of(rows, StrategyKey::Oracle),
    ) else {
        return Ok(info);
    };
    if resamples == 0 || s == 0 {
        return Ok(info);
    }
    let mut draws: Vec<Draws> = rows.iter().map(|_| Draws::default()).collect();
    let mut rng = ChaCha8Rng::seed_from_u64(seed.wrapping_add(SEED_OFFSET));
    let mut counts = vec![0.0; s];
    let mut weights = vec![0.0; test.len()];
    for _ in 0..resamples {
        counts.iter_mut().for_each(|c| *c = 0.0);
        for _ in 0..s {
            counts[rng.random_range(0..s)] += 1.0;
        }
        prep.draw(&counts, &mut weights, (bi, oi), &mut draws);
    }
    for (r, d) in rows.iter_mut().zip(&draws) {
        r.ade_mean_rel_ci = percentile_interval(&d.0[0]);
        r.ade90_mean_rel_ci = percentile_interval(&d.0[1]);
        // No interval for a gap the full test set does not have (see `gap`).
        r.gap_captured_ci = r.gap_captured.and(percentile_interval(&d.0[2]));
        if let Some(m) = r.router.as_mut() {
            m.test_auroc_ci = percentile_interval(&d.0[3]);
            m.test_auprc_ci = percentile_interval(&d.0[4]);
        }
    }
    Ok(info)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::strategy::{strategy_metrics, LatencyRule};

    /// 40 scenes of 5 decisions; the slow policy helps on the hard half of each scene.
    fn table() -> (Vec<ScoredDecision>, Vec<bool>) {
        let rows: Vec<ScoredDecision> = (0..200)
            .map(|i| {
                let base = 1.0 + f64::from(i % 5) + 0.1 * f64::from((i * 37) % 11);
                ScoredDecision {
                    decision_id: format!("d{i}"),
                    scene_id: format!("s{}", i / 5),
                    base_ade: base,
                    slow_ade: Some(if i % 5 >= 3 { 0.6 * base } else { base + 0.8 }),
                    base_latency_ms: 10.0,
                    slow_latency_ms: Some(40.0),
                    embedding: vec![0.0],
                    ..Default::default()
                }
            })
            .collect();
        let tail = rows.iter().map(|r| r.base_ade >= 4.0).collect();
        (rows, tail)
    }

    fn rows_of(test: &[ScoredDecision], tail: &[bool]) -> Vec<StrategyMetrics> {
        let n = test.len();
        let d = LatencyRule::Direct;
        let every_other: Vec<bool> = (0..n).map(|i| i % 2 == 0).collect();
        let mut rows = vec![
            strategy_metrics(StrategyKey::BaseOnly, test, &vec![false; n], tail, d).unwrap(),
            strategy_metrics(StrategyKey::Random, test, &every_other, tail, d).unwrap(),
            strategy_metrics(StrategyKey::Oracle, test, tail, tail, d).unwrap(),
        ];
        // A router row whose score is the base ADE plus scene-level noise.
        let mut m = strategy_metrics(StrategyKey::GovernorStored, test, tail, tail, d).unwrap();
        let scores: Vec<f64> = test
            .iter()
            .enumerate()
            .map(|(i, r)| r.base_ade + f64::from(((i / 5) * 13 % 7) as u8))
            .collect();
        let cal = gvla_governor::calibrate_fpr(&scores, tail, 0.05, "t").unwrap();
        let r = crate::evaluate::router_metrics("x".into(), &scores, tail, cal, 0.0, 50);
        m.router = Some(r.unwrap());
        rows.insert(2, m);
        rows
    }

    #[test]
    fn deterministic_for_a_seed_and_covering_the_point_estimate() {
        let (test, tail) = table();
        let run = |seed| {
            let mut rows = rows_of(&test, &tail);
            point_estimates(&mut rows);
            let info = scene_bootstrap(&test, &tail, &mut rows, 400, seed).unwrap();
            assert_eq!((info.scenes, info.resamples), (40, 400));
            rows
        };
        let (a, b, c) = (run(3), run(3), run(4));
        assert_eq!(a, b, "same seed, same intervals");
        assert_ne!(
            a[1].ade_mean_rel_ci, c[1].ade_mean_rel_ci,
            "another seed differs"
        );
        for r in &a {
            let checks = [
                (r.ade_mean_rel, r.ade_mean_rel_ci),
                (r.ade90_mean_rel, r.ade90_mean_rel_ci),
                (r.gap_captured, r.gap_captured_ci),
            ];
            for (p, ci) in checks {
                let (p, [lo, hi]) = (p.unwrap(), ci.unwrap());
                assert!(
                    lo <= p + 1e-12 && p <= hi + 1e-12,
                    "{}: {p} not in [{lo}, {hi}]",
                    r.name
                );
            }
        }
        // π_b only against itself: exactly 0; the oracle captures all of its own gap.
        assert_eq!(a[0].ade_mean_rel_ci, Some([0.0, 0.0]));
        let o = a.last().unwrap().gap_captured_ci.unwrap();
        assert!((o[0] - 1.0).abs() < 1e-12 && (o[1] - 1.0).abs() < 1e-12);
        let g = a[2].router.as_ref().unwrap();
        let [lo, hi] = g.test_auroc_ci.unwrap();
        assert!(lo <= g.test_auroc && g.test_auroc <= hi && hi - lo > 0.0);
        let [lo, hi] = g.test_auprc_ci.unwrap();
        assert!(lo <= g.test_auprc && g.test_auprc <= hi);
        // No resamples: no intervals.
        let mut rows = rows_of(&test, &tail);
        scene_bootstrap(&test, &tail, &mut rows, 0, 3).unwrap();
        assert!(rows.iter().all(|r| r.ade_mean_rel_ci.is_none()));
    }

    #[test]
    fn gap_captured_by_hand() {
        // π_b 4.0, oracle 3.0: a strategy at 3.75 captures 25% of the gap, one at 4.5 −50%.
        assert!((gap(3.75, 4.0, 3.0).unwrap() - 0.25).abs() < 1e-12);
        assert!((gap(4.5, 4.0, 3.0).unwrap() + 0.5).abs() < 1e-12);
        assert!(gap(3.5, 4.0, 4.0).is_none());
        assert!(
            gap(3.5, 4.0, 4.2).is_none(),
            "no gap where the oracle is worse"
        );
        let (test, tail) = table();
        let mut rows = rows_of(&test, &tail);
        point_estimates(&mut rows);
        let (b, o) = (rows[0].ade_mean, rows[3].ade_mean);
        let want = (b - rows[1].ade_mean) / (b - o);
        assert!((rows[1].gap_captured.unwrap() - want).abs() < 1e-12);
        assert_eq!(rows[0].gap_captured, Some(0.0));
        assert_eq!(rows[3].gap_captured, Some(1.0));
        assert!((rows[1].ade_mean_rel.unwrap() - (rows[1].ade_mean / b - 1.0)).abs() < 1e-12);
    }
}
