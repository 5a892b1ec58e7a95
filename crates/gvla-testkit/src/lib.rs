//! Test fixture shared by the hybrid and server integration tests: real (tiny) models
//! trained in seconds, no mocks. Synthetic decisions where the lead's braking is visible
//! only in the image; a base micro VLA and a reasoner post-trained from it
//! (`gvla_policy::train_base` / `train_reasoner`, "tiny" presets); and a governor trained
//! with `gvla_governor::train_governor` on the reasoner's own embeddings and ADEs,
//! calibrated to route about half of the decisions slow so both routes are exercised.
//! [`latent_student`] adds a latent student π_z distilled from that reasoner ("tiny"
//! preset), built on first use only, for the tests of the latent tier.
//!
//! Dev-only (`publish = false`): a dev-dependency of the crates whose tests use it.

use std::path::PathBuf;
use std::sync::{Arc, OnceLock};

use gvla_core::{ade, Context, Horizons, NoProgress};
use gvla_data::{Decision, ScoredDecision};
use gvla_governor::{train_governor, CalibrationTarget, Governor, GovernorConfig, GovernorError};
use gvla_policy::{
    decision_context, train_base, train_latent, train_reasoner, DecodeOptions, LatentTrainConfig,
    LatentTrainReport, LatentVla, MicroVla, Mode, Policy, PolicyError, ReasonerConfig,
    TemplateLabeller, TrainConfig,
};

/// Why the fixture could not be built.
#[derive(Debug, thiserror::Error)]
pub enum FixtureError {
    #[error("policy: {0}")]
    Policy(#[from] PolicyError),
    #[error("governor: {0}")]
    Governor(#[from] GovernorError),
    #[error("data: {0}")]
    Data(#[from] gvla_data::DataError),
    #[error("io: {0}")]
    Io(#[from] std::io::Error),
    #[error("decision {0}: no ADE (plan and future differ in length)")]
    Ade(String),
}

/// The models and data every test of a binary shares.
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

/// Decisions of 10 per scene: constant speed, or hard braking shown by a red block
/// (`gvla_data::synthetic_decisions`, the one home of this set).
pub fn synthetic(n: usize, seed: u64, side: u32) -> Result<Vec<Decision>, FixtureError> {
    Ok(gvla_data::synthetic_decisions(n, seed, side)?)
}

/// The fast plans of `policy` as scored decisions (no slow columns).
fn scored_rows(
    policy: &MicroVla,
    decisions: &[Decision],
    ctxs: &[Context],
) -> Result<Vec<ScoredDecision>, FixtureError> {
    let opts = DecodeOptions::default();
    decisions
        .iter()
        .zip(ctxs)
        .map(|(d, ctx)| {
            let plan = policy.plan(ctx, Mode::Fast, &opts)?;
            let base_ade =
                ade(&plan.waypoints, &d.future).ok_or_else(|| FixtureError::Ade(d.id.clone()))?;
            Ok(ScoredDecision {
                decision_id: d.id.clone(),
                scene_id: d.scene_id.clone(),
                region: d.region.clone(),
                base_ade,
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
                ..ScoredDecision::default()
            })
        })
        .collect()
}

/// A small governor on `rows`, its α moved to route half of them.
fn governor(rows: &[ScoredDecision]) -> Result<Governor, FixtureError> {
    let cfg = GovernorConfig {
        hidden: 16,
        epochs: 8,
        batch_size: 32,
        patience: 8,
        ..GovernorConfig::default()
    };
    let (mut governor, _) = train_governor(rows, &cfg, &NoProgress)?;
    let cal = governor.calibrate(rows, CalibrationTarget::Rate(0.5), "fixture")?;
    governor.set_calibration(cal);
    Ok(governor)
}

/// Trains every model of the fixture (a few seconds).
pub fn build() -> Result<Fixture, FixtureError> {
    let dir = tempfile::tempdir()?;
    let data = synthetic(240, 7, 16)?;
    let (train, val) = data.split_at(200);
    let base_dir = dir.path().join("base");
    let reasoner_dir = dir.path().join("reasoner");
    let horizons = Horizons::default();
    train_base(
        &TrainConfig::tiny(),
        &horizons,
        train,
        val,
        &base_dir,
        &NoProgress,
    )?;
    train_reasoner(
        &ReasonerConfig::tiny(),
        &base_dir,
        train,
        None,
        val,
        &TemplateLabeller,
        &reasoner_dir,
        &NoProgress,
    )?;
    let shared = Arc::new(MicroVla::load(&reasoner_dir)?);
    let base = Arc::new(MicroVla::load(&base_dir)?);
    let horizons = Horizons::default();
    let contexts = data
        .iter()
        .map(|d| decision_context(d, &horizons))
        .collect::<Result<Vec<Context>, _>>()?;
    let rows = scored_rows(&shared, &data, &contexts)?;
    Ok(Fixture {
        governor: Arc::new(governor(&rows)?),
        _dir: dir,
        base_dir,
        reasoner_dir,
        shared,
        base,
        decisions: data,
        contexts,
    })
}

/// Built once per test binary; a failure to build it fails every test that asks.
pub fn fixture() -> &'static Fixture {
    static F: OnceLock<Result<Fixture, String>> = OnceLock::new();
    match F.get_or_init(|| build().map_err(|e| e.to_string())) {
        Ok(f) => f,
        Err(e) => panic!("the test fixture could not be built: {e}"),
    }
}

/// A latent student π_z distilled from the fixture's reasoner (`gvla_policy::train_latent`,
/// "tiny" preset, on the fixture's training decisions).
pub struct LatentFixture {
    /// Keeps the checkpoint directory alive for the test binary.
    pub _dir: tempfile::TempDir,
    pub dir: PathBuf,
    pub student: Arc<LatentVla>,
}

/// Distils a latent student from the fixture's reasoner into `out` (training decisions
/// 0..200, validation the rest).
pub fn train_student(
    cfg: &LatentTrainConfig,
    out: &std::path::Path,
) -> Result<LatentTrainReport, FixtureError> {
    let f = fixture();
    let (train, val) = f.decisions.split_at(200);
    let rep = train_latent(
        cfg,
        &f.reasoner_dir,
        train,
        val,
        &TemplateLabeller,
        out,
        &NoProgress,
    )?;
    Ok(rep)
}

fn build_latent() -> Result<LatentFixture, FixtureError> {
    let dir = tempfile::tempdir()?;
    let out = dir.path().join("latent");
    train_student(&LatentTrainConfig::tiny(), &out)?;
    Ok(LatentFixture {
        student: Arc::new(LatentVla::load(&out)?),
        _dir: dir,
        dir: out,
    })
}

/// The latent student, built once per test binary on first use (after [`fixture`]).
pub fn latent_student() -> &'static LatentFixture {
    static L: OnceLock<Result<LatentFixture, String>> = OnceLock::new();
    match L.get_or_init(|| build_latent().map_err(|e| e.to_string())) {
        Ok(l) => l,
        Err(e) => panic!("the latent test fixture could not be built: {e}"),
    }
}
