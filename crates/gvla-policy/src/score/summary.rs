//! The summary of a scoring run (counts, latency calibration, and, where the caller gives
//! the training region's ε_90, base vs slow ADE on the long tail), and the merge of a
//! slow-only table into a fast one.

use crate::api::PolicyError;
use crate::score::latency::LatencyModel;
use crate::train::checkpoint::write_json;
use gvla_core::LongTail;
use gvla_data::ScoredDecision;
use serde::{Deserialize, Serialize};
use std::path::Path;

/// The table-wide numbers of the summary, once every row is in.
pub(crate) fn finish_summary(rows: &[ScoredDecision], summary: &mut ScoreSummary) {
    summary.rows = rows.len();
    summary.base_ade_mean =
        gvla_core::mean(&rows.iter().map(|r| r.base_ade).collect::<Vec<_>>()).unwrap_or(f64::NAN);
    let slow: Vec<f64> = rows.iter().filter_map(|r| r.slow_ade).collect();
    summary.slow_ade_mean = gvla_core::mean(&slow);
    summary.slow_parse_rate = gvla_data::slow_parse_rate(rows);
    summary.fast_parse_rate = gvla_data::fast_parse_rate(rows);
}

impl ScoreSummary {
    /// Base vs slow ADE of `rows` (this summary's table) on `long_tail`, the training
    /// region's ([`LongTail`]: ε_90 of the base ADE on the training scenes, the one
    /// definition every report uses). A scored table alone cannot know it — a `de` table's
    /// own 90th percentile is a different, shifted quantity — so the caller supplies it.
    pub fn set_long_tail(&mut self, rows: &[ScoredDecision], long_tail: LongTail) {
        let tail: Vec<&ScoredDecision> = rows
            .iter()
            .filter(|r| long_tail.contains(r.base_ade))
            .collect();
        self.long_tail_threshold = Some(long_tail.epsilon_90);
        self.long_tail_n = tail.len();
        self.long_tail_base_ade =
            gvla_core::mean(&tail.iter().map(|r| r.base_ade).collect::<Vec<_>>());
        let slow: Vec<f64> = tail.iter().filter_map(|r| r.slow_ade).collect();
        self.long_tail_slow_ade = (slow.len() == tail.len())
            .then(|| gvla_core::mean(&slow))
            .flatten();
    }
}

/// Counts and latency calibration of a scoring run (saved beside the table).
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct ScoreSummary {
    pub rows: usize,
    pub unparseable: usize,
    pub resumed_shards: usize,
    pub base_ade_mean: f64,
    pub slow_ade_mean: Option<f64>,
    pub fast_latency: LatencyModel,
    pub slow_latency: Option<LatencyModel>,
    /// Share of the rows where the slow policy ran whose output parsed (the rest fall back
    /// to the base plan); `None` in fast-only runs.
    pub slow_parse_rate: Option<f64>,
    /// Share of the rows where the fast policy ran whose output parsed (the rest carry the
    /// constant-velocity fallback, `gvla_policy::fast_fallback`); `None` in slow-only runs.
    #[serde(default)]
    pub fast_parse_rate: Option<f64>,
    /// The training region's long tail (base ADE ≥ its ε_90, [`ScoreSummary::set_long_tail`]);
    /// `None` / 0 where the run was not given ε_90 (`gvla score --epsilon-90`).
    pub long_tail_threshold: Option<f64>,
    pub long_tail_n: usize,
    pub long_tail_base_ade: Option<f64>,
    pub long_tail_slow_ade: Option<f64>,
}

/// Fills the slow columns of `rows` (matched by decision id) from `slow_rows`.
pub fn merge_slow(
    rows: &mut [ScoredDecision],
    slow_rows: &[ScoredDecision],
) -> Result<(), PolicyError> {
    let by_id: std::collections::HashMap<&str, &ScoredDecision> = slow_rows
        .iter()
        .map(|r| (r.decision_id.as_str(), r))
        .collect();
    for r in rows.iter_mut() {
        let s = by_id.get(r.decision_id.as_str()).ok_or_else(|| {
            PolicyError::Input(format!(
                "decision {} missing from the slow table",
                r.decision_id
            ))
        })?;
        r.reasoning = s.reasoning.clone();
        // False where the slow columns below are the fallback to the fast plan.
        r.slow_parsed = Some(s.slow_ade.is_some() && s.slow_parsed != Some(false));
        match s.slow_ade {
            Some(a) => {
                r.slow_ade = Some(a);
                r.slow_latency_ms = s.slow_latency_ms;
                r.slow_waypoints = s.slow_waypoints.clone();
            }
            // An unparseable slow output: the fast plan, after paying for the attempt
            // (gvla_core::slow_or_fallback's rule).
            None => {
                r.slow_ade = Some(r.base_ade);
                r.slow_latency_ms = s.slow_latency_ms.map(|l| l + r.base_latency_ms);
                r.slow_waypoints = r.base_waypoints.clone();
            }
        }
    }
    Ok(())
}

/// Writes the summary JSON atomically.
pub fn write_summary(path: &Path, s: &ScoreSummary) -> Result<(), PolicyError> {
    write_json(path, s)
}
