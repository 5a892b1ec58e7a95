//! Reading a scored-decisions table (the contract is in the parent module's docs).

use std::path::Path;

use arrow_array::cast::AsArray;
use arrow_array::types::{Float32Type, Float64Type};
use arrow_array::{Array, ArrayRef, RecordBatch};
use arrow_schema::DataType;
use gvla_core::Waypoint;

use super::convert::normalize;
use super::stream::ScoredColumns;
use super::{ScoredDecision, ScoredError, FORMAT, REQUIRED};
use crate::table::unflatten_waypoints;
use crate::DataError;

/// Reads a file of [`super::write_scored_shard`]: the table's columns and types, without
/// the row contract (partial rows of a resumable scoring run).
pub fn read_scored_shard(path: &Path) -> Result<Vec<ScoredDecision>, DataError> {
    let mut rows = Vec::new();
    scan_file(path, ScoredColumns::All, &mut |_, batch| {
        rows.extend(batch);
        Ok::<(), DataError>(())
    })?;
    Ok(rows)
}

/// The rows of one file, record batch by record batch, converted to the table's types
/// with only `columns` decoded, without the row contract: `each(row0, rows)` gets the
/// rows from file row `row0` on. The one place a scored file's columns are parsed.
pub(super) fn scan_file<E: From<DataError>>(
    path: &Path,
    columns: ScoredColumns,
    each: &mut dyn FnMut(usize, Vec<ScoredDecision>) -> Result<(), E>,
) -> Result<(), E> {
    let (schema, batches) = FORMAT.open_projected(path, &|c| columns.decodes(c))?;
    for column in REQUIRED {
        if schema.field_with_name(column).is_err() {
            let e = ScoredError::MissingColumn {
                path: path.to_path_buf(),
                column,
            };
            return Err(DataError::from(e).into());
        }
    }
    let mut row0 = 0;
    for batch in batches {
        let batch = normalize(path, &batch?, row0)?;
        let cols = Columns::parse(path, &batch, columns).map_err(DataError::from)?;
        let mut rows = Vec::with_capacity(batch.num_rows());
        cols.append_rows(path, row0, &mut rows)
            .map_err(DataError::from)?;
        let n = rows.len();
        each(row0, rows)?;
        row0 += n;
    }
    Ok(())
}

type StrCol<'a> = &'a arrow_array::StringArray;
type F64Col<'a> = &'a arrow_array::Float64Array;
type ListCol<'a> = &'a arrow_array::ListArray;
type BoolCol<'a> = &'a arrow_array::BooleanArray;

/// The typed columns of one record batch.
struct Columns<'a> {
    decision_id: StrCol<'a>,
    scene_id: StrCol<'a>,
    region: StrCol<'a>,
    base_ade: F64Col<'a>,
    slow_ade: F64Col<'a>,
    base_latency_ms: F64Col<'a>,
    slow_latency_ms: F64Col<'a>,
    /// `None` where the pass does not decode it ([`ScoredColumns::NoEmbedding`]).
    embedding: Option<ListCol<'a>>,
    scene_embedding: Option<ListCol<'a>>,
    base_prefill_ms: Option<F64Col<'a>>,
    base_waypoints: Option<ListCol<'a>>,
    slow_waypoints: Option<ListCol<'a>>,
    reasoning: Option<StrCol<'a>>,
    event: Option<StrCol<'a>>,
    slow_parsed: Option<BoolCol<'a>>,
    base_parsed: Option<BoolCol<'a>>,
    latent: Latent<'a>,
}

/// The latent tier's optional columns (issue 11); absent in older tables.
struct Latent<'a> {
    ade: Option<F64Col<'a>>,
    latency_ms: Option<F64Col<'a>>,
    waypoints: Option<ListCol<'a>>,
    reasoning: Option<StrCol<'a>>,
    parsed: Option<BoolCol<'a>>,
}

fn wrong(path: &Path, column: &'static str, a: &dyn Array, expected: &'static str) -> ScoredError {
    ScoredError::WrongType {
        path: path.to_path_buf(),
        column,
        found: a.data_type().to_string(),
        expected,
    }
}

fn get<'a>(
    path: &Path,
    b: &'a RecordBatch,
    column: &'static str,
) -> Result<&'a ArrayRef, ScoredError> {
    b.column_by_name(column).ok_or(ScoredError::MissingColumn {
        path: path.to_path_buf(),
        column,
    })
}

fn str_of<'a>(
    path: &Path,
    a: &'a ArrayRef,
    column: &'static str,
) -> Result<StrCol<'a>, ScoredError> {
    a.as_string_opt::<i32>()
        .ok_or_else(|| wrong(path, column, a, "utf8"))
}

