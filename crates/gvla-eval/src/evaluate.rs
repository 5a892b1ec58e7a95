//! `evaluate`: every routing strategy of Table I on a withheld test region, in one run.

use std::time::Instant;

use gvla_data::ScoredDecision;
use gvla_governor::{epsilon_90, labels, rates_at, roc_curve, Governor, Roc};
use rand::seq::SliceRandom;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use crate::report::{EvalReport, ScatterPoint};
use crate::routers::{self, median_cost_ms};
use crate::strategy::{strategy_metrics, LatencyRule, RouterMetrics, StrategyMetrics};
use crate::{EvalConfig, EvalError};

fn check_dims(
    train: &[ScoredDecision],
    test: &[ScoredDecision],
    d: usize,
) -> Result<(), EvalError> {
    for (table, rows) in [("training", train), ("test", test)] {
        if let Some((row, r)) = rows
            .iter()
            .enumerate()
            .find(|(_, r)| r.embedding.len() != d)
        {
            return Err(EvalError::Dimension {
                table,
                row,
                decision_id: r.decision_id.clone(),
                len: r.embedding.len(),
                expected: d,
            });
        }
    }
    Ok(())
}

fn check_config(cfg: &EvalConfig) -> Result<(), EvalError> {
    let bad = |field, problem: String| Err(EvalError::Config { field, problem });
    if !(cfg.target_fpr > 0.0 && cfg.target_fpr < 1.0) {
        return bad(
            "target_fpr",
            format!("{} is outside (0, 1)", cfg.target_fpr),
        );
    }
    if let Some(r) = cfg.random_rate {
        if !(0.0..=1.0).contains(&r) {
            return bad("random_rate", format!("{r} is outside [0, 1]"));
        }
    }
    Ok(())
}

/// Routes exactly round(rate·n) decisions, chosen by a seeded shuffle.
fn random_routes(n: usize, rate: f64, seed: u64) -> Vec<bool> {
    let k = (rate * n as f64).round() as usize;
    let mut idx: Vec<usize> = (0..n).collect();
    idx.shuffle(&mut ChaCha8Rng::seed_from_u64(seed));
    let mut routes = vec![false; n];
    for &i in idx.iter().take(k) {
        routes[i] = true;
    }
    routes
}

/// Test ROC, AUROC and the operating point of `score > threshold`.
fn router_metrics(
    input: String,
    scores: &[f64],
    y: &[bool],
    calibration: gvla_governor::Calibration,
    cost_ms: f64,
    cfg: &EvalConfig,
) -> Result<RouterMetrics, EvalError> {
    let threshold = calibration.threshold;
    let rates = rates_at(scores, y, threshold).map_err(|source| EvalError::Router {
        strategy: input.clone(),
        source,
    })?;
    // A test set without both classes has no ROC curve: reported as NaN, not as an error.
    let roc = roc_curve(scores, y).unwrap_or(Roc {
        fpr: vec![],
        tpr: vec![],
        thresholds: vec![],
    });
    let auc = if roc.fpr.is_empty() {
        f64::NAN
    } else {
        roc.auc()
    };
    Ok(RouterMetrics {
        input,
        threshold,
        calibration,
        test_auroc: auc,
        test_tpr: rates.tpr,
        test_fpr: rates.fpr,
        cost_ms,
        roc: roc.thinned(cfg.roc_points),
    })
}

fn with_router(mut m: StrategyMetrics, r: RouterMetrics) -> StrategyMetrics {
    m.router = Some(r);
    m
}

