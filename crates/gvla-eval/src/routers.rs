//! The score-based routers of Table I: fitting and calibrating the anomaly detectors on the
//! training region, scoring the test set, and measuring each router's per-decision cost.

use std::collections::HashMap;
use std::time::Instant;

use gvla_data::ScoredDecision;
use gvla_governor::{calibrate_fpr, Aesop, Calibration, GovernorError, Mahalanobis};
use rand::seq::SliceRandom;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use crate::{EvalConfig, EvalError};

/// Scores of one router on train (for calibration) and test, plus its single-decision scorer.
pub(crate) struct Scored {
    pub input: String,
    pub test: Vec<f64>,
    pub calibration: Calibration,
}

fn router_err(strategy: &str) -> impl Fn(GovernorError) -> EvalError + '_ {
    move |source| EvalError::Router {
        strategy: strategy.to_string(),
        source,
    }
}

/// Median wall time of `f` over `samples` test inputs, ms.
pub(crate) fn median_cost_ms<F>(
    inputs: &[&[f32]],
    samples: usize,
    mut f: F,
) -> Result<f64, EvalError>
where
    F: FnMut(&[f32]) -> Result<(), EvalError>,
{
    let mut times = Vec::with_capacity(samples);
    for x in inputs.iter().cycle().take(samples.max(1)) {
        let t = Instant::now();
        f(x)?;
        times.push(t.elapsed().as_secs_f64() * 1e3);
    }
    Ok(gvla_core::median(&times).unwrap_or(0.0))
}

pub(crate) fn mahalanobis(
    train: &[ScoredDecision],
    test: &[ScoredDecision],
    y_train: &[bool],
    cfg: &EvalConfig,
) -> Result<(Scored, f64, Mahalanobis), EvalError> {
    let e = router_err("Mahalanobis");
    let tr: Vec<&[f32]> = train.iter().map(|r| r.embedding.as_slice()).collect();
    let te: Vec<&[f32]> = test.iter().map(|r| r.embedding.as_slice()).collect();
    let m = Mahalanobis::fit(&tr).map_err(&e)?;
    let train_scores = m.score_batch(&tr).map_err(&e)?;
    let calibration = calibrate_fpr(
        &train_scores,
        y_train,
        cfg.target_fpr,
        "training region (in-sample)",
    )
    .map_err(&e)?;
    let test_scores = m.score_batch(&te).map_err(&e)?;
    let cost = if cfg.measure_router_cost {
        median_cost_ms(&te, cfg.router_cost_samples, |x| {
            m.score(x).map(|_| ()).map_err(&e)
        })?
    } else {
        0.0
    };
    let s = Scored {
        input: "embedding".into(),
        test: test_scores,
        calibration,
    };
    Ok((s, cost, m))
}

/// AESOP reads `scene_embedding` where every train and test row has one (as in §V-A),
/// otherwise `embedding`.
fn aesop_input(train: &[ScoredDecision], test: &[ScoredDecision]) -> bool {
    let len = train
        .first()
        .and_then(|r| r.scene_embedding.as_ref().map(Vec::len));
    len.is_some()
        && train
            .iter()
            .chain(test)
            .all(|r| r.scene_embedding.as_ref().map(Vec::len) == len)
}

pub(crate) fn aesop(
    train: &[ScoredDecision],
    test: &[ScoredDecision],
    y_train: &[bool],
    cfg: &EvalConfig,
) -> Result<(Scored, f64), EvalError> {
    let e = router_err("AESOP");
    let scene = aesop_input(train, test);
    fn pick_input(r: &ScoredDecision, scene: bool) -> &[f32] {
        match (&r.scene_embedding, scene) {
            (Some(s), true) => s.as_slice(),
            _ => r.embedding.as_slice(),
        }
    }
    let pick = |r| pick_input(r, scene);
    let mut nominal: Vec<usize> = (0..train.len()).filter(|&i| !y_train[i]).collect();
    if nominal.len() > cfg.aesop_bank_size {
        nominal.shuffle(&mut ChaCha8Rng::seed_from_u64(cfg.seed.wrapping_add(17)));
        nominal.truncate(cfg.aesop_bank_size);
        nominal.sort_unstable();
    }
    let bank: Vec<&[f32]> = nominal.iter().map(|&i| pick(&train[i])).collect();
    let a = Aesop::fit(&bank, cfg.aesop_k).map_err(&e)?;
    // Leave-one-scene-out on the training region: decisions of one scene are near
    // duplicates, so in-sample neighbours would make every training score look nominal.
    let mut scene_ids: HashMap<&str, u32> = HashMap::new();
    let group: Vec<u32> = train
        .iter()
        .map(|r| {
            let next = scene_ids.len() as u32;
            *scene_ids.entry(r.scene_id.as_str()).or_insert(next)
        })
        .collect();
    let bank_groups: Vec<u32> = nominal.iter().map(|&i| group[i]).collect();
    let tr: Vec<&[f32]> = train.iter().map(pick).collect();
    let te: Vec<&[f32]> = test.iter().map(pick).collect();
    let train_scores = a
        .score_batch(&tr, Some((&bank_groups, &group)))
        .map_err(&e)?;
    let calibration = calibrate_fpr(
        &train_scores,
        y_train,
        cfg.target_fpr,
        "training region (leave-one-scene-out)",
    )
    .map_err(&e)?;
    let test_scores = a.score_batch(&te, None).map_err(&e)?;
    let cost = if cfg.measure_router_cost {
        median_cost_ms(&te, cfg.router_cost_samples, |x| {
            a.score(x).map(|_| ()).map_err(&e)
        })?
    } else {
        0.0
    };
    let input = if scene {
        "scene_embedding"
    } else {
        "embedding"
    };
    Ok((
        Scored {
            input: input.into(),
            test: test_scores,
            calibration,
        },
        cost,
    ))
}
