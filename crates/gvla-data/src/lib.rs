//! Driving data: the built-in scenario generator, front-view rasteriser, decision and scored-decision Parquet datasets, log importer.

mod decision;
mod scored;

pub use decision::Decision;
pub use scored::{read_scored, validate_scored, write_scored, ScoredDecision, ScoredError};
