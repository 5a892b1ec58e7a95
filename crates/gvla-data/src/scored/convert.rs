//! The open side of the scored-table contract: the column types other writers use
//! (Polars, Spark, Ray, pyarrow) converted to the table's own types before the columns are
//! read and validated. Strings: `utf8`, `large_utf8`, `utf8_view`. Floats: `float64`,
//! `float32`, `float16`. Lists: `list`, `large_list`, `fixed_size_list`, `list_view`,
//! `large_list_view`, of `float32`, `float64` or `float16` items, or of `uint16` items that
//! hold bfloat16 bits where the column's field metadata says `gvla.dtype = bfloat16` (Arrow
//! has no bfloat16 type). Embeddings given in float64 are narrowed to float32. A column of
//! any other type is refused, naming the file and column; a list whose offsets do not fit
//! the table's (32-bit) layout names the row.

use super::ScoredError;
use crate::DataError;
use arrow_array::builder::{Float32Builder, Float64Builder, ListBuilder};
use arrow_array::cast::AsArray;
use arrow_array::types::{Float16Type, Float32Type, Float64Type, UInt16Type};
use arrow_array::{Array, ArrayRef, Float64Array, RecordBatch, StringArray};
use arrow_schema::{DataType, Field, Schema};
use std::path::Path;
use std::sync::Arc;

/// Field-metadata key marking a `uint16` list column as bfloat16 bits.
pub const DTYPE_KEY: &str = "gvla.dtype";

/// What the reader wants a known column to be.
#[derive(Clone, Copy)]
enum Kind {
    Str,
    F64,
    Bool,
    /// Embeddings: list<float32>.
    F32List,
    /// Waypoints: list<float64>.
    F64List,
}

/// Every column the contract names, with its type; other columns are dropped (ignored).
const COLUMNS: [(&str, Kind); 21] = [
    ("decision_id", Kind::Str),
    ("scene_id", Kind::Str),
    ("region", Kind::Str),
    ("base_ade", Kind::F64),
    ("slow_ade", Kind::F64),
    ("base_latency_ms", Kind::F64),
    ("slow_latency_ms", Kind::F64),
    ("embedding", Kind::F32List),
    ("scene_embedding", Kind::F32List),
    ("base_prefill_ms", Kind::F64),
    ("base_waypoints", Kind::F64List),
    ("slow_waypoints", Kind::F64List),
    ("reasoning", Kind::Str),
    ("event", Kind::Str),
    ("slow_parsed", Kind::Bool),
    ("base_parsed", Kind::Bool),
    ("latent_ade", Kind::F64),
    ("latent_latency_ms", Kind::F64),
    ("latent_waypoints", Kind::F64List),
    ("latent_reasoning", Kind::Str),
    ("latent_parsed", Kind::Bool),
];

/// The contract's columns of `batch` in the table's own types; `row0` is the file row of
/// the batch's first row (for errors).
pub(super) fn normalize(
    path: &Path,
    batch: &RecordBatch,
    row0: usize,
) -> Result<RecordBatch, DataError> {
    let schema = batch.schema();
    let mut fields = Vec::new();
    let mut cols = Vec::new();
    for (name, kind) in COLUMNS {
        let Ok(field) = schema.field_with_name(name) else {
            continue;
        };
        let Some(a) = batch.column_by_name(name) else {
            continue;
        };
        let bf16 = field.metadata().get(DTYPE_KEY).map(String::as_str) == Some("bfloat16");
        let converted = convert(a, kind, bf16).map_err(|e| match e {
            Problem::Type(expected) => DataError::from(ScoredError::WrongType {
                path: path.to_path_buf(),
                column: name,
                found: a.data_type().to_string(),
                expected,
            }),
            Problem::Row(row, message) => DataError::Row {
                path: path.to_path_buf(),
                row: row0 + row,
                column: name.to_string(),
                message,
            },
        })?;
        fields.push(Field::new(name, converted.data_type().clone(), true));
        cols.push(converted);
    }
    RecordBatch::try_new(Arc::new(Schema::new(fields)), cols).map_err(|source| DataError::Arrow {
        path: path.to_path_buf(),
        source,
    })
}

