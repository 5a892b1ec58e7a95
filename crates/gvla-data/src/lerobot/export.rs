//! `gvla data export --format lerobot`: a decision dataset → a LeRobot v3.0 dataset. Scenes
//! become episodes (in the order of their first decision), decisions frames; one task per
//! region (`drive (region us)`). An episode never spans two data files; a file is closed
//! after the episode that takes its images over `data_files_size_in_mb` (LeRobot's rule).
//! Every file is written atomically, `meta/info.json` last.

use super::{
    fill_template, Feature, Info, ACTION_KEY, CHUNKS_SIZE, DATA_FILE_MB, DATA_PATH, EPISODES_PATH,
    FACTS_KEY, FRONT_KEY, GVLA_META_PATH, ID_KEY, INFO_PATH, LEROBOT_VERSION, REGION_KEY,
    SCENE_KEY, STATE_KEY, TASKS_PATH, T_KEY, VIDEO_FILE_MB,
};
use crate::table::{Codec, MissingVersion, TableFormat};
use crate::{DataError, Dataset, Decision};
use arrow_array::builder::{
    BinaryBuilder, FixedSizeListBuilder, Float64Builder, ListBuilder, StringBuilder,
};
use arrow_array::{
    ArrayRef, Float32Array, Float64Array, Int64Array, RecordBatch, StringArray, StructArray,
};
use arrow_schema::{DataType, Field, Schema};
use gvla_core::Waypoint;
use std::collections::BTreeMap;
use std::path::Path;
use std::sync::Arc;

/// The Parquet files of an export (LeRobot writes snappy).
pub(super) const FORMAT: TableFormat = TableFormat {
    version: 1,
    rows_per_batch: 1024,
    rows_per_group: 1024,
    codec: Codec::Snappy,
    missing_version: MissingVersion::Assume(1),
};

/// One episode as written: its scene's decisions and where they went.
struct Episode<'a> {
    decisions: Vec<&'a Decision>,
    task_index: usize,
    chunk: usize,
    file: usize,
    from: usize,
}

/// Exports `dataset` to a LeRobot v3.0 dataset at `out` (refused if `out` already holds
/// one). Returns the `info.json` written.
pub fn export_lerobot(dataset: &Dataset, out: &Path) -> Result<Info, DataError> {
    let info_path = out.join(INFO_PATH);
    if info_path.exists() {
        return Err(DataError::schema(
            &info_path,
            "already exists: export into an empty folder",
        ));
    }
    let (episodes, tasks) = plan_episodes(&dataset.decisions);
    let fps = frames_per_second(dataset.meta.horizons.stride_s);
    let mut files: BTreeMap<(usize, usize), Vec<&Episode>> = BTreeMap::new();
    for ep in &episodes {
        files.entry((ep.chunk, ep.file)).or_default().push(ep);
    }
    for ((chunk, file), eps) in &files {
        let rel = fill_template(DATA_PATH, *chunk, *file).map_err(DataError::Config)?;
        write_data_file(&out.join(rel), eps, &episodes, fps)?;
    }
    write_episodes(out, &episodes, &tasks)?;
    write_tasks(out, &tasks)?;
    let gvla_meta = out.join(GVLA_META_PATH);
    crate::write_atomic(&gvla_meta, &json_bytes(&gvla_meta, &dataset.meta)?)?;
    let info = info(dataset, &episodes, tasks.len(), fps);
    crate::write_atomic(&info_path, &json_bytes(&info_path, &info)?)?;
    Ok(info)
}

fn json_bytes<T: serde::Serialize>(path: &Path, value: &T) -> Result<Vec<u8>, DataError> {
    serde_json::to_vec_pretty(value).map_err(|e| DataError::Json {
        path: path.into(),
        source: e,
    })
}

