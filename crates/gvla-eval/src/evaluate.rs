//! `evaluate`: every routing strategy of Table I on a withheld test region, in one run: one
//! row per [`StrategyKey`] the data allows, in Table I order, the score-based rows through
//! the [`Router`] interface.

use std::time::Instant;

use gvla_core::NoProgress;
use gvla_data::{fast_parse_rate, slow_parse_rate, ScoredDecision};
use gvla_governor::{
    epsilon_90, labels, rates_at, roc_curve, Aesop, AesopConfig, Calibration, FitRouter, Governor,
    GovernorError, MahalanobisConfig, MahalanobisStats, RankedScores, Roc, Router, RouterInput,
};
use rand::seq::SliceRandom;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use crate::bootstrap::{point_estimates, scene_bootstrap};
use crate::calibration::{governor_calibration, CalibrationData, ModeScores};
use crate::checks::{check_config, check_inputs};
use crate::cost::router_cost_ms;
use crate::report::{EvalReport, ScatterPoint, TableSize};
use crate::strategy::{strategy_metrics, LatencyRule, RouterMetrics, StrategyKey, StrategyMetrics};
use crate::stream::{Embeddings, Table};
use crate::tiers::{latent_only, three_tier, ThreeTierInputs};
use crate::{EvalConfig, EvalError};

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

fn router_err(key: StrategyKey) -> impl Fn(GovernorError) -> EvalError {
    move |source| EvalError::Router {
        strategy: key.name().into(),
        source,
    }
}

/// What every row reads: the tables, their eq.-10 labels and the settings.
struct Inputs<'a> {
    train: &'a [ScoredDecision],
    test: &'a [ScoredDecision],
    y_train: Vec<bool>,
    y_test: Vec<bool>,
    random_rate: f64,
    cfg: &'a EvalConfig,
    emb: &'a Embeddings<'a>,
}

impl Inputs<'_> {
    /// A score-based router runs on every decision: its cost is added to each (Table I).
    fn router_rule(&self, cost_ms: f64) -> LatencyRule {
        LatencyRule::Router {
            cost_ms,
            routed: self.cfg.routed_latency,
        }
    }

    /// Median single-decision cost of `router` on the test set (0 when not measured).
    fn cost_ms(&self, router: &dyn Router) -> Result<f64, EvalError> {
        if !self.cfg.measure_router_cost {
            return Ok(0.0);
        }
        let rows = self.emb.cost_rows(self.test);
        router_cost_ms(router, &rows, self.cfg.router_cost_samples)
    }
}

/// The governor's test scores and cost, and its scores on the calibration tables.
struct GovernorRows<'a> {
    router: &'a dyn Router,
    test_scores: Vec<f64>,
    cost_ms: f64,
    modes: ModeScores<'a>,
}

impl<'a> GovernorRows<'a> {
    fn new(
        router: &'a dyn Router,
        inp: &Inputs,
        data: &CalibrationData<'a>,
        epsilon_90: f64,
    ) -> Result<Self, EvalError> {
        let test_scores = inp
            .emb
            .score(router, inp.test, Table::Test)
            .map_err(router_err(StrategyKey::GovernorStored))?;
        Ok(Self {
            router,
            test_scores,
            cost_ms: inp.cost_ms(router)?,
            modes: ModeScores::new(router, data, epsilon_90, inp.emb)?,
        })
    }
}

/// The row of a score-based router: routes where `score > α`, plus its ROC on the test set.
fn scored_row(
    key: StrategyKey,
    scores: &[f64],
    calibration: Calibration,
    input: RouterInput,
    cost_ms: f64,
    inp: &Inputs,
) -> Result<StrategyMetrics, EvalError> {
    let alpha = calibration.threshold;
    let routes: Vec<bool> = scores.iter().map(|&s| s > alpha).collect();
    let rule = inp.router_rule(cost_ms);
    let m = strategy_metrics(key, inp.test, &routes, &inp.y_test, rule)?;
    let r = router_metrics(
        input.as_str().into(),
        scores,
        &inp.y_test,
        calibration,
        cost_ms,
        inp.cfg.roc_points,
    )?;
    Ok(with_router(m, r))
}