/// A column of any accepted list kind and float item type as list<float64> (the LeRobot
/// reader's `observation.state` / `action`); the error says what is wrong with it.
pub(crate) fn as_f64_lists(a: &ArrayRef) -> Result<ArrayRef, String> {
    to_list(a, Item::F64).map_err(|p| match p {
        Problem::Type(expected) => format!("type {}, expected {expected}", a.data_type()),
        Problem::Row(row, message) => format!("row {row}: {message}"),
    })
}

/// A `utf8`, `large_utf8` or `utf8_view` column as `utf8`; `None` for another type.
pub(crate) fn as_utf8(a: &ArrayRef) -> Option<ArrayRef> {
    to_utf8(a)
}

/// A `float64`, `float32` or `float16` column as `float64`; `None` for another type.
pub(crate) fn as_f64(a: &ArrayRef) -> Option<ArrayRef> {
    to_f64(a)
}

/// Why a column could not be converted: its type (with what was expected), or one row.
enum Problem {
    Type(&'static str),
    Row(usize, String),
}

fn convert(a: &ArrayRef, kind: Kind, bf16: bool) -> Result<ArrayRef, Problem> {
    let out: Option<ArrayRef> = match kind {
        Kind::Str => to_utf8(a),
        Kind::F64 => to_f64(a),
        Kind::Bool => matches!(a.data_type(), DataType::Boolean).then(|| a.clone()),
        Kind::F32List => return to_list(a, Item::F32 { bf16 }),
        Kind::F64List => return to_list(a, Item::F64),
    };
    out.ok_or(Problem::Type(match kind {
        Kind::Str => "utf8 (or large_utf8, utf8_view)",
        Kind::F64 => "float64 (or float32, float16)",
        _ => "bool",
    }))
}

fn to_utf8(a: &ArrayRef) -> Option<ArrayRef> {
    match a.data_type() {
        DataType::Utf8 => Some(a.clone()),
        DataType::LargeUtf8 => Some(Arc::new(
            a.as_string::<i64>().iter().collect::<StringArray>(),
        )),
        DataType::Utf8View => Some(Arc::new(a.as_string_view().iter().collect::<StringArray>())),
        _ => None,
    }
}

fn to_f64(a: &ArrayRef) -> Option<ArrayRef> {
    let out: Float64Array = match a.data_type() {
        DataType::Float64 => return Some(a.clone()),
        DataType::Float32 => a.as_primitive::<Float32Type>().unary(f64::from),
        DataType::Float16 => a.as_primitive::<Float16Type>().unary(|x| x.to_f64()),
        _ => return None,
    };
    Some(Arc::new(out))
}

/// The item type a list column is converted to.
#[derive(Clone, Copy)]
enum Item {
    F32 { bf16: bool },
    F64,
}

/// Per row, its (start, length) span into the flat values; `None` for a null row.
type Spans = Vec<Option<(usize, usize)>>;

/// A list column's rows as (start, length) spans into its flat values, `None` for a null
/// row, and the flat values; `None` for a type that is not a list.
fn spans(a: &ArrayRef) -> Option<(Spans, ArrayRef)> {
    let valid = |i: usize| a.is_valid(i);
    let n = a.len();
    let (spans, values): (Spans, ArrayRef) = match a.data_type() {
        DataType::List(_) => {
            let l = a.as_list::<i32>();
            let o = l.value_offsets();
            let s = (0..n).map(|i| valid(i).then(|| (o[i] as usize, (o[i + 1] - o[i]) as usize)));
            (s.collect(), l.values().clone())
        }
        DataType::LargeList(_) => {
            let l = a.as_list::<i64>();
            let o = l.value_offsets();
            let s = (0..n).map(|i| valid(i).then(|| (o[i] as usize, (o[i + 1] - o[i]) as usize)));
            (s.collect(), l.values().clone())
        }
        DataType::FixedSizeList(_, _) => {
            let l = a.as_fixed_size_list();
            let len = l.value_length() as usize;
            let s = (0..n).map(|i| valid(i).then(|| (l.value_offset_at(i), len)));
            (s.collect(), l.values().clone())
        }
        DataType::ListView(_) => {
            let l = a.as_list_view::<i32>();
            let (o, z) = (l.value_offsets(), l.value_sizes());
            let s = (0..n).map(|i| valid(i).then(|| (o[i] as usize, z[i] as usize)));
            (s.collect(), l.values().clone())
        }
        DataType::LargeListView(_) => {
            let l = a.as_list_view::<i64>();
            let (o, z) = (l.value_offsets(), l.value_sizes());
            let s = (0..n).map(|i| valid(i).then(|| (o[i] as usize, z[i] as usize)));
            (s.collect(), l.values().clone())
        }
        _ => return None,
    };
    Some((spans, values))
}

fn to_list(a: &ArrayRef, item: Item) -> Result<ArrayRef, Problem> {
    let native = match item {
        Item::F32 { .. } => DataType::Float32,
        Item::F64 => DataType::Float64,
    };
    if let DataType::List(f) = a.data_type() {
        if *f.data_type() == native {
            return Ok(a.clone());
        }
    }
    let expected = match item {
        Item::F32 { .. } => {
            "list<float32> (or large/fixed-size/view lists of float32, float64, float16, \
             or uint16 tagged gvla.dtype=bfloat16)"
        }
        Item::F64 => "list<float64> (or large/fixed-size/view lists of float64, float32, float16)",
    };
    let (spans, values) = spans(a).ok_or(Problem::Type(expected))?;
    let flat = flat_values(&values, item).ok_or(Problem::Type(expected))?;
    let mut b = ListBuilder::new(Float64Builder::new()).with_field(Arc::new(Field::new(
        "item",
        DataType::Float64,
        true,
    )));
    for (row, span) in spans.iter().enumerate() {
        match span {
            Some((start, len)) => {
                let vals = flat.get(*start..start + len).ok_or_else(|| {
                    Problem::Row(row, format!("list span {start}+{len} outside its values"))
                })?;
                for v in vals {
                    b.values().append_option(*v);
                }
                b.append(true);
            }
            None => b.append(false),
        }
    }
    let list = b.finish();
    Ok(match item {
        Item::F64 => Arc::new(list),
        Item::F32 { .. } => narrow(&list),
    })
}

/// A list<float64> of embedding values as the table's list<float32>.
fn narrow(list: &arrow_array::ListArray) -> ArrayRef {
    let mut b = ListBuilder::new(Float32Builder::new()).with_field(Arc::new(Field::new(
        "item",
        DataType::Float32,
        true,
    )));
    for i in 0..list.len() {
        if list.is_null(i) {
            b.append(false);
            continue;
        }
        let v = list.value(i);
        for x in v.as_primitive::<Float64Type>().iter() {
            b.values().append_option(x.map(|x| x as f32));
        }
        b.append(true);
    }
    Arc::new(b.finish())
}

/// The flat item values as f64 (every accepted item type widens exactly), null kept.
fn flat_values(v: &ArrayRef, item: Item) -> Option<Vec<Option<f64>>> {
    Some(match (v.data_type(), item) {
        (DataType::Float64, _) => v.as_primitive::<Float64Type>().iter().collect(),
        (DataType::Float32, _) => v
            .as_primitive::<Float32Type>()
            .iter()
            .map(|x| x.map(f64::from))
            .collect(),
        (DataType::Float16, _) => v
            .as_primitive::<Float16Type>()
            .iter()
            .map(|x| x.map(|x| x.to_f64()))
            .collect(),
        (DataType::UInt16, Item::F32 { bf16: true }) => v
            .as_primitive::<UInt16Type>()
            .iter()
            .map(|x| x.map(|b| f64::from(f32::from_bits(u32::from(b) << 16))))
            .collect(),
        _ => return None,
    })
}
