//! `gvla data import --format lerobot`: a LeRobot v3.0 dataset → a decision dataset.
//! Everything is read and checked before anything is written: `meta/info.json` (version,
//! the camera, state and action features with their dtypes and shapes), the episodes'
//! files (counts, frame ranges), then every data row. Errors name the file and the field,
//! or the file, row and column. Video cameras are refused (no decoder here).

use super::export::FORMAT;
use super::{
    fill_template, Feature, Info, ACTION_KEY, EPISODES_DIR, FACTS_KEY, FRONT_KEY, GVLA_META_PATH,
    ID_KEY, INFO_PATH, REGION_KEY, SCENE_KEY, STATE_KEY, T_KEY,
};
use crate::scored::{as_f64, as_f64_lists, as_utf8};
use crate::table::unflatten_waypoints;
use crate::{write_dataset, DataError, Dataset, DatasetMeta, Decision, ImportConfig, ImportInfo};
use arrow_array::cast::AsArray;
use arrow_array::types::Int64Type;
use arrow_array::{Array, ArrayRef, Float64Array, ListArray, RecordBatch, StringArray};
use arrow_schema::DataType;
use gvla_core::{Horizons, SceneFacts};
use std::path::{Path, PathBuf};

/// Imports the LeRobot v3.0 dataset at `from` into a decision dataset at `out`; `camera` is
/// the image feature to use (default `observation.images.front`, else the only camera).
pub fn import_lerobot(
    from: &Path,
    out: &Path,
    cfg: &ImportConfig,
    camera: Option<&str>,
) -> Result<DatasetMeta, DataError> {
    let ds = read_lerobot(from, cfg, camera)?;
    write_dataset(out, &ds.meta, &ds.decisions)?;
    Ok(ds.meta)
}

/// Reads the LeRobot v3.0 dataset at `from`. Its horizons are those of `meta/gvla.json`
/// where it was exported by gvla, else `cfg.horizons`; decisions without `gvla.region`
/// get `cfg.default_region`.
pub fn read_lerobot(
    from: &Path,
    cfg: &ImportConfig,
    camera: Option<&str>,
) -> Result<Dataset, DataError> {
    let info = Info::read(from)?;
    let own = from.join(GVLA_META_PATH);
    let own = own.is_file().then(|| DatasetMeta::read(&own)).transpose()?;
    let horizons = own.as_ref().map_or(&cfg.horizons, |m| &m.horizons).clone();
    horizons.validate()?;
    let camera = pick_camera(from, &info, camera)?;
    let (height, width) = image_shape(from, &info, &camera)?;
    check_waypoints(from, &info, STATE_KEY, horizons.past_steps())?;
    check_waypoints(from, &info, ACTION_KEY, horizons.future_steps)?;
    let files = data_files(from, &info)?;
    let mut decisions = Vec::with_capacity(info.total_frames);
    for file in &files {
        read_data_file(file, &camera, &horizons, cfg, &mut decisions)?;
    }
    if decisions.len() != info.total_frames {
        return Err(DataError::schema(
            from.join(INFO_PATH),
            format!(
                "`total_frames` is {}, but the data files hold {} frames",
                info.total_frames,
                decisions.len()
            ),
        ));
    }
    let meta = match own {
        Some(m) => m,
        None => foreign_meta(from, cfg, horizons, (width, height), &decisions),
    };
    Ok(Dataset { meta, decisions })
}

fn foreign_meta(
    from: &Path,
    cfg: &ImportConfig,
    horizons: Horizons,
    (width, height): (u32, u32),
    decisions: &[Decision],
) -> DatasetMeta {
    let import = ImportInfo {
        from: from.display().to_string(),
        default_region: cfg.default_region.clone(),
        scene_tags: Default::default(),
    };
    DatasetMeta::imported("lerobot", horizons, (width, height), decisions, import)
}

