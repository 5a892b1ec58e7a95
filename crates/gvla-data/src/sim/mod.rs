//! The built-in driving scenario generator (regions `us` and `de`).

mod agents;
mod config;
mod drive;
mod events;
mod facts;
mod mobil;
mod render;
mod road;
mod run;
mod scene;
mod setup;
mod shift;
mod topdown;
mod world;

pub use config::{EventMix, MarkingStyle, RasterConfig, RegionProfile, RoadProfile, SimConfig};
pub use drive::{Contact, ContactKind, EgoCommand, EgoState, SceneDriver};
pub use run::{
    audit, audit_on_threads, simulate_range_to_dir, simulate_scene_range, simulate_scenes,
    simulate_to_dir, AuditReport,
};
pub use scene::{scene_seed, simulate_scene, SceneOutput};
pub use topdown::{Agent, RoadBox, RoadLayout, TopDown};
