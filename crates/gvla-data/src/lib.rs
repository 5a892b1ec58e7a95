//! Driving data: the built-in scenario generator, front-view rasteriser, decision and scored-decision Parquet datasets, log importer.

mod atomic;
mod canvas;
mod dataset;
mod decision;
mod error;
mod import;
mod lerobot;
mod meta;
mod scored;
mod show;
mod sim;
mod split;
mod stats;
mod synthetic;
mod table;

pub use atomic::{remove_stale_temps, remove_stale_temps_below, write_atomic, write_atomic_with};
pub use dataset::{load_decisions, write_dataset, Dataset};
pub use decision::{decode_image, decode_image_within, encode_png, Decision};
pub use error::DataError;
pub use import::{import_logs, ImportConfig, MAX_FRAME_BYTES, MAX_TABLE_BYTES};
pub use lerobot::{
    export_lerobot, import_lerobot, read_lerobot, Feature as LeRobotFeature, Info as LeRobotInfo,
    LEROBOT_VERSION,
};
pub use meta::{DatasetMeta, ImportInfo, Region, DECISIONS_FILE, META_FILE, SCHEMA_VERSION};
pub use scored::{
    fast_parse_rate, for_each_scored_batch, read_scored, read_scored_columns, read_scored_meta,
    read_scored_shard, scored_table_files, slow_parse_rate, validate_scored, write_scored,
    write_scored_chunks, write_scored_shard, write_scored_with_meta, ScoredColumns, ScoredDecision,
    ScoredError, ScoredMeta, BF16_DTYPE_KEY, DATASET_FINGERPRINT_KEY, PART_KEY,
    POLICY_FINGERPRINT_KEY, SCORED_SCHEMA_VERSION, SCORE_OPTIONS_KEY, SLOW_POLICY_FINGERPRINT_KEY,
};
pub use show::{fact_lines, show_decisions};
pub use sim::{
    audit, audit_on_threads, scene_seed, simulate_range_to_dir, simulate_scene,
    simulate_scene_range, simulate_scenes, simulate_to_dir, Agent, AuditReport, Contact,
    ContactKind, EgoCommand, EgoState, EventMix, MarkingStyle, RasterConfig, RegionProfile,
    RoadBox, RoadLayout, RoadProfile, SceneDriver, SceneOutput, SimConfig, TopDown,
};
pub use split::{is_val_scene, scene_fold, split_by_scene, ScenePart, PART_SEED};
pub use stats::{dataset_stats, DatasetStats, Share, Summary};
pub use synthetic::synthetic_decisions;
pub use table::in_guarded_decode;