fn info_err(from: &Path, message: String) -> DataError {
    DataError::schema(from.join(INFO_PATH), message)
}

/// The camera feature: the one asked for, else `observation.images.front`, else the only
/// `observation.images.*` feature. A video camera is refused.
fn pick_camera(from: &Path, info: &Info, asked: Option<&str>) -> Result<String, DataError> {
    let cameras: Vec<&String> = info
        .features
        .iter()
        .filter(|(k, f)| k.starts_with("observation.images.") || f.dtype == "image")
        .map(|(k, _)| k)
        .collect();
    let key = match asked {
        Some(k) => k.to_string(),
        None if info.features.contains_key(FRONT_KEY) => FRONT_KEY.to_string(),
        None if cameras.len() == 1 => cameras[0].clone(),
        None => {
            return Err(info_err(
                from,
                format!("cannot tell the front camera among {cameras:?}; name it (--camera KEY)"),
            ))
        }
    };
    let f = info.feature(from, &key)?;
    match f.dtype.as_str() {
        "image" => Ok(key),
        "video" => Err(info_err(
            from,
            format!(
                "feature `{key}`: video features are not supported; re-export the dataset \
                 with images (dtype `image`, e.g. lerobot's `--dataset.video=false`)"
            ),
        )),
        other => Err(info_err(
            from,
            format!("feature `{key}`: dtype `{other}` is not a camera (expected `image`)"),
        )),
    }
}

/// (height, width) of the camera from its `[height, width, 3]` shape.
fn image_shape(from: &Path, info: &Info, key: &str) -> Result<(u32, u32), DataError> {
    let Feature { shape, .. } = info.feature(from, key)?;
    match shape.as_slice() {
        [h, w, 3] if (1..=4096).contains(h) && (1..=4096).contains(w) => Ok((*h as u32, *w as u32)),
        other => Err(info_err(
            from,
            format!("feature `{key}`: shape {other:?}, expected [height, width, 3]"),
        )),
    }
}

fn check_waypoints(from: &Path, info: &Info, key: &str, n: usize) -> Result<(), DataError> {
    let f = info.feature(from, key)?;
    if !matches!(f.dtype.as_str(), "float64" | "float32" | "float16") {
        return Err(info_err(
            from,
            format!("feature `{key}`: dtype `{}`, expected a float", f.dtype),
        ));
    }
    if f.shape != [3 * n] {
        return Err(info_err(
            from,
            format!(
                "feature `{key}`: shape {:?}, but the horizons need [{}] ({n} waypoints × \
                 (dx, dy, dθ))",
                f.shape,
                3 * n
            ),
        ));
    }
    Ok(())
}

/// The data files the episodes point at, in episode order; the episodes' lengths and frame
/// ranges are checked against `info.json`.
fn data_files(from: &Path, info: &Info) -> Result<Vec<PathBuf>, DataError> {
    let dir = from.join(EPISODES_DIR);
    let mut paths: Vec<PathBuf> = std::fs::read_dir(&dir)
        .map_err(|e| DataError::io(&dir, e))?
        .flatten()
        .flat_map(|chunk| {
            std::fs::read_dir(chunk.path())
                .into_iter()
                .flatten()
                .flatten()
        })
        .map(|f| f.path())
        .filter(|p| p.extension().is_some_and(|e| e == "parquet"))
        .collect();
    paths.sort();
    let mut files: Vec<PathBuf> = Vec::new();
    let (mut episodes, mut next) = (0usize, 0i64);
    for path in &paths {
        let (_, batches) = FORMAT.open(path)?;
        for batch in batches {
            let batch = batch?;
            let col = |name: &str| int_column(path, &batch, name);
            let (chunk, file) = (col("data/chunk_index")?, col("data/file_index")?);
            let (start, end) = (col("dataset_from_index")?, col("dataset_to_index")?);
            let len = col("length")?;
            for i in 0..batch.num_rows() {
                if start.value(i) != next || end.value(i) - start.value(i) != len.value(i) {
                    return Err(row_err(
                        path,
                        episodes,
                        "dataset_from_index",
                        format!(
                            "frames {}..{} of length {} do not follow frame {next}",
                            start.value(i),
                            end.value(i),
                            len.value(i)
                        ),
                    ));
                }
                next = end.value(i);
                episodes += 1;
                let rel = fill_template(
                    &info.data_path,
                    chunk.value(i) as usize,
                    file.value(i) as usize,
                )
                .map_err(|m| info_err(from, format!("`data_path`: {m}")))?;
                let data = from.join(rel);
                if !files.contains(&data) {
                    files.push(data);
                }
            }
        }
    }
    if episodes != info.total_episodes {
        return Err(info_err(
            from,
            format!(
                "`total_episodes` is {}, but {} lists {episodes}",
                info.total_episodes,
                dir.display()
            ),
        ));
    }
    Ok(files)
}

