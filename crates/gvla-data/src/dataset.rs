//! The decision dataset on disk: `decisions.parquet` (one row per [`Decision`]) and
//! `meta.json` ([`DatasetMeta`]). Columns (schema version 1):
//!
//! | column | type | |
//! |---|---|---|
//! | `id`, `scene_id`, `region` | utf8 | |
//! | `t_s` | float64 | decision time in its scene |
//! | `history` | list<float64> | H_past × (Δx, Δy, Δθ), index k = u_{t−k|t} |
//! | `future` | list<float64> | H × (Δx, Δy, Δθ), index k−1 = u_{t+k|t} |
//! | `image_png` | binary | o_t as PNG |
//! | `event`, `maneuver` | utf8 | copies of the facts, for quick filtering |
//! | `ego_speed_mps` | float64 | copy of the facts |
//! | `facts_json` | utf8 | [`gvla_core::SceneFacts`] as JSON |

use crate::atomic::write_atomic_with;
use crate::table::{append_waypoints, unflatten_waypoints, Codec, MissingVersion, TableFormat};
use crate::{DataError, DatasetMeta, Decision, DECISIONS_FILE, META_FILE, SCHEMA_VERSION};
use arrow_array::builder::{BinaryBuilder, Float64Builder, ListBuilder, StringBuilder};
use arrow_array::{
    Array, ArrayRef, BinaryArray, Float64Array, ListArray, RecordBatch, StringArray,
};
use arrow_schema::{DataType, Field, Schema};
use gvla_core::{Horizons, SceneFacts, Waypoint};
use std::path::Path;
use std::sync::Arc;

/// `decisions.parquet`: the key was always written, so a file without it is foreign.
const FORMAT: TableFormat = TableFormat {
    version: SCHEMA_VERSION,
    rows_per_batch: 1024,
    rows_per_group: 1024,
    codec: Codec::Snappy,
    missing_version: MissingVersion::Refuse,
};

/// A decision dataset as read from disk: its `meta.json` and its rows. Every decision has
/// the history and future lengths of `meta.horizons` (checked on read), so consumers take
/// the horizons from here rather than guessing them from the rows.
#[derive(Debug, Clone, PartialEq)]
pub struct Dataset {
    pub meta: DatasetMeta,
    pub decisions: Vec<Decision>,
}

impl Dataset {
    /// The horizons every decision of the dataset was cut with.
    pub fn horizons(&self) -> &Horizons {
        &self.meta.horizons
    }
}

fn schema() -> Schema {
    let list = |name: &str| {
        Field::new(
            name,
            DataType::List(Arc::new(Field::new("item", DataType::Float64, true))),
            false,
        )
    };
    Schema::new(vec![
        Field::new("id", DataType::Utf8, false),
        Field::new("scene_id", DataType::Utf8, false),
        Field::new("region", DataType::Utf8, false),
        Field::new("t_s", DataType::Float64, false),
        list("history"),
        list("future"),
        Field::new("image_png", DataType::Binary, false),
        Field::new("event", DataType::Utf8, false),
        Field::new("maneuver", DataType::Utf8, false),
        Field::new("ego_speed_mps", DataType::Float64, false),
        Field::new("facts_json", DataType::Utf8, false),
    ])
}

/// Writes `meta.json` and `decisions.parquet` into `dir` (created if missing). Both files are
/// written to temp files first; the old `meta.json` is removed before the new Parquet file
/// is renamed into place and the new `meta.json` is renamed last, so a failure at any point
/// leaves no `meta.json` that describes the wrong table.
pub fn write_dataset(
    dir: &Path,
    meta: &DatasetMeta,
    decisions: &[Decision],
) -> Result<(), DataError> {
    if meta.schema_version != SCHEMA_VERSION {
        return Err(DataError::Config(format!(
            "meta.schema_version is {}, this build writes {SCHEMA_VERSION}",
            meta.schema_version
        )));
    }
    if meta.decisions != decisions.len() {
        return Err(DataError::Config(format!(
            "meta.decisions is {} but {} decisions were given",
            meta.decisions,
            decisions.len()
        )));
    }
    check_rows(&dir.join(DECISIONS_FILE), meta, decisions)?;
    std::fs::create_dir_all(dir).map_err(|e| DataError::io(dir, e))?;
    // Temp files of an earlier, killed write (`gvla sim`, `gvla data import`) go first.
    crate::atomic::remove_stale_temps(dir)?;
    let meta_path = dir.join(META_FILE);
    let table_path = dir.join(DECISIONS_FILE);
    let meta_json = serde_json::to_vec_pretty(meta).map_err(|e| DataError::Json {
        path: meta_path.clone(),
        source: e,
    })?;
    match std::fs::remove_file(&meta_path) {
        Ok(()) => {}
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
        Err(e) => return Err(DataError::io(&meta_path, e)),
    }
    write_table(&table_path, decisions)?;
    write_atomic_with(&meta_path, |file| {
        use std::io::Write;
        file.write_all(&meta_json)
            .map_err(|e| DataError::io(&meta_path, e))
    })
}

