//! Test fixture shared by the hybrid and server integration tests: real (tiny) models
//! trained in seconds, no mocks. Synthetic decisions where the lead's braking is visible
//! only in the image; a base micro VLA and a reasoner post-trained from it
//! (`gvla_policy::train_base` / `train_reasoner`, "tiny" presets); and a governor trained
//! with `gvla_governor::train_governor` on the reasoner's own embeddings and ADEs,
//! calibrated to route about half of the decisions slow so both routes are exercised.

// Test-only helpers: a failed fixture step should abort the test loudly.
#![allow(dead_code, clippy::unwrap_used, clippy::expect_used)]

use gvla_core::{ade, Context, EventKind, Horizons, LeadFact, Maneuver, SceneFacts, Waypoint};
use gvla_data::{Decision, ScoredDecision};
use gvla_governor::{train_governor, CalibrationTarget, Governor, GovernorConfig};
use gvla_policy::{
    decision_context, train_base, train_reasoner, DecodeOptions, MicroVla, Mode, Policy,
    ReasonerConfig, TemplateLabeller, TrainConfig,
};
use image::{Rgb, RgbImage};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::path::PathBuf;
use std::sync::{Arc, OnceLock};

pub struct Fixture {
    /// Keeps the checkpoint directories alive for the test binary.
    pub _dir: tempfile::TempDir,
    pub base_dir: PathBuf,
    pub reasoner_dir: PathBuf,
    /// The post-trained checkpoint: answers l_b and l_s on shared weights.
    pub shared: Arc<MicroVla>,
    /// The base checkpoint alone (fast only).
    pub base: Arc<MicroVla>,
    pub governor: Arc<Governor>,
    pub decisions: Vec<Decision>,
    pub contexts: Vec<Context>,
}

pub fn png(img: &RgbImage) -> Vec<u8> {
    let mut buf = std::io::Cursor::new(Vec::new());
    img.write_to(&mut buf, image::ImageFormat::Png).unwrap();
    buf.into_inner()
}

/// Decisions of 10 per scene: constant speed, or hard braking shown by a red block.
pub fn synthetic(n: usize, seed: u64, side: u32) -> Vec<Decision> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let dt = 0.25;
    (0..n)
        .map(|i| {
            let v0: f64 = rng.random_range(6.0..16.0);
            let brake = rng.random_bool(0.4);
            let a = if brake { -3.0 } else { 0.0 };
            let mut img = RgbImage::from_pixel(side, side, Rgb([90, 90, 90]));
            let c = if brake {
                Rgb([250, 20, 20])
            } else {
                Rgb([20, 20, 120])
            };
            for y in side / 4..side / 2 {
                for x in side / 4..3 * side / 4 {
                    img.put_pixel(x, y, c);
                }
            }
            let history = (0..9)
                .map(|k| Waypoint::new(-v0 * dt * k as f64, 0.0, 0.0))
                .collect();
            let tstop = if a < 0.0 { v0 / -a } else { f64::INFINITY };
            let future = (1..=24)
                .map(|k| {
                    let te = (k as f64 * dt).min(tstop);
                    Waypoint::new(v0 * te + 0.5 * a * te * te, 0.0, 0.0)
                })
                .collect();
            Decision {
                id: format!("syn-{i:05}"),
                scene_id: format!("syn-{:04}", i / 10),
                region: "us".into(),
                t_s: (i % 10) as f64,
                history,
                future,
                image_png: png(&img),
                facts: SceneFacts {
                    ego_speed_mps: v0,
                    speed_limit_mps: 20.0,
                    lane_count: 2,
                    lead: Some(LeadFact {
                        gap_m: 20.0,
                        speed_mps: v0,
                        braking: brake,
                        emergency: brake,
                    }),
                    event: if brake {
                        EventKind::LeadEmergencyBrake
                    } else {
                        EventKind::None
                    },
                    maneuver: if brake {
                        Maneuver::SlowDown
                    } else {
                        Maneuver::KeepLane
                    },
                    ..SceneFacts::default()
                },
            }
        })
        .collect()
}

fn scored_rows(policy: &MicroVla, decisions: &[Decision], ctxs: &[Context]) -> Vec<ScoredDecision> {
    let opts = DecodeOptions::default();
    decisions
        .iter()
        .zip(ctxs)
        .map(|(d, ctx)| {
            let plan = policy.plan(ctx, Mode::Fast, &opts).unwrap();
            ScoredDecision {
                decision_id: d.id.clone(),
                scene_id: d.scene_id.clone(),
                region: d.region.clone(),
                base_ade: ade(&plan.waypoints, &d.future).unwrap(),
                slow_ade: None,
                base_latency_ms: plan.timings.total_ms,
                slow_latency_ms: None,
                embedding: plan.embedding,
                scene_embedding: None,
                base_prefill_ms: Some(plan.timings.prefill_ms),
                base_waypoints: Some(plan.waypoints),
                slow_waypoints: None,
                reasoning: None,
                event: None,
                slow_parsed: None,
            }
        })
        .collect()
}

fn build() -> Fixture {
    let dir = tempfile::tempdir().unwrap();
    let data = synthetic(240, 7, 16);
    let (train, val) = data.split_at(200);
    let base_dir = dir.path().join("base");
    let reasoner_dir = dir.path().join("reasoner");
    train_base(&TrainConfig::tiny(), train, val, &base_dir, false).unwrap();
    train_reasoner(
        &ReasonerConfig::tiny(),
        &base_dir,
        train,
        None,
        val,
        &TemplateLabeller,
        &reasoner_dir,
        false,
    )
    .unwrap();
    let shared = Arc::new(MicroVla::load(&reasoner_dir).unwrap());
    let base = Arc::new(MicroVla::load(&base_dir).unwrap());
    let horizons = Horizons::default();
    let contexts: Vec<Context> = data
        .iter()
        .map(|d| decision_context(d, &horizons).unwrap())
        .collect();
    let rows = scored_rows(&shared, &data, &contexts);
    let cfg = GovernorConfig {
        hidden: 16,
        epochs: 8,
        batch_size: 32,
        patience: 8,
        ..GovernorConfig::default()
    };
    let (mut governor, _) = train_governor(&rows, &cfg, false).unwrap();
    let cal = governor
        .calibrate(&rows, CalibrationTarget::Rate(0.5), "fixture")
        .unwrap();
    governor.set_calibration(cal);
    Fixture {
        _dir: dir,
        base_dir,
        reasoner_dir,
        shared,
        base,
        governor: Arc::new(governor),
        decisions: data,
        contexts,
    }
}

/// Built once per test binary (a few seconds).
pub fn fixture() -> &'static Fixture {
    static F: OnceLock<Fixture> = OnceLock::new();
    F.get_or_init(build)
}
