//! Provenance of a resumable scoring run: digests of everything a shard's rows depend on
//! (the decisions, each policy, the options). A rerun whose inputs differ in any of them
//! must not reuse the old shards — that would mix two datasets' ADEs or two models'
//! embeddings in one table — so it is refused with a message naming what changed.

use crate::api::{Mode, Policy, PolicyError};
use crate::score::run::{ScoreMode, ScoreOptions};
use gvla_core::{fnv1a64, Context, Horizons};
use gvla_data::Decision;
use serde::{Deserialize, Serialize};
use std::path::Path;

/// What the rows of a scoring run depend on, as stored in its manifest.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Provenance {
    /// Digest of the decisions (ids, histories, futures, images, facts) and horizons.
    pub data: String,
    /// Policy name and digest (its weights, or its outputs on a probe input).
    pub policy: String,
    pub slow_policy: Option<String>,
    /// The options that change rows (mode, batch, decoding, calibration, shard size).
    pub options: serde_json::Value,
}

fn hex(h: u64) -> String {
    format!("{h:016x}")
}

fn json_bytes<T: Serialize>(v: &T) -> Result<Vec<u8>, PolicyError> {
    serde_json::to_vec(v).map_err(|e| PolicyError::Input(e.to_string()))
}

/// FNV-1a 64 over every field of every decision, in order, and the horizons.
pub(crate) fn data_digest(decisions: &[Decision], h: &Horizons) -> Result<u64, PolicyError> {
    let mut acc = fnv1a64(&json_bytes(h)?, decisions.len() as u64);
    let wp = |acc: u64, w: &[gvla_core::Waypoint]| {
        w.iter().fold(acc, |a, w| {
            let mut b = [0u8; 24];
            b[..8].copy_from_slice(&w.dx.to_le_bytes());
            b[8..16].copy_from_slice(&w.dy.to_le_bytes());
            b[16..].copy_from_slice(&w.dtheta.to_le_bytes());
            fnv1a64(&b, a)
        })
    };
    for d in decisions {
        for s in [&d.id, &d.scene_id, &d.region] {
            // The length first, so that field boundaries cannot shift unnoticed.
            acc = fnv1a64(s.as_bytes(), fnv1a64(&(s.len() as u64).to_le_bytes(), acc));
        }
        acc = fnv1a64(&d.t_s.to_le_bytes(), acc);
        acc = wp(
            fnv1a64(&(d.history.len() as u64).to_le_bytes(), acc),
            &d.history,
        );
        acc = wp(
            fnv1a64(&(d.future.len() as u64).to_le_bytes(), acc),
            &d.future,
        );
        acc = fnv1a64(
            &d.image_png,
            fnv1a64(&(d.image_png.len() as u64).to_le_bytes(), acc),
        );
        acc = fnv1a64(&json_bytes(&d.facts)?, acc);
    }
    Ok(acc)
}

/// A policy's identity: its name and [`Policy::fingerprint`], or else a digest of what it
/// answers on `probe` in `mode` (waypoints, embedding and reasoning, not the timings).
pub(crate) fn policy_digest(
    p: &dyn Policy,
    probe: &Context,
    mode: Mode,
    opts: &ScoreOptions,
) -> Result<String, PolicyError> {
    let name = p.info().name;
    if let Some(f) = p.fingerprint() {
        return Ok(format!("{name} (weights {})", hex(f)));
    }
    let h = match p.plan(probe, mode, &opts.decode) {
        Ok(out) => {
            let emb: Vec<u8> = out.embedding.iter().flat_map(|x| x.to_le_bytes()).collect();
            let h = fnv1a64(&json_bytes(&out.waypoints)?, fnv1a64(&emb, 0));
            fnv1a64(out.reasoning.as_deref().unwrap_or("").as_bytes(), h)
        }
        Err(PolicyError::Unparseable { text, .. }) => fnv1a64(text.as_bytes(), 1),
        Err(e) => return Err(e),
    };
    Ok(format!("{name} (outputs {})", hex(h)))
}

/// The provenance of scoring `decisions` with these policies and options; `probe` is the
/// first decision's context.
pub(crate) fn provenance(
    policy: &dyn Policy,
    slow: Option<&dyn Policy>,
    decisions: &[Decision],
    horizons: &Horizons,
    opts: &ScoreOptions,
    probe: &Context,
) -> Result<Provenance, PolicyError> {
    let mode = match opts.mode {
        ScoreMode::Slow => Mode::Slow,
        _ => Mode::Fast,
    };
    Ok(Provenance {
        data: hex(data_digest(decisions, horizons)?),
        policy: policy_digest(policy, probe, mode, opts)?,
        slow_policy: slow
            .map(|s| policy_digest(s, probe, Mode::Slow, opts))
            .transpose()?,
        options: serde_json::json!({
            "mode": opts.mode,
            "batch": opts.batch.max(1),
            "decode": opts.decode,
            "calibration_calls": opts.calibration_calls,
            "shard_size": opts.shard_size.max(1),
        }),
    })
}

/// Refuses shards in `dir` whose stored provenance differs from `now`, naming each input
/// that changed and how to start over.
pub(crate) fn check(dir: &Path, stored: &Provenance, now: &Provenance) -> Result<(), PolicyError> {
    let mut changed = Vec::new();
    if stored.data != now.data {
        changed.push(format!(
            "the decisions (data digest {} was {})",
            now.data, stored.data
        ));
    }
    if stored.policy != now.policy {
        changed.push(format!("the policy ({} was {})", now.policy, stored.policy));
    }
    if stored.slow_policy != now.slow_policy {
        changed.push(format!(
            "the slow policy ({:?} was {:?})",
            now.slow_policy, stored.slow_policy
        ));
    }
    if stored.options != now.options {
        changed.push(format!(
            "the options ({} was {})",
            now.options, stored.options
        ));
    }
    if changed.is_empty() {
        return Ok(());
    }
    Err(PolicyError::Input(format!(
        "{}: partial scoring of a different run, refusing to mix it in: {} changed; delete {} \
         (or pass `--fresh` to `gvla score`) to start over",
        dir.display(),
        changed.join(", "),
        dir.display()
    )))
}
