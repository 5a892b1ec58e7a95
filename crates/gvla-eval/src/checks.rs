//! The evaluation's input checks: settings in range, non-empty tables, one embedding
//! length, calibration scenes disjoint from the test scenes.

use gvla_data::ScoredDecision;

use crate::calibration::{check_disjoint, CalibrationData};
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

pub(crate) fn check_config(cfg: &EvalConfig) -> Result<(), EvalError> {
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
pub(crate) fn check_inputs(
    train: &[ScoredDecision],
    test: &[ScoredDecision],
    cal: &CalibrationData,
    d: Option<usize>,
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
    // Streamed rows carry no embeddings: their passes check the length instead.
    d.map_or(Ok(()), |d| check_dims(&tables, d))
}