/// An anomaly detector's row, with the α it was calibrated to on the training region.
fn detector_row(
    key: StrategyKey,
    router: &dyn Router,
    inp: &Inputs,
) -> Result<StrategyMetrics, EvalError> {
    let scores = inp
        .emb
        .score(router, inp.test, Table::Test)
        .map_err(router_err(key))?;
    let cost = inp.cost_ms(router)?;
    scored_row(
        key,
        &scores,
        router.calibration().clone(),
        router.input(),
        cost,
        inp,
    )
}

/// AESOP reads `scene_embedding` where every train and test row has one (as in §V-A),
/// otherwise `embedding`.
fn aesop_input(train: &[ScoredDecision], test: &[ScoredDecision]) -> RouterInput {
    let len = train
        .first()
        .and_then(|r| r.scene_embedding.as_ref().map(Vec::len));
    let all = train
        .iter()
        .chain(test)
        .all(|r| r.scene_embedding.as_ref().map(Vec::len) == len);
    if len.is_some() && all {
        RouterInput::SceneEmbedding
    } else {
        RouterInput::Embedding
    }
}

/// Mahalanobis and AESOP, fitted and calibrated on the training region (§V-A).
fn detector(
    key: StrategyKey,
    inp: &Inputs,
    maha_stats: &mut Option<MahalanobisStats>,
) -> Result<StrategyMetrics, EvalError> {
    let cfg = inp.cfg;
    let e = router_err(key);
    if key == StrategyKey::Mahalanobis {
        let mcfg = MahalanobisConfig {
            target_fpr: cfg.target_fpr,
        };
        let m = inp
            .emb
            .fit_mahalanobis(inp.train, &inp.y_train, &mcfg)
            .map_err(e)?;
        *maha_stats = Some(m.stats());
        return detector_row(key, &m, inp);
    }
    let acfg = AesopConfig {
        k: cfg.aesop_k,
        bank_size: cfg.aesop_bank_size,
        seed: cfg.seed.wrapping_add(17),
        target_fpr: cfg.target_fpr,
        input: aesop_input(inp.train, inp.test),
    };
    if inp.emb.is_streamed() && acfg.input == RouterInput::Embedding {
        return Err(EvalError::Config {
            field: "stream",
            problem: "AESOP reads `embedding` here (the tables have no `scene_embedding` on \
                      every row), which the streamed evaluation does not read in memory; \
                      evaluate without streaming"
                .into(),
        });
    }
    let a = Aesop::fit(inp.train, &inp.y_train, &acfg, &NoProgress).map_err(e)?;
    detector_row(key, &a, inp)
}

/// The Table I row of `key`; `None` where the data does not allow it.
fn strategy_row(
    key: StrategyKey,
    inp: &Inputs,
    gov: &GovernorRows,
    maha_stats: &mut Option<MahalanobisStats>,
) -> Result<Option<StrategyMetrics>, EvalError> {
    let (test, y, n) = (inp.test, &inp.y_test, inp.test.len());
    let direct = LatencyRule::Direct;
    let row = match key {
        StrategyKey::BaseOnly => strategy_metrics(key, test, &vec![false; n], y, direct)?,
        StrategyKey::SlowOnly => strategy_metrics(key, test, &vec![true; n], y, direct)?,
        StrategyKey::Random => {
            let routes = random_routes(n, inp.random_rate, inp.cfg.seed);
            strategy_metrics(key, test, &routes, y, direct)?
        }
        StrategyKey::Mahalanobis | StrategyKey::Aesop => detector(key, inp, maha_stats)?,
        StrategyKey::GovernorStored
        | StrategyKey::GovernorUsValFpr
        | StrategyKey::GovernorDeRate
        | StrategyKey::GovernorDeFpr
        | StrategyKey::GovernorDeConformal
        | StrategyKey::GovernorBudget => {
            let rule = inp.router_rule(gov.cost_ms);
            let calibrated = governor_calibration(key, gov.router, &gov.modes, rule, inp.cfg)?;
            let Some(cal) = calibrated else {
                return Ok(None);
            };
            let input = gov.router.input();
            scored_row(key, &gov.test_scores, cal, input, gov.cost_ms, inp)?
        }
        StrategyKey::Oracle => strategy_metrics(key, test, y, y, direct)?,
        StrategyKey::LatentOnly => return latent_only(test, y),
        // Needs the two-tier governor row: `three_tier_row`.
        StrategyKey::ThreeTier => return Ok(None),
    };
    Ok(Some(row))
}

