//! LeRobot v3.0 datasets (`codebase_version: "v3.0"`, huggingface/lerobot 0.6 at commit
//! `7427f318`, `src/lerobot/datasets/{utils,io_utils,dataset_writer,dataset_metadata}.py`):
//! a decision dataset exported to, and imported from, the layout LeRobot reads. A scene is
//! an episode, a decision is a frame:
//!
//! ```text
//! L/meta/info.json                                codebase_version, fps, features, counts, path templates
//! L/meta/tasks.parquet                            task_index, task (pandas index `task`)
//! L/meta/episodes/chunk-000/file-000.parquet      episode_index, tasks, length, data/…, dataset_from/to_index
//! L/meta/gvla.json                                the decision dataset's own meta.json (ours; LeRobot ignores it)
//! L/data/chunk-000/file-000.parquet               one row per frame
//! ```
//!
//! The frame columns: `observation.images.front` (the Hugging Face `Image` struct
//! `{bytes: binary, path: string}`, PNG), `observation.state` (the H_past history waypoints
//! flattened, float64), `action` (the H future waypoints flattened, float64), LeRobot's
//! `timestamp`, `frame_index`, `episode_index`, `index`, `task_index`, and the decision's own
//! fields as `gvla.decision_id`, `gvla.scene_id`, `gvla.region`, `gvla.t_s`, `gvla.facts`
//! (JSON), so the round trip keeps every decision. A dataset LeRobot wrote (without the
//! `gvla.*` columns) imports too: ids from episode and frame, `t_s` from `timestamp`,
//! default facts. Documented in `docs/data.md` ("LeRobot v3").

mod export;
mod read;

pub use export::export_lerobot;
pub use read::{import_lerobot, read_lerobot};

use crate::DataError;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::{Component, Path, PathBuf};

/// The LeRobot dataset version written and read.
pub const LEROBOT_VERSION: &str = "v3.0";
/// Paths inside a LeRobot dataset (LeRobot's `INFO_PATH`, `DEFAULT_TASKS_PATH`, …).
pub const INFO_PATH: &str = "meta/info.json";
pub const TASKS_PATH: &str = "meta/tasks.parquet";
pub const EPISODES_DIR: &str = "meta/episodes";
/// Ours: the decision dataset's `meta.json` (horizons, generator, import provenance).
pub const GVLA_META_PATH: &str = "meta/gvla.json";
const EPISODES_PATH: &str = "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet";
const DATA_PATH: &str = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet";
/// LeRobot's defaults: files per chunk folder, and data-file size before the next file.
const CHUNKS_SIZE: usize = 1000;
const DATA_FILE_MB: usize = 100;
const VIDEO_FILE_MB: usize = 200;

/// Feature keys.
pub const FRONT_KEY: &str = "observation.images.front";
pub const STATE_KEY: &str = "observation.state";
pub const ACTION_KEY: &str = "action";
const ID_KEY: &str = "gvla.decision_id";
const SCENE_KEY: &str = "gvla.scene_id";
const REGION_KEY: &str = "gvla.region";
const T_KEY: &str = "gvla.t_s";
const FACTS_KEY: &str = "gvla.facts";

/// One entry of `features` in `info.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Feature {
    /// `image`, `video`, `float32`, `float64`, `int64`, `string`, …
    pub dtype: String,
    pub shape: Vec<usize>,
    pub names: Option<serde_json::Value>,
    /// Video features carry their codec here.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub info: Option<serde_json::Value>,
}

/// `meta/info.json` (LeRobot's `DatasetInfo`). Unknown keys are accepted, as LeRobot
/// accepts them (`DatasetInfo.from_dict` ignores them): this is a foreign format, read
/// from datasets other versions of LeRobot wrote, not one of our configs.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Info {
    pub codebase_version: String,
    pub robot_type: Option<String>,
    pub total_episodes: usize,
    pub total_frames: usize,
    #[serde(default)]
    pub total_tasks: usize,
    #[serde(default = "chunks_size")]
    pub chunks_size: usize,
    #[serde(default = "data_file_mb")]
    pub data_files_size_in_mb: usize,
    #[serde(default = "video_file_mb")]
    pub video_files_size_in_mb: usize,
    pub fps: u32,
    #[serde(default)]
    pub splits: BTreeMap<String, String>,
    pub data_path: String,
    pub video_path: Option<String>,
    pub features: BTreeMap<String, Feature>,
}