/// Refuses rows a reader would refuse, before anything on disk is touched.
fn check_rows(path: &Path, meta: &DatasetMeta, decisions: &[Decision]) -> Result<(), DataError> {
    let (past, fut) = (meta.horizons.past_steps(), meta.horizons.future_steps);
    for (row, d) in decisions.iter().enumerate() {
        let err = |column: &str, message: String| DataError::Row {
            path: path.into(),
            row,
            column: column.into(),
            message,
        };
        for (column, ws, n) in [("history", &d.history, past), ("future", &d.future, fut)] {
            if ws.len() != n {
                return Err(err(
                    column,
                    format!("{} waypoints, the horizons need {n}", ws.len()),
                ));
            }
            if let Some(k) = ws.iter().position(|w| !w.is_finite()) {
                return Err(err(column, format!("non-finite waypoint {k}")));
            }
        }
        if !d.t_s.is_finite() {
            return Err(err("t_s", format!("non-finite time {}", d.t_s)));
        }
    }
    check_against_meta(path, meta, decisions)
}

/// `meta.json`'s counts, region and image size must describe the table: a reader trusts
/// them (e.g. the image size a policy was trained for), so a mismatch is refused naming
/// the field, on write and on read.
fn check_against_meta(
    path: &Path,
    meta: &DatasetMeta,
    decisions: &[Decision],
) -> Result<(), DataError> {
    let meta_path = path.with_file_name(META_FILE);
    let scenes: std::collections::BTreeSet<&str> =
        decisions.iter().map(|d| d.scene_id.as_str()).collect();
    if scenes.len() != meta.scenes {
        return Err(DataError::schema(
            &meta_path,
            format!(
                "`scenes` is {}, but {} holds decisions of {} scenes",
                meta.scenes,
                DECISIONS_FILE,
                scenes.len()
            ),
        ));
    }
    let (w, h) = (meta.image_width, meta.image_height);
    for (row, d) in decisions.iter().enumerate() {
        let err = |column: &str, message: String| DataError::Row {
            path: path.into(),
            row,
            column: column.into(),
            message,
        };
        if meta.region != "mixed" && d.region != meta.region {
            return Err(err(
                "region",
                format!(
                    "`{}`, but meta.json's `region` is `{}`",
                    d.region, meta.region
                ),
            ));
        }
        let dims = image::ImageReader::new(std::io::Cursor::new(&d.image_png))
            .with_guessed_format()
            .ok()
            .and_then(|r| r.into_dimensions().ok());
        match dims {
            Some(dims) if dims == (w, h) => {}
            Some((iw, ih)) => {
                return Err(err(
                    "image_png",
                    format!("{iw}×{ih} image, but meta.json's image size is {w}×{h}"),
                ))
            }
            None => return Err(err("image_png", "not a PNG or JPEG image".into())),
        }
    }
    Ok(())
}

fn write_table(path: &Path, decisions: &[Decision]) -> Result<(), DataError> {
    let schema = Arc::new(schema());
    let batches = decisions
        .chunks(FORMAT.rows_per_batch)
        .map(|chunk| to_batch(path, &schema, chunk));
    FORMAT.write(path, schema.clone(), batches, &[])
}

fn to_batch(
    path: &Path,
    schema: &Arc<Schema>,
    chunk: &[Decision],
) -> Result<RecordBatch, DataError> {
    let mut id = StringBuilder::new();
    let mut scene = StringBuilder::new();
    let mut region = StringBuilder::new();
    let mut t = Float64Builder::new();
    let mut hist = ListBuilder::new(Float64Builder::new());
    let mut fut = ListBuilder::new(Float64Builder::new());
    let mut img = BinaryBuilder::new();
    let mut event = StringBuilder::new();
    let mut man = StringBuilder::new();
    let mut speed = Float64Builder::new();
    let mut facts = StringBuilder::new();
    for d in chunk {
        id.append_value(&d.id);
        scene.append_value(&d.scene_id);
        region.append_value(&d.region);
        t.append_value(d.t_s);
        append_waypoints(&mut hist, Some(&d.history));
        append_waypoints(&mut fut, Some(&d.future));
        img.append_value(&d.image_png);
        event.append_value(d.facts.event.as_str());
        man.append_value(d.facts.maneuver.as_str());
        speed.append_value(d.facts.ego_speed_mps);
        let json = serde_json::to_string(&d.facts).map_err(|e| DataError::Json {
            path: path.into(),
            source: e,
        })?;
        facts.append_value(json);
    }
    let cols: Vec<ArrayRef> = vec![
        Arc::new(id.finish()),
        Arc::new(scene.finish()),
        Arc::new(region.finish()),
        Arc::new(t.finish()),
        Arc::new(hist.finish()),
        Arc::new(fut.finish()),
        Arc::new(img.finish()),
        Arc::new(event.finish()),
        Arc::new(man.finish()),
        Arc::new(speed.finish()),
        Arc::new(facts.finish()),
    ];
    RecordBatch::try_new(schema.clone(), cols).map_err(|e| DataError::Arrow {
        path: path.into(),
        source: e,
    })
}