fn row_err(path: &Path, row: usize, column: &str, message: String) -> DataError {
    DataError::Row {
        path: path.into(),
        row,
        column: column.into(),
        message,
    }
}

fn any_column<'a>(
    path: &Path,
    batch: &'a RecordBatch,
    name: &str,
) -> Result<&'a ArrayRef, DataError> {
    batch.column_by_name(name).ok_or_else(|| {
        DataError::schema(
            path,
            format!("missing column `{name}` (a feature of meta/info.json)"),
        )
    })
}

fn int_column<'a>(
    path: &Path,
    batch: &'a RecordBatch,
    name: &str,
) -> Result<&'a arrow_array::Int64Array, DataError> {
    let a = any_column(path, batch, name)?;
    a.as_primitive_opt::<Int64Type>()
        .filter(|a| a.null_count() == 0)
        .ok_or_else(|| {
            DataError::schema(
                path,
                format!(
                    "column `{name}`: type {} with {} nulls, expected int64 without nulls",
                    a.data_type(),
                    a.null_count()
                ),
            )
        })
}

/// The frame columns of one batch, converted to the types read.
struct Frames {
    image: ArrayRef,
    state: ListArray,
    action: ListArray,
    episode: arrow_array::Int64Array,
    frame: arrow_array::Int64Array,
    timestamp: Float64Array,
    id: Option<StringArray>,
    scene: Option<StringArray>,
    region: Option<StringArray>,
    t: Option<Float64Array>,
    facts: Option<StringArray>,
}

fn frames(
    path: &Path,
    batch: &RecordBatch,
    camera: &str,
    row0: usize,
) -> Result<Frames, DataError> {
    let ty = |name: &str, a: &ArrayRef, want: &str| {
        DataError::schema(
            path,
            format!("column `{name}`: type {}, expected {want}", a.data_type()),
        )
    };
    let list = |name: &str| -> Result<ListArray, DataError> {
        let a = any_column(path, batch, name)?;
        let l = as_f64_lists(a)
            .map_err(|m| DataError::schema(path, format!("column `{name}`: {m}")))?;
        Ok(l.as_list::<i32>().clone())
    };
    let text = |name: &str| -> Result<Option<StringArray>, DataError> {
        let Some(a) = batch.column_by_name(name) else {
            return Ok(None);
        };
        let s = as_utf8(a).ok_or_else(|| ty(name, a, "a string"))?;
        no_nulls(path, name, &s, row0)?;
        Ok(Some(s.as_string::<i32>().clone()))
    };
    let float = |name: &str, a: &ArrayRef| -> Result<Float64Array, DataError> {
        let f = as_f64(a).ok_or_else(|| ty(name, a, "a float"))?;
        no_nulls(path, name, &f, row0)?;
        Ok(f.as_primitive::<arrow_array::types::Float64Type>().clone())
    };
    let image = any_column(path, batch, camera)?.clone();
    if !matches!(image.data_type(), DataType::Struct(_)) {
        return Err(ty(
            camera,
            &image,
            "the Image struct {bytes: binary, path: string}",
        ));
    }
    Ok(Frames {
        image,
        state: list(STATE_KEY)?,
        action: list(ACTION_KEY)?,
        episode: int_column(path, batch, "episode_index")?.clone(),
        frame: int_column(path, batch, "frame_index")?.clone(),
        timestamp: float("timestamp", any_column(path, batch, "timestamp")?)?,
        id: text(ID_KEY)?,
        scene: text(SCENE_KEY)?,
        region: text(REGION_KEY)?,
        t: batch
            .column_by_name(T_KEY)
            .map(|a| float(T_KEY, a))
            .transpose()?,
        facts: text(FACTS_KEY)?,
    })
}