/// The three-tier row (module `tiers`), matched to the first governor row in `done`;
/// `None` without `us` validation scenes or latent columns.
fn three_tier_row(
    inp: &Inputs,
    gov: &GovernorRows,
    data: &CalibrationData,
    done: &[StrategyMetrics],
) -> Result<Option<StrategyMetrics>, EvalError> {
    let (Some(val), Some(val_scores)) = (data.us_val, gov.modes.us_val_scores()) else {
        return Ok(None);
    };
    let two_tier = done
        .iter()
        .find(|r| r.key.is_governor())
        .and_then(|r| r.router.as_ref());
    let Some(two_tier) = two_tier else {
        return Ok(None);
    };
    three_tier(&ThreeTierInputs {
        val,
        val_scores,
        two_tier_alpha: two_tier.threshold,
        test: inp.test,
        test_scores: &gov.test_scores,
        long_tail: &inp.y_test,
        rule: inp.router_rule(gov.cost_ms),
    })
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
    evaluate_with(
        train,
        test,
        governor,
        calibration,
        cfg,
        &Embeddings::in_rows(),
    )
}

/// [`evaluate`] with the routers' inputs reached through `emb` (in the rows, or streamed
/// from disk: `crate::stream`).
pub(crate) fn evaluate_with(
    train: &[ScoredDecision],
    test: &[ScoredDecision],
    governor: &Governor,
    calibration: &CalibrationData,
    cfg: &EvalConfig,
    emb: &Embeddings,
) -> Result<EvalReport, EvalError> {
    let t0 = Instant::now();
    check_config(cfg)?;
    let d = (!emb.is_streamed()).then(|| governor.dim());
    check_inputs(train, test, calibration, d)?;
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
    let y_test = labels(test, eps);
    let n_long_tail = y_test.iter().filter(|&&b| b).count();
    let oracle_rate = n_long_tail as f64 / test.len() as f64;
    let inp = Inputs {
        train,
        test,
        y_train: labels(train, eps),
        y_test,
        random_rate: cfg.random_rate.unwrap_or(oracle_rate),
        cfg,
        emb,
    };
    let gov = GovernorRows::new(governor, &inp, calibration, eps)?;
    let (mut rows, mut maha_stats) = (Vec::new(), None);
    for key in StrategyKey::ALL {
        let row = match key {
            StrategyKey::ThreeTier => three_tier_row(&inp, &gov, calibration, &rows)?,
            _ => strategy_row(key, &inp, &gov, &mut maha_stats)?,
        };
        rows.extend(row);
    }
    let alpha = rows
        .iter()
        .find(|r| r.key.is_governor())
        .and_then(|r| r.router.as_ref())
        .map_or(f64::NAN, |r| r.threshold);
    point_estimates(&mut rows);
    let bootstrap = scene_bootstrap(test, &inp.y_test, &mut rows, cfg.bootstrap, cfg.seed)?;
    let slow_parse_rate = slow_parse_rate(test);
    warn_parse_rate(slow_parse_rate, cfg);
    let size = |t: Option<&[ScoredDecision]>| t.map(TableSize::of);
    Ok(EvalReport {
        config: cfg.clone(),
        n_train: train.len(),
        n_test: test.len(),
        epsilon_90: eps,
        oracle_rate,
        n_long_tail,
        long_tail_share: oracle_rate,
        random_rate: inp.random_rate,
        governor_threshold: alpha,
        slow_parse_rate,
        fast_parse_rate: fast_parse_rate(test),
        us_val: size(calibration.us_val),
        de_cal: size(calibration.de_cal),
        test_scenes: TableSize::of(test).scenes,
        bootstrap,
        mahalanobis: maha_stats,
        scatter: scatter_points(test, &gov.test_scores, &inp.y_test, cfg),
        strategies: rows,
        seconds: t0.elapsed().as_secs_f64(),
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