/// Reads a dataset directory: checks `meta.json` (schema version, horizons), the Parquet
/// schema and every row (waypoint counts, finite values, facts JSON), and that meta.json's
/// `scenes`, `region` and image size describe the table.
pub fn load_decisions(dir: &Path) -> Result<Dataset, DataError> {
    let meta_path = dir.join(META_FILE);
    if !meta_path.exists() {
        return Err(DataError::schema(
            &meta_path,
            "missing: not a decision dataset (or an interrupted write)",
        ));
    }
    let meta = DatasetMeta::read(&meta_path)?;
    let path = dir.join(DECISIONS_FILE);
    let (_, batches) = FORMAT.open(&path)?;
    let mut out = Vec::with_capacity(meta.decisions);
    for batch in batches {
        let first_row = out.len();
        read_batch(&path, &meta, &batch?, first_row, &mut out)?;
    }
    if out.len() != meta.decisions {
        return Err(DataError::schema(
            &path,
            format!("{} rows, but meta.json says {}", out.len(), meta.decisions),
        ));
    }
    check_against_meta(&path, &meta, &out)?;
    Ok(Dataset {
        meta,
        decisions: out,
    })
}

fn column<'a, T: Array + 'static>(
    path: &Path,
    batch: &'a RecordBatch,
    name: &str,
) -> Result<&'a T, DataError> {
    let col = batch
        .column_by_name(name)
        .ok_or_else(|| DataError::schema(path, format!("missing column `{name}`")))?;
    if col.null_count() > 0 {
        return Err(DataError::schema(
            path,
            format!("column `{name}` has nulls"),
        ));
    }
    col.as_any().downcast_ref::<T>().ok_or_else(|| {
        DataError::schema(
            path,
            format!("column `{name}` has type {}", col.data_type()),
        )
    })
}

struct Columns<'a> {
    id: &'a StringArray,
    scene: &'a StringArray,
    region: &'a StringArray,
    t: &'a Float64Array,
    hist: &'a ListArray,
    fut: &'a ListArray,
    img: &'a BinaryArray,
    facts: &'a StringArray,
}

fn read_batch(
    path: &Path,
    meta: &DatasetMeta,
    batch: &RecordBatch,
    first_row: usize,
    out: &mut Vec<Decision>,
) -> Result<(), DataError> {
    let c = Columns {
        id: column(path, batch, "id")?,
        scene: column(path, batch, "scene_id")?,
        region: column(path, batch, "region")?,
        t: column(path, batch, "t_s")?,
        hist: column(path, batch, "history")?,
        fut: column(path, batch, "future")?,
        img: column(path, batch, "image_png")?,
        facts: column(path, batch, "facts_json")?,
    };
    for i in 0..batch.num_rows() {
        let row = first_row + i;
        let err = |column: &str, message: String| DataError::Row {
            path: path.into(),
            row,
            column: column.into(),
            message,
        };
        let history =
            waypoints(c.hist, i, meta.horizons.past_steps()).map_err(|m| err("history", m))?;
        let future =
            waypoints(c.fut, i, meta.horizons.future_steps).map_err(|m| err("future", m))?;
        let t_s = c.t.value(i);
        if !t_s.is_finite() {
            return Err(err("t_s", format!("non-finite time {t_s}")));
        }
        let facts: SceneFacts =
            serde_json::from_str(c.facts.value(i)).map_err(|e| err("facts_json", e.to_string()))?;
        out.push(Decision {
            id: c.id.value(i).to_string(),
            scene_id: c.scene.value(i).to_string(),
            region: c.region.value(i).to_string(),
            t_s,
            history,
            future,
            image_png: c.img.value(i).to_vec(),
            facts,
        });
    }
    Ok(())
}

fn waypoints(list: &ListArray, i: usize, expected: usize) -> Result<Vec<Waypoint>, String> {
    let ws = unflatten_waypoints(&list.value(i), Some(expected))?;
    match ws.iter().position(|w| !w.is_finite()) {
        Some(k) => Err(format!("non-finite waypoint {k}")),
        None => Ok(ws),
    }
}