/// LeRobot's frame rate for decisions `stride_s` apart (an integer, at least 1; the
/// decision's own time is kept exactly in `gvla.t_s`).
fn frames_per_second(stride_s: f64) -> u32 {
    (1.0 / stride_s).round().clamp(1.0, 1000.0) as u32
}

/// Groups decisions into episodes by scene (first-appearance order) and assigns tasks and
/// data files.
fn plan_episodes(decisions: &[Decision]) -> (Vec<Episode<'_>>, Vec<String>) {
    let mut order: Vec<&str> = Vec::new();
    let mut by_scene: BTreeMap<&str, Vec<&Decision>> = BTreeMap::new();
    for d in decisions {
        let e = by_scene.entry(&d.scene_id).or_default();
        if e.is_empty() {
            order.push(&d.scene_id);
        }
        e.push(d);
    }
    let mut tasks: Vec<String> = Vec::new();
    let (mut chunk, mut file, mut bytes, mut from) = (0, 0, 0usize, 0);
    let mut out = Vec::new();
    for scene in order {
        let ds = by_scene.remove(scene).unwrap_or_default();
        let task = format!("drive (region {})", ds[0].region);
        let task_index = tasks.iter().position(|t| *t == task).unwrap_or_else(|| {
            tasks.push(task);
            tasks.len() - 1
        });
        if bytes >= DATA_FILE_MB << 20 {
            (bytes, file) = (0, file + 1);
            if file == CHUNKS_SIZE {
                (chunk, file) = (chunk + 1, 0);
            }
        }
        bytes += ds.iter().map(|d| d.image_png.len()).sum::<usize>();
        let n = ds.len();
        out.push(Episode {
            decisions: ds,
            task_index,
            chunk,
            file,
            from,
        });
        from += n;
    }
    (out, tasks)
}

fn info(dataset: &Dataset, episodes: &[Episode], tasks: usize, fps: u32) -> Info {
    let h = &dataset.meta.horizons;
    let scalar = |dtype: &str| Feature {
        dtype: dtype.into(),
        shape: vec![1],
        names: None,
        info: None,
    };
    let waypoints = |prefix: &str, n: usize| Feature {
        dtype: "float64".into(),
        shape: vec![3 * n],
        names: Some(serde_json::json!((0..n)
            .flat_map(|k| ["dx", "dy", "dtheta"].map(|c| format!("{prefix}_{k}.{c}")))
            .collect::<Vec<_>>())),
        info: None,
    };
    let mut features = BTreeMap::new();
    features.insert(
        FRONT_KEY.to_string(),
        Feature {
            dtype: "image".into(),
            shape: vec![
                dataset.meta.image_height as usize,
                dataset.meta.image_width as usize,
                3,
            ],
            names: Some(serde_json::json!(["height", "width", "channels"])),
            info: None,
        },
    );
    features.insert(STATE_KEY.into(), waypoints("history", h.past_steps()));
    features.insert(ACTION_KEY.into(), waypoints("future", h.future_steps));
    features.insert("timestamp".into(), scalar("float32"));
    for k in ["frame_index", "episode_index", "index", "task_index"] {
        features.insert(k.into(), scalar("int64"));
    }
    for k in [ID_KEY, SCENE_KEY, REGION_KEY, FACTS_KEY] {
        features.insert(k.into(), scalar("string"));
    }
    features.insert(T_KEY.into(), scalar("float64"));
    Info {
        codebase_version: LEROBOT_VERSION.into(),
        robot_type: Some("car".into()),
        total_episodes: episodes.len(),
        total_frames: dataset.decisions.len(),
        total_tasks: tasks,
        chunks_size: CHUNKS_SIZE,
        data_files_size_in_mb: DATA_FILE_MB,
        video_files_size_in_mb: VIDEO_FILE_MB,
        fps,
        splits: BTreeMap::from([("train".into(), format!("0:{}", episodes.len()))]),
        data_path: DATA_PATH.into(),
        video_path: None,
        features,
    }
}

