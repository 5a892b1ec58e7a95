//! A scored table's provenance in its Parquet file metadata (key-value pairs beside
//! `gvla.schema_version`): where its rows came from, where the writer knows it, and which
//! part of a sharded table the file is. Every key is optional; a reader ignores keys it
//! does not know.

use super::FORMAT;
use crate::{DataError, ScenePart};
use std::path::Path;

/// Digest of the decisions the rows were scored on (`gvla score`: FNV-1a 64 of every field).
pub const DATASET_FINGERPRINT_KEY: &str = "gvla.dataset_fingerprint";
/// The policy's name and digest (its weights, or its outputs on a probe input).
pub const POLICY_FINGERPRINT_KEY: &str = "gvla.policy_fingerprint";
/// The separate slow policy's name and digest, where θ_s ≠ θ_b.
pub const SLOW_POLICY_FINGERPRINT_KEY: &str = "gvla.slow_policy_fingerprint";
/// The scoring options that change rows, as JSON.
pub const SCORE_OPTIONS_KEY: &str = "gvla.score_options";
/// Which part of a sharded table the file holds: `k/n` (k in 0..n).
pub const PART_KEY: &str = "gvla.part";

/// What a scored table's file metadata says about its rows.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct ScoredMeta {
    pub dataset: Option<String>,
    pub policy: Option<String>,
    pub slow_policy: Option<String>,
    pub options: Option<String>,
    pub part: Option<ScenePart>,
}

impl ScoredMeta {
    /// The key-value pairs to write (absent fields write no key).
    pub(crate) fn to_kv(&self) -> Vec<(String, String)> {
        [
            (DATASET_FINGERPRINT_KEY, self.dataset.clone()),
            (POLICY_FINGERPRINT_KEY, self.policy.clone()),
            (SLOW_POLICY_FINGERPRINT_KEY, self.slow_policy.clone()),
            (SCORE_OPTIONS_KEY, self.options.clone()),
            (PART_KEY, self.part.map(|p| p.to_string())),
        ]
        .into_iter()
        .filter_map(|(k, v)| Some((k.to_string(), v?)))
        .collect()
    }

    fn from_kv(path: &Path, kv: &[(String, String)]) -> Result<Self, DataError> {
        let get = |key: &str| kv.iter().find(|(k, _)| k == key).map(|(_, v)| v.clone());
        let part = get(PART_KEY)
            .map(|v| {
                v.parse::<ScenePart>()
                    .map_err(|e| DataError::schema(path, format!("`{PART_KEY}` = `{v}`: {e}")))
            })
            .transpose()?;
        Ok(Self {
            dataset: get(DATASET_FINGERPRINT_KEY),
            policy: get(POLICY_FINGERPRINT_KEY),
            slow_policy: get(SLOW_POLICY_FINGERPRINT_KEY),
            options: get(SCORE_OPTIONS_KEY),
            part,
        })
    }
}

/// The provenance keys of one scored-table file (its footer only; the rows are not read).
pub fn read_scored_meta(path: &Path) -> Result<ScoredMeta, DataError> {
    ScoredMeta::from_kv(path, &FORMAT.key_values(path)?)
}

/// Checks that the files of a multi-file table that say they are parts (`gvla.part`) are
/// all the parts of one split: the same `n`, each `k` once, none missing.
pub(super) fn check_parts(
    source: &Path,
    parts: &[(std::path::PathBuf, Option<ScenePart>)],
) -> Result<(), DataError> {
    let tagged: Vec<(&std::path::PathBuf, ScenePart)> =
        parts.iter().filter_map(|(f, p)| Some((f, (*p)?))).collect();
    let Some((first_file, first)) = tagged.first() else {
        return Ok(());
    };
    let n = first.count;
    let mut seen = vec![None; n];
    for (f, p) in &tagged {
        if p.count != n {
            return Err(DataError::schema(
                f.as_path(),
                format!(
                    "part {p} of a {}-part split, but {} is part {first} (parts of different \
                     splits in one table)",
                    p.count,
                    first_file.display()
                ),
            ));
        }
        if let Some(other) = seen[p.index].replace(*f) {
            return Err(DataError::schema(
                f.as_path(),
                format!("part {p} is also in {}", other.display()),
            ));
        }
    }
    let missing: Vec<String> = (0..n)
        .filter(|&k| seen[k].is_none())
        .map(|k| format!("{k}/{n}"))
        .collect();
    if !missing.is_empty() {
        return Err(DataError::schema(
            source,
            format!(
                "incomplete sharded table: part(s) {} missing",
                missing.join(", ")
            ),
        ));
    }
    Ok(())
}