fn f64_of<'a>(
    path: &Path,
    a: &'a ArrayRef,
    column: &'static str,
) -> Result<F64Col<'a>, ScoredError> {
    a.as_primitive_opt::<Float64Type>()
        .ok_or_else(|| wrong(path, column, a, "float64"))
}

fn bool_of<'a>(
    path: &Path,
    a: &'a ArrayRef,
    column: &'static str,
) -> Result<BoolCol<'a>, ScoredError> {
    a.as_boolean_opt()
        .ok_or_else(|| wrong(path, column, a, "bool"))
}

fn list_of<'a>(
    path: &Path,
    a: &'a ArrayRef,
    column: &'static str,
    item: &DataType,
    expected: &'static str,
) -> Result<ListCol<'a>, ScoredError> {
    match a.as_list_opt::<i32>() {
        Some(l) if l.value_type() == *item => Ok(l),
        _ => Err(wrong(path, column, a, expected)),
    }
}

impl<'a> Columns<'a> {
    fn parse(path: &Path, b: &'a RecordBatch, columns: ScoredColumns) -> Result<Self, ScoredError> {
        let s = |c| get(path, b, c).and_then(|a| str_of(path, a, c));
        let f = |c| get(path, b, c).and_then(|a| f64_of(path, a, c));
        let l32 = |c| {
            get(path, b, c).and_then(|a| list_of(path, a, c, &DataType::Float32, "list<float32>"))
        };
        let l64 = |c| {
            get(path, b, c).and_then(|a| list_of(path, a, c, &DataType::Float64, "list<float64>"))
        };
        let opt = |c: &str| b.column_by_name(c).is_some();
        Ok(Self {
            decision_id: s("decision_id")?,
            scene_id: s("scene_id")?,
            region: s("region")?,
            base_ade: f("base_ade")?,
            slow_ade: f("slow_ade")?,
            base_latency_ms: f("base_latency_ms")?,
            slow_latency_ms: f("slow_latency_ms")?,
            embedding: (columns == ScoredColumns::All)
                .then(|| l32("embedding"))
                .transpose()?,
            scene_embedding: opt("scene_embedding")
                .then(|| l32("scene_embedding"))
                .transpose()?,
            base_prefill_ms: opt("base_prefill_ms")
                .then(|| f("base_prefill_ms"))
                .transpose()?,
            base_waypoints: opt("base_waypoints")
                .then(|| l64("base_waypoints"))
                .transpose()?,
            slow_waypoints: opt("slow_waypoints")
                .then(|| l64("slow_waypoints"))
                .transpose()?,
            reasoning: opt("reasoning").then(|| s("reasoning")).transpose()?,
            event: opt("event").then(|| s("event")).transpose()?,
            slow_parsed: opt("slow_parsed")
                .then(|| get(path, b, "slow_parsed").and_then(|a| bool_of(path, a, "slow_parsed")))
                .transpose()?,
            base_parsed: opt("base_parsed")
                .then(|| get(path, b, "base_parsed").and_then(|a| bool_of(path, a, "base_parsed")))
                .transpose()?,
            latent: Latent::parse(path, b)?,
        })
    }