fn chunks_size() -> usize {
    CHUNKS_SIZE
}
fn data_file_mb() -> usize {
    DATA_FILE_MB
}
fn video_file_mb() -> usize {
    VIDEO_FILE_MB
}

impl Info {
    /// Reads `dir/meta/info.json`: present, `codebase_version` "v3.0" (checked first, so a
    /// v2.1 dataset gets a version error rather than a field error), every field typed.
    pub fn read(dir: &Path) -> Result<Info, DataError> {
        let path = dir.join(INFO_PATH);
        if !path.is_file() {
            return Err(DataError::schema(
                &path,
                "missing: not a LeRobot v3 dataset",
            ));
        }
        let text = std::fs::read_to_string(&path).map_err(|e| DataError::io(&path, e))?;
        let value: serde_json::Value =
            serde_json::from_str(&text).map_err(|e| DataError::Json {
                path: path.clone(),
                source: e,
            })?;
        match value.get("codebase_version").and_then(|v| v.as_str()) {
            Some(LEROBOT_VERSION) => {}
            Some(v) => {
                return Err(DataError::schema(
                    &path,
                    format!(
                        "`codebase_version` is `{v}`; this build reads `{LEROBOT_VERSION}` \
                         (convert with lerobot's convert_dataset_v21_to_v30)"
                    ),
                ))
            }
            None => return Err(DataError::schema(&path, "missing `codebase_version`")),
        }
        let info: Info = serde_json::from_value(value)
            .map_err(|e| DataError::schema(&path, format!("field: {e}")))?;
        if info.fps == 0 || info.chunks_size == 0 {
            return Err(DataError::schema(
                &path,
                "`fps` and `chunks_size` must be positive",
            ));
        }
        Ok(info)
    }

    /// The feature `key`, or an error naming `info.json` and the key.
    pub(crate) fn feature(&self, dir: &Path, key: &str) -> Result<&Feature, DataError> {
        self.features.get(key).ok_or_else(|| {
            DataError::schema(dir.join(INFO_PATH), format!("`features` has no `{key}`"))
        })
    }
}

/// A path template of `info.json` (`data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet`)
/// filled in, as Python's `str.format` would for `{name}` and `{name:0Nd}`; the result
/// must be a relative path inside the dataset (no `..`, not absolute).
pub(crate) fn fill_template(template: &str, chunk: usize, file: usize) -> Result<PathBuf, String> {
    let mut out = String::new();
    let mut rest = template;
    while let Some(open) = rest.find('{') {
        out.push_str(&rest[..open]);
        let close = rest[open..]
            .find('}')
            .ok_or_else(|| format!("unclosed `{{` in `{template}`"))?;
        let field = &rest[open + 1..open + close];
        let (name, spec) = field.split_once(':').unwrap_or((field, ""));
        let value = match name {
            "chunk_index" => chunk,
            "file_index" => file,
            other => return Err(format!("unknown placeholder `{other}` in `{template}`")),
        };
        let width = match spec {
            "" | "d" => 0,
            s => s
                .strip_prefix('0')
                .and_then(|w| w.strip_suffix('d'))
                .and_then(|w| w.parse::<usize>().ok())
                .ok_or_else(|| format!("unsupported format `{s}` in `{template}`"))?,
        };
        out.push_str(&format!("{value:0width$}"));
        rest = &rest[open + close + 1..];
    }
    out.push_str(rest);
    let path = PathBuf::from(out);
    if path
        .components()
        .any(|c| !matches!(c, Component::Normal(_) | Component::CurDir))
    {
        return Err(format!(
            "`{}` must be a relative path inside the dataset",
            path.display()
        ));
    }
    Ok(path)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn templates_fill_as_python_format_does_and_stay_inside() {
        assert_eq!(
            fill_template(DATA_PATH, 0, 12).unwrap(),
            PathBuf::from("data/chunk-000/file-012.parquet")
        );
        assert_eq!(
            fill_template("d/{chunk_index}/{file_index:05d}.parquet", 3, 4).unwrap(),
            PathBuf::from("d/3/00004.parquet")
        );
        for bad in [
            "../{chunk_index}.parquet",
            "/abs/{file_index}",
            "{episode}.p",
            "{x",
        ] {
            assert!(fill_template(bad, 0, 0).is_err(), "{bad}");
        }
    }
}
