//! `meta.json`: what a dataset directory holds and how it was made.

use crate::{DataError, SimConfig};
use gvla_core::Horizons;
use serde::{Deserialize, Serialize};
use std::fmt;
use std::path::Path;
use std::str::FromStr;

/// Version of the on-disk layout (`meta.json` + `decisions.parquet` columns). Readers refuse
/// any other version.
pub const SCHEMA_VERSION: u32 = 1;

/// File names inside a dataset directory.
pub const META_FILE: &str = "meta.json";
pub const DECISIONS_FILE: &str = "decisions.parquet";

/// A built-in generator region: `us` (training) or `de` (withheld transfer region).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Region {
    Us,
    De,
}

impl Region {
    pub const ALL: [Region; 2] = [Region::Us, Region::De];

    pub fn as_str(&self) -> &'static str {
        match self {
            Region::Us => "us",
            Region::De => "de",
        }
    }
}

impl fmt::Display for Region {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

impl FromStr for Region {
    type Err = DataError;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s.trim().to_ascii_lowercase().as_str() {
            "us" => Ok(Region::Us),
            "de" => Ok(Region::De),
            other => Err(DataError::Config(format!(
                "unknown region `{other}` (expected `us` or `de`)"
            ))),
        }
    }
}

/// How an imported dataset was made (see `docs/data.md`, "Import").
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
#[serde(default)]
pub struct ImportInfo {
    /// The interchange directory it was imported from.
    pub from: String,
    /// Region used for scenes whose `meta.json` declares none.
    pub default_region: String,
    /// The free-form `tags` of each scene's `meta.json`, by scene.
    pub scene_tags: std::collections::BTreeMap<String, serde_json::Value>,
}

fn is_zero(n: &usize) -> bool {
    *n == 0
}

/// The contents of `meta.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DatasetMeta {
    pub schema_version: u32,
    /// `sim` or `import`.
    pub source: String,
    /// `us`, `de`, or what an imported log declares (`mixed` when several).
    pub region: String,
    pub horizons: Horizons,
    pub image_width: u32,
    pub image_height: u32,
    /// Master seed of the generator (`None` for imported logs).
    pub seed: Option<u64>,
    pub scenes: usize,
    /// Index of the first generated scene (scenes `first_scene..first_scene + scenes` of the
    /// seed's stream; ids `REGION-{index:06}`). Written only when not 0, so datasets from
    /// before it read and fingerprint as they did.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub first_scene: usize,
    pub decisions: usize,
    /// The full generator configuration (simulated datasets).
    pub generator: Option<SimConfig>,
    pub import: Option<ImportInfo>,
}

impl DatasetMeta {
    /// The meta of a dataset imported from elsewhere (`source`: `import`, `lerobot`, …):
    /// its region is the decisions' one region, else `mixed`; counts from the decisions.
    pub fn imported(
        source: &str,
        horizons: Horizons,
        (image_width, image_height): (u32, u32),
        decisions: &[crate::Decision],
        import: ImportInfo,
    ) -> Self {
        let regions: std::collections::BTreeSet<&str> =
            decisions.iter().map(|d| d.region.as_str()).collect();
        let scenes: std::collections::BTreeSet<&str> =
            decisions.iter().map(|d| d.scene_id.as_str()).collect();
        let region = match regions.len() {
            1 => regions.into_iter().next().unwrap_or_default().into(),
            _ => "mixed".into(),
        };
        Self {
            schema_version: SCHEMA_VERSION,
            source: source.into(),
            region,
            horizons,
            image_width,
            image_height,
            seed: None,
            scenes: scenes.len(),
            first_scene: 0,
            decisions: decisions.len(),
            generator: None,
            import: Some(import),
        }
    }

    /// Reads and checks `meta.json` (schema version first, so an old or foreign file gets a
    /// version error rather than a confusing field error).
    pub fn read(path: &Path) -> Result<Self, DataError> {
        let text = std::fs::read_to_string(path).map_err(|e| DataError::io(path, e))?;
        let value: serde_json::Value =
            serde_json::from_str(&text).map_err(|e| DataError::Json {
                path: path.into(),
                source: e,
            })?;
        match value.get("schema_version").and_then(|v| v.as_u64()) {
            Some(v) if v == u64::from(SCHEMA_VERSION) => {}
            Some(v) => {
                return Err(DataError::schema(
                    path,
                    format!(
                        "schema_version {v} is not supported (this build reads {SCHEMA_VERSION})"
                    ),
                ))
            }
            None => return Err(DataError::schema(path, "missing `schema_version`")),
        }
        let meta: DatasetMeta = serde_json::from_value(value).map_err(|e| DataError::Json {
            path: path.into(),
            source: e,
        })?;
        meta.horizons.validate()?;
        if meta.image_width == 0 || meta.image_height == 0 {
            return Err(DataError::schema(path, "image size must be non-zero"));
        }
        Ok(meta)
    }
}
