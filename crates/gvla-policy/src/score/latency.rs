//! The latency model of a scoring run: single calls measured per mode, applied to each
//! row's own token counts (a batch has no per-decision wall time).

use crate::api::{DecodeOptions, Mode, PlanOutput, Policy, PolicyError};
use gvla_core::Context;
use serde::{Deserialize, Serialize};

/// Single-call latency model of one mode: `prefill_ms + per_token_ms · generated tokens`.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct LatencyModel {
    pub prefill_ms: f64,
    pub per_token_ms: f64,
    pub calls: usize,
}

impl LatencyModel {
    pub(crate) fn total(&self, p: &PlanOutput) -> f64 {
        self.prefill_ms + self.per_token_ms * (p.tokens.reasoning + p.tokens.action) as f64
    }
}

/// Measures single calls (after one warm-up) on the first contexts.
pub fn calibrate(
    policy: &dyn Policy,
    ctxs: &[Context],
    mode: Mode,
    opts: &DecodeOptions,
    calls: usize,
) -> Result<LatencyModel, PolicyError> {
    let mut pre = Vec::new();
    let mut per = Vec::new();
    for (i, c) in ctxs.iter().take(calls + 1).enumerate() {
        let p = match policy.plan(c, mode, opts) {
            Ok(p) => p,
            Err(PolicyError::Unparseable { .. }) => continue,
            Err(e) => return Err(e),
        };
        if i == 0 {
            continue;
        }
        pre.push(p.timings.prefill_ms);
        let n = (p.tokens.reasoning + p.tokens.action).max(1);
        per.push(p.timings.decode_ms / n as f64);
    }
    Ok(LatencyModel {
        prefill_ms: gvla_core::median(&pre).unwrap_or(0.0),
        per_token_ms: gvla_core::median(&per).unwrap_or(0.0),
        calls: pre.len(),
    })
}

#[cfg(test)]
mod tests {
    use super::LatencyModel;

    /// A resumed run re-reads its calibration from the manifest's JSON; serde_json's
    /// default float parser is off by one ulp on about one value in eight (this one
    /// among them), which made resumed rows differ from the uninterrupted run. The
    /// workspace enables `float_roundtrip`; this pins it.
    #[test]
    fn calibration_survives_its_json_round_trip_bit_for_bit() {
        let m = LatencyModel {
            prefill_ms: f64::from_bits(0x40c4_6388_ec88_3b57),
            per_token_ms: 10439.069718388533 / 7.0,
            calls: 3,
        };
        let back: LatencyModel = serde_json::from_str(&serde_json::to_string(&m).unwrap()).unwrap();
        assert_eq!(back.prefill_ms.to_bits(), m.prefill_ms.to_bits());
        assert_eq!(back.per_token_ms.to_bits(), m.per_token_ms.to_bits());
    }
}
