//! Config files that override a preset: the preset's JSON, merged with the user's file field
//! by field (nested objects merge, anything else replaces), then parsed back, so a file names
//! only what it changes and a misspelt key still fails (the configs reject unknown fields).

use anyhow::Context as _;
use serde::{de::DeserializeOwned, Serialize};
use std::path::Path;

/// JSON merge patch without deletions: objects merge key by key, anything else replaces.
pub fn merge(base: &mut serde_json::Value, overlay: serde_json::Value) {
    match (base, overlay) {
        (serde_json::Value::Object(b), serde_json::Value::Object(o)) => {
            for (k, v) in o {
                merge(b.entry(k).or_insert(serde_json::Value::Null), v);
            }
        }
        (slot, v) => *slot = v,
    }
}

/// `base` with `overlay` merged over it.
pub fn apply<T: DeserializeOwned + Serialize>(
    base: &T,
    overlay: serde_json::Value,
) -> anyhow::Result<T> {
    let mut v = serde_json::to_value(base)?;
    merge(&mut v, overlay);
    Ok(serde_json::from_value(v)?)
}

/// The JSON of a config file, with its path in every error.
pub fn read(path: &Path) -> anyhow::Result<serde_json::Value> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    serde_json::from_str(&text).with_context(|| format!("parsing {}", path.display()))
}

/// `base` overridden by the file at `path` (none: `base` as it is).
pub fn from_file<T: DeserializeOwned + Serialize>(
    base: T,
    path: Option<&Path>,
) -> anyhow::Result<T> {
    let Some(p) = path else { return Ok(base) };
    apply(&base, read(p)?).with_context(|| format!("config {}", p.display()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn overlay_merges_nested_fields_and_keeps_the_rest() {
        let mut base = serde_json::json!({"a": 1, "b": {"c": 2, "d": 3}});
        merge(&mut base, serde_json::json!({"b": {"c": 5}, "e": [1]}));
        assert_eq!(
            base,
            serde_json::json!({"a": 1, "b": {"c": 5, "d": 3}, "e": [1]})
        );
    }
}
