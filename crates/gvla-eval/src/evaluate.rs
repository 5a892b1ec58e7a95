//! `evaluate`: every routing strategy of Table I on a withheld test region, in one run.

use std::time::Instant;

use gvla_data::{slow_parse_rate, ScoredDecision};
use gvla_governor::{
    epsilon_90, labels, rates_at, roc_curve, Calibration, Governor, Mahalanobis, RankedScores, Roc,
};
use rand::seq::SliceRandom;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use crate::bootstrap::{point_estimates, scene_bootstrap};
use crate::calibration::{check_disjoint, governor_cost_ms, governor_modes, CalibrationData};
use crate::report::{EvalReport, ScatterPoint, TableSize};
use crate::routers;
use crate::strategy::{strategy_metrics, LatencyRule, RouterMetrics, StrategyKey, StrategyMetrics};
use crate::{EvalConfig, EvalError};

fn check_dims(tables: &[(&'static str, &[ScoredDecision])], d: usize) -> Result<(), EvalError> {
    for &(table, rows) in tables {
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
    if !(cfg.target_rate > 0.0 && cfg.target_rate <= 1.0) {
        return bad(
            "target_rate",
            format!("{} is outside (0, 1]", cfg.target_rate),
        );
    }
    if let Some(r) = cfg.random_rate {
        if !(0.0..=1.0).contains(&r) {
            return bad("random_rate", format!("{r} is outside [0, 1]"));
        }
    }
    Ok(())
}

/// Non-empty tables, one embedding length, calibration scenes disjoint from the test scenes.
fn check_inputs(
    train: &[ScoredDecision],
    test: &[ScoredDecision],
    cal: &CalibrationData,
    d: usize,
) -> Result<(), EvalError> {
    if train.is_empty() {
        return Err(EvalError::Empty { what: "training" });
    }
    if test.is_empty() {
        return Err(EvalError::Empty { what: "test" });
    }
    let mut tables = vec![("training", train), ("test", test)];
    for (name, t) in [
        ("us validation", cal.us_val),
        ("de calibration", cal.de_cal),
    ] {
        if let Some(t) = t {
            if t.is_empty() {
                return Err(EvalError::Empty { what: name });
            }
            check_disjoint(test, t, name)?;
            tables.push((name, t));
        }
    }
    check_dims(&tables, d)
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

/// Test ROC, AUROC, AUPRC and the operating point of `score > threshold`.
pub(crate) fn router_metrics(
    input: String,
    scores: &[f64],
    y: &[bool],
    calibration: Calibration,
    cost_ms: f64,
    roc_points: usize,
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
    let ranked = RankedScores::new(scores, y).map_err(|source| EvalError::Router {
        strategy: input.clone(),
        source,
    })?;
    let (auroc, auprc) = ranked.auroc_ap(None);
    Ok(RouterMetrics {
        input,
        threshold,
        calibration,
        test_auroc: auroc,
        test_auprc: auprc,
        test_auroc_ci: None,
        test_auprc_ci: None,
        test_tpr: rates.tpr,
        test_fpr: rates.fpr,
        cost_ms,
        roc: roc.thinned(roc_points),
        test_scores: scores.to_vec(),
    })
}

fn with_router(mut m: StrategyMetrics, r: RouterMetrics) -> StrategyMetrics {
    m.router = Some(r);
    m
}

/// Mahalanobis and AESOP, calibrated on the training region (§V-A).
fn detector_rows(
    train: &[ScoredDecision],
    test: &[ScoredDecision],
    y_train: &[bool],
    y_test: &[bool],
    cfg: &EvalConfig,
) -> Result<(Vec<StrategyMetrics>, Mahalanobis), EvalError> {
    let rule = |cost_ms| LatencyRule::Router {
        cost_ms,
        routed: cfg.routed_latency,
    };
    let (maha, maha_cost, maha_fit) = routers::mahalanobis(train, test, y_train, cfg)?;
    let (aesop, aesop_cost) = routers::aesop(train, test, y_train, cfg)?;
    let mut rows = Vec::new();
    for (key, sc, cost) in [
        (StrategyKey::Mahalanobis, maha, maha_cost),
        (StrategyKey::Aesop, aesop, aesop_cost),
    ] {
        let alpha = sc.calibration.threshold;
        let routes: Vec<bool> = sc.test.iter().map(|&s| s > alpha).collect();
        let m = strategy_metrics(key, test, &routes, y_test, rule(cost))?;
        let r = router_metrics(
            sc.input,
            &sc.test,
            y_test,
            sc.calibration,
            cost,
            cfg.roc_points,
        )?;
        rows.push(with_router(m, r));
    }
    Ok((rows, maha_fit))
}

/// One row per governor calibration mode the data allows; also returns the test scores.
fn governor_rows(
    governor: &Governor,
    test: &[ScoredDecision],
    y_test: &[bool],
    eps: f64,
    data: &CalibrationData,
    cfg: &EvalConfig,
) -> Result<(Vec<StrategyMetrics>, Vec<f64>), EvalError> {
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
    let cost = if cfg.measure_router_cost {
        governor_cost_ms(governor, test, cfg.router_cost_samples)?
    } else {
        0.0
    };
    let rule = LatencyRule::Router {
        cost_ms: cost,
        routed: cfg.routed_latency,
    };
    let mut rows = Vec::new();
    for (key, cal) in governor_modes(governor, data, eps, rule, cfg)? {
        let alpha = cal.threshold;
        let routes: Vec<bool> = gov.iter().map(|&s| s > alpha).collect();
        let m = strategy_metrics(key, test, &routes, y_test, rule)?;
        let r = router_metrics("embedding".into(), &gov, y_test, cal, cost, cfg.roc_points)?;
        rows.push(with_router(m, r));
    }
    Ok((rows, gov))
}

/// π_b only, π_s only and the random router (routed at `rate`).
fn fixed_rows(
    test: &[ScoredDecision],
    y_test: &[bool],
    rate: f64,
    seed: u64,
) -> Result<Vec<StrategyMetrics>, EvalError> {
    let n = test.len();
    let direct = LatencyRule::Direct;
    let random = random_routes(n, rate, seed);
    Ok(vec![
        strategy_metrics(StrategyKey::BaseOnly, test, &vec![false; n], y_test, direct)?,
        strategy_metrics(StrategyKey::SlowOnly, test, &vec![true; n], y_test, direct)?,
        strategy_metrics(StrategyKey::Random, test, &random, y_test, direct)?,
    ])
}

fn warn_parse_rate(rate: Option<f64>, cfg: &EvalConfig) {
    if let Some(r) = rate.filter(|&r| r < cfg.min_slow_parse_rate) {
        tracing::warn!(
            parse_rate = r,
            min = cfg.min_slow_parse_rate,
            "few slow outputs parsed on the test set: the π_s rows mostly measure the fallback to the base plan"
        );
    }
}

/// Evaluates base only, slow only, random, Mahalanobis, AESOP, one governor row per
/// calibration mode the `calibration` tables allow (module docs of `calibration`) and the
/// oracle on `test`, with ε_90 and the anomaly detectors' thresholds from `train` (§V-A),
/// plus the relative changes, oracle gap captured and their scene-bootstrap intervals.
pub fn evaluate(
    train: &[ScoredDecision],
    test: &[ScoredDecision],
    governor: &Governor,
    calibration: &CalibrationData,
    cfg: &EvalConfig,
) -> Result<EvalReport, EvalError> {
    let t0 = Instant::now();
    check_config(cfg)?;
    check_inputs(train, test, calibration, governor.dim())?;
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
    let n_long_tail = y_test.iter().filter(|&&b| b).count();
    let oracle_rate = n_long_tail as f64 / n as f64;
    let direct = LatencyRule::Direct;
    let rate = cfg.random_rate.unwrap_or(oracle_rate);
    let mut rows = fixed_rows(test, &y_test, rate, cfg.seed)?;
    let (detectors, maha_fit) = detector_rows(train, test, &y_train, &y_test, cfg)?;
    rows.extend(detectors);
    let (gov_rows, gov) = governor_rows(governor, test, &y_test, eps, calibration, cfg)?;
    let alpha = gov_rows
        .first()
        .and_then(|r| r.router.as_ref())
        .map_or(f64::NAN, |r| r.threshold);
    rows.extend(gov_rows);
    rows.push(strategy_metrics(
        StrategyKey::Oracle,
        test,
        &y_test,
        &y_test,
        direct,
    )?);
    point_estimates(&mut rows);
    let bootstrap = scene_bootstrap(test, &y_test, &mut rows, cfg.bootstrap, cfg.seed)?;
    let slow_parse_rate = slow_parse_rate(test);
    warn_parse_rate(slow_parse_rate, cfg);

    let scatter = scatter_points(test, &gov, &y_test, cfg);
    let size = |t: Option<&[ScoredDecision]>| t.map(TableSize::of);
    Ok(EvalReport {
        config: cfg.clone(),
        n_train: train.len(),
        n_test: n,
        epsilon_90: eps,
        oracle_rate,
        n_long_tail,
        long_tail_share: oracle_rate,
        random_rate: rate,
        governor_threshold: alpha,
        slow_parse_rate,
        us_val: size(calibration.us_val),
        de_cal: size(calibration.de_cal),
        test_scenes: TableSize::of(test).scenes,
        bootstrap,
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