/// Evaluates base only, slow only, random, Mahalanobis, AESOP, the governor and the oracle
/// on `test`, with ε_90 and the anomaly detectors' thresholds from `train` (§V-A).
pub fn evaluate(
    train: &[ScoredDecision],
    test: &[ScoredDecision],
    governor: &Governor,
    cfg: &EvalConfig,
) -> Result<EvalReport, EvalError> {
    let t0 = Instant::now();
    check_config(cfg)?;
    if train.is_empty() {
        return Err(EvalError::Empty { what: "training" });
    }
    if test.is_empty() {
        return Err(EvalError::Empty { what: "test" });
    }
    check_dims(train, test, governor.dim())?;
    let eps = epsilon_90(train).map_err(|source| EvalError::Router {
        strategy: "oracle".into(),
        source,
    })?;
    if (eps - governor.epsilon_90()).abs() > 1e-9 * eps.abs().max(1.0) {
        tracing::warn!(
            train = eps,
            governor = governor.epsilon_90(),
            "ε_90 of the training table differs from the governor's"
        );
    }
    let (y_train, y_test) = (labels(train, eps), labels(test, eps));
    let n = test.len();
    let oracle_rate = y_test.iter().filter(|&&b| b).count() as f64 / n as f64;
    let direct = LatencyRule::Direct;
    let mut rows = vec![
        strategy_metrics("π_b only", test, &vec![false; n], &y_test, direct)?,
        strategy_metrics("π_s only", test, &vec![true; n], &y_test, direct)?,
    ];
    let rate = cfg.random_rate.unwrap_or(oracle_rate);
    rows.push(strategy_metrics(
        "Random",
        test,
        &random_routes(n, rate, cfg.seed),
        &y_test,
        direct,
    )?);
    let router = |cost_ms| LatencyRule::Router {
        cost_ms,
        routed: cfg.routed_latency,
    };

    let (maha, maha_cost, maha_fit) = routers::mahalanobis(train, test, &y_train, cfg)?;
    let routes: Vec<bool> = maha
        .test
        .iter()
        .map(|&s| s > maha.calibration.threshold)
        .collect();
    let m = strategy_metrics("Mahalanobis", test, &routes, &y_test, router(maha_cost))?;
    rows.push(with_router(
        m,
        router_metrics(
            maha.input,
            &maha.test,
            &y_test,
            maha.calibration,
            maha_cost,
            cfg,
        )?,
    ));

    let (aesop, aesop_cost) = routers::aesop(train, test, &y_train, cfg)?;
    let routes: Vec<bool> = aesop
        .test
        .iter()
        .map(|&s| s > aesop.calibration.threshold)
        .collect();
    let m = strategy_metrics("AESOP", test, &routes, &y_test, router(aesop_cost))?;
    rows.push(with_router(
        m,
        router_metrics(
            aesop.input,
            &aesop.test,
            &y_test,
            aesop.calibration,
            aesop_cost,
            cfg,
        )?,
    ));

    let ge = |source| EvalError::Router {
        strategy: "governor".into(),
        source,
    };
    let emb: Vec<&[f32]> = test.iter().map(|r| r.embedding.as_slice()).collect();
    let gov: Vec<f64> = governor
        .score_batch(&emb)
        .map_err(ge)?
        .into_iter()
        .map(f64::from)
        .collect();
    let gov_cost = if cfg.measure_router_cost {
        median_cost_ms(&emb, cfg.router_cost_samples, |x| {
            governor.score(x).map(|_| ()).map_err(ge)
        })?
    } else {
        0.0
    };
    let alpha = f64::from(governor.threshold());
    let routes: Vec<bool> = gov.iter().map(|&s| s > alpha).collect();
    let mut cal = governor.calibration().clone();
    cal.threshold = alpha; // the f32 threshold actually applied
    let m = strategy_metrics("Governor (ours)", test, &routes, &y_test, router(gov_cost))?;
    rows.push(with_router(
        m,
        router_metrics("embedding".into(), &gov, &y_test, cal, gov_cost, cfg)?,
    ));
    rows.push(strategy_metrics("Oracle", test, &y_test, &y_test, direct)?);

    let scatter = scatter_points(test, &gov, &y_test, cfg);
    Ok(EvalReport {
        config: cfg.clone(),
        n_train: train.len(),
        n_test: n,
        epsilon_90: eps,
        oracle_rate,
        random_rate: rate,
        governor_threshold: alpha,
        mahalanobis: maha_fit.stats(),
        strategies: rows,
        seconds: t0.elapsed().as_secs_f64(),
        scatter,
    })
}

/// (base ADE, governor probability, long-tail) of at most `scatter_points` test decisions.
fn scatter_points(
    test: &[ScoredDecision],
    gov: &[f64],
    y: &[bool],
    cfg: &EvalConfig,
) -> Vec<ScatterPoint> {
    let mut idx: Vec<usize> = (0..test.len()).collect();
    if idx.len() > cfg.scatter_points {
        idx.shuffle(&mut ChaCha8Rng::seed_from_u64(cfg.seed.wrapping_add(29)));
        idx.truncate(cfg.scatter_points);
    }
    idx.into_iter()
        .map(|i| ScatterPoint {
            base_ade: test[i].base_ade,
            probability: gov[i],
            long_tail: y[i],
        })
        .collect()
}