/// The Hugging Face `Image` feature's Arrow type, `struct<bytes: binary, path: string>`.
pub(super) fn image_fields() -> Vec<Field> {
    vec![
        Field::new("bytes", DataType::Binary, true),
        Field::new("path", DataType::Utf8, true),
    ]
}

fn waypoint_column(rows: &[&[Waypoint]], n: usize) -> ArrayRef {
    let mut b = FixedSizeListBuilder::new(Float64Builder::new(), 3 * n as i32);
    for ws in rows {
        for w in *ws {
            b.values().append_slice(&[w.dx, w.dy, w.dtheta]);
        }
        b.append(true);
    }
    Arc::new(b.finish())
}

/// One frame of the export: (episode index, frame index in it, episode, decision).
type Frame<'a> = (usize, usize, &'a Episode<'a>, &'a Decision);

fn write_data_file(
    path: &Path,
    eps: &[&Episode],
    all: &[Episode],
    fps: u32,
) -> Result<(), DataError> {
    let rows: Vec<Frame<'_>> = eps
        .iter()
        .flat_map(|ep| {
            let index = all.iter().position(|e| std::ptr::eq(e, *ep)).unwrap_or(0);
            ep.decisions
                .iter()
                .enumerate()
                .map(move |(f, d)| (index, f, *ep, *d))
        })
        .collect();
    let (past, fut) = match rows.first() {
        Some((_, _, _, d)) => (d.history.len(), d.future.len()),
        None => (0, 0),
    };
    let mut cols: Vec<(&str, ArrayRef)> = Vec::new();
    let mut bytes = BinaryBuilder::new();
    let mut names = StringBuilder::new();
    for (_, _, _, d) in &rows {
        bytes.append_value(&d.image_png);
        names.append_value(format!("{}.png", d.id));
    }
    let image = StructArray::new(
        image_fields().into(),
        vec![Arc::new(bytes.finish()), Arc::new(names.finish())],
        None,
    );
    cols.push((FRONT_KEY, Arc::new(image)));
    let hist: Vec<&[Waypoint]> = rows.iter().map(|r| r.3.history.as_slice()).collect();
    let futs: Vec<&[Waypoint]> = rows.iter().map(|r| r.3.future.as_slice()).collect();
    cols.push((STATE_KEY, waypoint_column(&hist, past)));
    cols.push((ACTION_KEY, waypoint_column(&futs, fut)));
    let int = |f: &dyn Fn(&Frame<'_>) -> usize| -> ArrayRef {
        Arc::new(rows.iter().map(|r| f(r) as i64).collect::<Int64Array>())
    };
    cols.push((
        "timestamp",
        Arc::new(
            rows.iter()
                .map(|r| (r.1 as f64 / f64::from(fps)) as f32)
                .collect::<Float32Array>(),
        ),
    ));
    cols.push(("frame_index", int(&|r| r.1)));
    cols.push(("episode_index", int(&|r| r.0)));
    cols.push(("index", int(&|r| r.2.from + r.1)));
    cols.push(("task_index", int(&|r| r.2.task_index)));
    let text = |f: &dyn Fn(&Decision) -> String| -> ArrayRef {
        Arc::new(rows.iter().map(|r| Some(f(r.3))).collect::<StringArray>())
    };
    cols.push((ID_KEY, text(&|d| d.id.clone())));
    cols.push((SCENE_KEY, text(&|d| d.scene_id.clone())));
    cols.push((REGION_KEY, text(&|d| d.region.clone())));
    cols.push((
        T_KEY,
        Arc::new(rows.iter().map(|r| r.3.t_s).collect::<Float64Array>()),
    ));
    let facts: Vec<String> = rows
        .iter()
        .map(|r| serde_json::to_string(&r.3.facts))
        .collect::<Result<_, _>>()
        .map_err(|e| DataError::Json {
            path: path.into(),
            source: e,
        })?;
    cols.push((FACTS_KEY, Arc::new(StringArray::from(facts))));
    write_columns(path, cols, &[])
}