fn no_nulls(path: &Path, name: &str, a: &ArrayRef, row0: usize) -> Result<(), DataError> {
    match (0..a.len()).find(|&i| a.is_null(i)) {
        Some(row) => Err(row_err(path, row0 + row, name, "null".into())),
        None => Ok(()),
    }
}

/// The embedded bytes of row `i` of an `Image` struct column.
fn image_bytes(image: &ArrayRef, i: usize) -> Result<Vec<u8>, String> {
    let s = image.as_struct();
    let bytes = s
        .column_by_name("bytes")
        .ok_or("the Image struct has no `bytes` field")?;
    if image.is_null(i) || bytes.is_null(i) {
        return Err("no embedded image bytes (an image stored by path only is not read)".into());
    }
    match bytes.data_type() {
        DataType::Binary => Ok(bytes.as_binary::<i32>().value(i).to_vec()),
        DataType::LargeBinary => Ok(bytes.as_binary::<i64>().value(i).to_vec()),
        DataType::BinaryView => Ok(bytes.as_binary_view().value(i).to_vec()),
        other => Err(format!("`bytes` has type {other}, expected binary")),
    }
}

fn read_data_file(
    path: &Path,
    camera: &str,
    horizons: &Horizons,
    cfg: &ImportConfig,
    out: &mut Vec<Decision>,
) -> Result<(), DataError> {
    if !path.is_file() {
        return Err(DataError::schema(
            path,
            "missing: an episode of meta/episodes points at it",
        ));
    }
    let (_, batches) = FORMAT.open(path)?;
    let mut row0 = 0;
    for batch in batches {
        let batch = batch?;
        let c = frames(path, &batch, camera, row0)?;
        for i in 0..batch.num_rows() {
            let row = row0 + i;
            let err = |column: &str, m: String| row_err(path, row, column, m);
            let history = unflatten_waypoints(&c.state.value(i), Some(horizons.past_steps()))
                .map_err(|m| err(STATE_KEY, m))?;
            let future = unflatten_waypoints(&c.action.value(i), Some(horizons.future_steps))
                .map_err(|m| err(ACTION_KEY, m))?;
            let scene_id = match &c.scene {
                Some(s) => s.value(i).to_string(),
                None => format!("episode-{:06}", c.episode.value(i)),
            };
            let facts = match &c.facts {
                Some(f) => {
                    serde_json::from_str(f.value(i)).map_err(|e| err(FACTS_KEY, e.to_string()))?
                }
                None => SceneFacts::default(),
            };
            out.push(Decision {
                id: match &c.id {
                    Some(s) => s.value(i).to_string(),
                    None => format!("{scene_id}-{:06}", c.frame.value(i)),
                },
                region: c
                    .region
                    .as_ref()
                    .map_or(cfg.default_region.clone(), |r| r.value(i).to_string()),
                t_s: c.t.as_ref().map_or(c.timestamp.value(i), |t| t.value(i)),
                scene_id,
                history,
                future,
                image_png: image_bytes(&c.image, i).map_err(|m| err(camera, m))?,
                facts,
            });
        }
        row0 += batch.num_rows();
    }
    Ok(())
}