    fn append_rows(
        &self,
        path: &Path,
        offset: usize,
        out: &mut Vec<ScoredDecision>,
    ) -> Result<(), ScoredError> {
        for i in 0..self.decision_id.len() {
            let row = offset + i;
            let null = |column| ScoredError::Null {
                path: path.to_path_buf(),
                column,
                row,
            };
            let req_s = |a: StrCol, c| {
                (!a.is_null(i))
                    .then(|| a.value(i).to_string())
                    .ok_or(null(c))
            };
            let req_f = |a: F64Col, c| (!a.is_null(i)).then(|| a.value(i)).ok_or(null(c));
            let opt_f = |a: F64Col| (!a.is_null(i)).then(|| a.value(i));
            let decision_id = req_s(self.decision_id, "decision_id")?;
            let embedding = match self.embedding {
                Some(l) => f32_list(l, i).ok_or(null("embedding"))?,
                None => Vec::new(),
            };
            out.push(ScoredDecision {
                scene_id: req_s(self.scene_id, "scene_id")?,
                region: req_s(self.region, "region")?,
                base_ade: req_f(self.base_ade, "base_ade")?,
                slow_ade: opt_f(self.slow_ade),
                base_latency_ms: req_f(self.base_latency_ms, "base_latency_ms")?,
                slow_latency_ms: opt_f(self.slow_latency_ms),
                embedding,
                scene_embedding: self.scene_embedding.and_then(|l| f32_list(l, i)),
                base_prefill_ms: self.base_prefill_ms.and_then(opt_f),
                base_waypoints: opt_waypoints(
                    path,
                    row,
                    &decision_id,
                    "base_waypoints",
                    self.base_waypoints,
                    i,
                )?,
                slow_waypoints: opt_waypoints(
                    path,
                    row,
                    &decision_id,
                    "slow_waypoints",
                    self.slow_waypoints,
                    i,
                )?,
                reasoning: self
                    .reasoning
                    .and_then(|a| (!a.is_null(i)).then(|| a.value(i).to_string())),
                event: self
                    .event
                    .and_then(|a| (!a.is_null(i)).then(|| a.value(i).to_string())),
                slow_parsed: self
                    .slow_parsed
                    .and_then(|a| (!a.is_null(i)).then(|| a.value(i))),
                base_parsed: self
                    .base_parsed
                    .and_then(|a| (!a.is_null(i)).then(|| a.value(i))),
                ..ScoredDecision::default()
            });
            if let Some(r) = out.last_mut() {
                r.decision_id = decision_id;
                self.latent.fill(path, row, i, r)?;
            }
        }
        Ok(())
    }
}

impl<'a> Latent<'a> {
    fn parse(path: &Path, b: &'a RecordBatch) -> Result<Self, ScoredError> {
        let has = |c: &str| b.column_by_name(c).is_some();
        let f = |c| get(path, b, c).and_then(|a| f64_of(path, a, c));
        Ok(Self {
            ade: has("latent_ade").then(|| f("latent_ade")).transpose()?,
            latency_ms: has("latent_latency_ms")
                .then(|| f("latent_latency_ms"))
                .transpose()?,
            waypoints: has("latent_waypoints")
                .then(|| {
                    get(path, b, "latent_waypoints").and_then(|a| {
                        list_of(
                            path,
                            a,
                            "latent_waypoints",
                            &DataType::Float64,
                            "list<float64>",
                        )
                    })
                })
                .transpose()?,
            reasoning: has("latent_reasoning")
                .then(|| {
                    get(path, b, "latent_reasoning")
                        .and_then(|a| str_of(path, a, "latent_reasoning"))
                })
                .transpose()?,
            parsed: has("latent_parsed")
                .then(|| {
                    get(path, b, "latent_parsed").and_then(|a| bool_of(path, a, "latent_parsed"))
                })
                .transpose()?,
        })
    }

    /// Sets row `i`'s latent fields (file row `row`) on `r`, whose id is already set.
    fn fill(
        &self,
        path: &Path,
        row: usize,
        i: usize,
        r: &mut ScoredDecision,
    ) -> Result<(), ScoredError> {
        let opt_f = |a: Option<F64Col>| a.and_then(|a| (!a.is_null(i)).then(|| a.value(i)));
        r.latent_ade = opt_f(self.ade);
        r.latent_latency_ms = opt_f(self.latency_ms);
        r.latent_reasoning = self
            .reasoning
            .and_then(|a| (!a.is_null(i)).then(|| a.value(i).to_string()));
        r.latent_parsed = self
            .parsed
            .and_then(|a| (!a.is_null(i)).then(|| a.value(i)));
        r.latent_waypoints = opt_waypoints(
            path,
            row,
            &r.decision_id,
            "latent_waypoints",
            self.waypoints,
            i,
        )?;
        Ok(())
    }
}

fn f32_list(l: ListCol, i: usize) -> Option<Vec<f32>> {
    if l.is_null(i) {
        return None;
    }
    let v = l.value(i);
    // The type was checked in `list_of`; a null element maps to NaN and fails validation.
    let p = v.as_primitive::<Float32Type>();
    Some(
        (0..p.len())
            .map(|j| if p.is_null(j) { f32::NAN } else { p.value(j) })
            .collect(),
    )
}

fn opt_waypoints(
    path: &Path,
    row: usize,
    decision_id: &str,
    column: &'static str,
    l: Option<ListCol>,
    i: usize,
) -> Result<Option<Vec<Waypoint>>, ScoredError> {
    let Some(l) = l else { return Ok(None) };
    if l.is_null(i) {
        return Ok(None);
    }
    unflatten_waypoints(&l.value(i), None)
        .map(Some)
        .map_err(|problem| ScoredError::BadValue {
            path: path.to_path_buf(),
            column,
            row,
            decision_id: decision_id.to_string(),
            problem,
        })
}