/// Writes one record batch of the named columns (nullable fields, as pyarrow writes them)
/// with `metadata` in its Arrow schema (where pyarrow finds `pandas`).
fn write_columns(
    path: &Path,
    cols: Vec<(&str, ArrayRef)>,
    metadata: &[(String, String)],
) -> Result<(), DataError> {
    let fields: Vec<Field> = cols
        .iter()
        .map(|(n, a)| Field::new(*n, a.data_type().clone(), true))
        .collect();
    let schema = Arc::new(
        Schema::new(fields).with_metadata(metadata.iter().cloned().collect::<BTreeMap<_, _>>()),
    );
    let batch = RecordBatch::try_new(schema.clone(), cols.into_iter().map(|c| c.1).collect())
        .map_err(|source| DataError::Arrow {
            path: path.into(),
            source,
        })?;
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir).map_err(|e| DataError::io(dir, e))?;
    }
    FORMAT.write(path, schema, [Ok(batch)], &[])
}

fn write_episodes(out: &Path, episodes: &[Episode], tasks: &[String]) -> Result<(), DataError> {
    let path = out.join(fill_template(EPISODES_PATH, 0, 0).map_err(DataError::Config)?);
    let int = |f: &dyn Fn(usize, &Episode) -> usize| -> ArrayRef {
        Arc::new(
            episodes
                .iter()
                .enumerate()
                .map(|(i, e)| f(i, e) as i64)
                .collect::<Int64Array>(),
        )
    };
    let mut task_lists = ListBuilder::new(StringBuilder::new());
    for e in episodes {
        task_lists.values().append_value(&tasks[e.task_index]);
        task_lists.append(true);
    }
    let cols: Vec<(&str, ArrayRef)> = vec![
        ("episode_index", int(&|i, _| i)),
        ("tasks", Arc::new(task_lists.finish())),
        ("length", int(&|_, e| e.decisions.len())),
        ("data/chunk_index", int(&|_, e| e.chunk)),
        ("data/file_index", int(&|_, e| e.file)),
        ("dataset_from_index", int(&|_, e| e.from)),
        ("dataset_to_index", int(&|_, e| e.from + e.decisions.len())),
        ("meta/episodes/chunk_index", int(&|_, _| 0)),
        ("meta/episodes/file_index", int(&|_, _| 0)),
    ];
    write_columns(&path, cols, &[])
}

/// `meta/tasks.parquet` as pandas writes LeRobot's task frame: a `task_index` column and
/// the index `task`, declared in the `pandas` schema metadata so `pd.read_parquet` gives
/// back the indexed frame LeRobot looks tasks up in.
fn write_tasks(out: &Path, tasks: &[String]) -> Result<(), DataError> {
    let path = out.join(TASKS_PATH);
    let pandas = serde_json::json!({
        "index_columns": ["task"],
        "column_indexes": [{"name": null, "field_name": null, "pandas_type": "unicode",
                            "numpy_type": "object", "metadata": {"encoding": "UTF-8"}}],
        "columns": [
            {"name": "task_index", "field_name": "task_index", "pandas_type": "int64",
             "numpy_type": "int64", "metadata": null},
            {"name": "task", "field_name": "task", "pandas_type": "unicode",
             "numpy_type": "object", "metadata": null},
        ],
        "creator": {"library": "gvla", "version": env!("CARGO_PKG_VERSION")},
        "pandas_version": "2.2.0",
    });
    let cols: Vec<(&str, ArrayRef)> = vec![
        (
            "task_index",
            Arc::new((0..tasks.len() as i64).collect::<Int64Array>()),
        ),
        ("task", Arc::new(StringArray::from(tasks.to_vec()))),
    ];
    write_columns(&path, cols, &[("pandas".into(), pandas.to_string())])
}
