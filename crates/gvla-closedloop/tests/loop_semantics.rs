//! Closed-loop semantics on real (tiny) models and scripted planners: a run is a function
//! of its seed, a plan with latency L drives the ego from L after its request (until then
//! the previous plan does), and bad settings are refused with a clear error.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::sync::Arc;

use gvla_closedloop::{
    run_closed_loop, run_expert, run_policy, ClosedLoopConfig, ClosedLoopError, ExpertReplay,
    LatencyModel, LoopConfig, PlanRequest, Planned, Planner, Policies, SceneRun, StrategyKey, Tier,
};
use gvla_core::{NoProgress, Waypoint};
use gvla_data::{Region, SimConfig};
use gvla_hybrid::HybridPolicy;
use gvla_testkit::fixture;

fn per_tier(fast_ms: f64, slow_ms: f64, scale: f64) -> LoopConfig {
    LoopConfig {
        latency: LatencyModel::PerTier { fast_ms, slow_ms },
        latency_scale: scale,
        ..LoopConfig::default()
    }
}

fn config(scenes: usize, looping: LoopConfig) -> ClosedLoopConfig {
    ClosedLoopConfig {
        sim: SimConfig::default(),
        region: Region::Us,
        scenes,
        seed: 3,
        looping,
        resamples: 50,
        curve_rates: Vec::new(),
        calib_scenes: 0,
        picture: false,
    }
}

fn policies() -> Policies {
    let f = fixture();
    let hybrid = HybridPolicy::builder(f.shared.clone(), f.governor.clone())
        .build()
        .unwrap();
    Policies {
        base: f.shared.clone(),
        hybrid: Some(Arc::new(hybrid)),
    }
}

/// The report as JSON without its wall times (the only part that is not a function of
/// the seed under a per-tier latency model).
fn without_wall_times(r: &gvla_closedloop::ClosedLoopReport) -> serde_json::Value {
    let mut v = serde_json::to_value(r).unwrap();
    for s in v["strategies"].as_array_mut().unwrap() {
        s.as_object_mut().unwrap().remove("wall_s");
    }
    v
}

#[test]
fn closed_loop_is_deterministic_per_seed_and_runs_every_strategy() {
    let p = policies();
    let cfg = config(2, per_tier(100.0, 400.0, 1.0));
    let a = run_closed_loop(&cfg, Some(&p), &NoProgress).unwrap();
    let b = run_closed_loop(&cfg, Some(&p), &NoProgress).unwrap();
    assert_eq!(without_wall_times(&a), without_wall_times(&b));
    let keys: Vec<StrategyKey> = a.strategies.iter().map(|s| s.key).collect();
    use StrategyKey::*;
    assert_eq!(
        keys,
        [Expert, ExpertReplay, BaseOnly, SlowOnly, Governor, Random]
    );
    for s in &a.strategies {
        for x in &s.scores {
            assert!((0.0..=1.0).contains(&x.mean), "{}: {x:?}", s.label);
        }
    }
    let rate = a.random_rate.unwrap();
    let gov = a.strategies.iter().find(|s| s.key == Governor).unwrap();
    assert_eq!(gov.activation, Some(rate));
    let slow = a.strategies.iter().find(|s| s.key == SlowOnly).unwrap();
    assert_eq!(slow.activation, Some(1.0));
    assert_eq!(slow.mean_latency_ms, Some(400.0));
    let md = gvla_closedloop::markdown(&a);
    assert!(md.contains("| π_b only |") && md.contains("PDMS"), "{md}");
    // Another seed, other scenes.
    let c = run_closed_loop(&ClosedLoopConfig { seed: 4, ..cfg }, Some(&p), &NoProgress).unwrap();
    assert_ne!(without_wall_times(&a), without_wall_times(&c));
}

#[test]
fn the_curve_the_latency_scaled_pick_and_the_picture_run_on_their_own_scenes() {
    let p = policies();
    let cfg = ClosedLoopConfig {
        curve_rates: vec![0.0, 1.0],
        calib_scenes: 2,
        picture: true,
        ..config(2, per_tier(100.0, 400.0, 1.0))
    };
    let r = run_closed_loop(&cfg, Some(&p), &NoProgress).unwrap();
    // Rate 0 routes nothing slow, rate 1 everything but the lowest score's ties.
    assert_eq!(r.curve.len(), 2);
    assert_eq!(r.curve[0].result.activation, Some(0.0));
    let pick = r.scaled.as_ref().unwrap();
    assert_eq!((pick.calib_first, pick.calib_scenes), (2, 2));
    // π_b only, the calibrated α and the two curve thresholds.
    assert_eq!(pick.candidates.len(), 4);
    let scaled = r
        .strategies
        .iter()
        .find(|s| s.key == StrategyKey::GovernorScaled)
        .unwrap();
    assert_eq!(scaled.per_scene.len(), 2);
    // The picture re-drives an evaluated scene with the recorded latencies: same scores.
    let pic = r.picture.as_ref().unwrap();
    assert!(pic.scene < 2 && pic.layout.is_some());
    for run in &pic.runs {
        assert!(!run.run.frames.is_empty());
        let row = r.strategies.iter().find(|s| s.key == run.key).unwrap();
        assert_eq!(row.per_scene[pic.scene], run.scores, "{:?}", run.key);
    }
    let md = gvla_closedloop::markdown(&r);
    assert!(
        md.contains("Score vs activation") && md.contains("re-picked"),
        "{md}"
    );
}

/// Decision 0: the expert's path (fast tier); decision 1: stop where you are (slow tier).
struct StopAtSecondDecision(ExpertReplay);

impl Planner for StopAtSecondDecision {
    fn plan(&self, req: &PlanRequest<'_>) -> Result<Planned, ClosedLoopError> {
        let mut p = self.0.plan(req)?;
        if req.decision == 0 {
            p.tier = Tier::Fast;
        } else {
            p.tier = Tier::Slow;
            p.start = None;
            p.waypoints = vec![Waypoint::ZERO; p.waypoints.len()];
        }
        Ok(p)
    }
}

fn stop_run(expert: &SceneRun, slow_ms: f64, scale: f64) -> SceneRun {
    let cfg = SimConfig::default();
    let planner = StopAtSecondDecision(ExpertReplay {
        log: expert.pose_log().unwrap(),
        horizons: cfg.horizons.clone(),
        relative_to_expert: false,
    });
    run_policy(
        &cfg,
        Region::Us,
        0,
        1,
        &planner,
        &per_tier(0.0, slow_ms, scale),
    )
    .unwrap()
}

#[test]
fn a_plan_takes_effect_its_latency_after_the_request() {
    let cfg = SimConfig::default();
    let expert = run_expert(&cfg, Region::Us, 0, 1, 6.0).unwrap();
    assert!(
        expert.samples[90].v > 5.0,
        "scene 0 must be moving at t = 3 s"
    );
    let a = stop_run(&expert, 500.0, 1.0);
    let b = stop_run(&expert, 500.0, 2.0);
    let (da, db) = (&a.decisions[1], &b.decisions[1]);
    assert_eq!((da.t_s, db.t_s), (3.0, 3.0));
    assert!((da.effect_s - 3.5).abs() < 1e-9 && (db.effect_s - 4.0).abs() < 1e-9);
    assert_eq!((da.latency_ms, db.latency_ms), (500.0, 1000.0));
    // Until 3.5 s both follow decision 0's plan, step for step; from the step at 3.5 s
    // the 0.5 s plan brakes while the 1 s one still drives on.
    let step = |t: f64| (t * cfg.log_hz).round() as usize;
    for n in 0..=step(3.5) {
        assert_eq!(a.samples[n], b.samples[n], "step {n}");
    }
    assert!(a.samples[step(3.5) + 1].v < b.samples[step(3.5) + 1].v);
    let brake = |r: &SceneRun, n: usize| r.samples[n + 1].v - r.samples[n].v;
    assert!(brake(&b, step(4.0)) < brake(&b, step(4.0) - 2));
    // The planner was busy: no request until the first stride time after the answer.
    assert!((a.decisions[2].t_s - 4.0).abs() < 1e-9);
    assert!((b.decisions[2].t_s - 4.0).abs() < 1e-9);
}

#[test]
fn bad_settings_are_refused_with_a_clear_error() {
    let e = run_closed_loop(&config(0, per_tier(0.0, 0.0, 1.0)), None, &NoProgress)
        .unwrap_err()
        .to_string();
    assert!(e.contains("--scenes"), "{e}");
    let e = run_closed_loop(&config(1, per_tier(0.0, 0.0, -1.0)), None, &NoProgress)
        .unwrap_err()
        .to_string();
    assert!(e.contains("latency scale"), "{e}");
    let e = run_closed_loop(&config(1, per_tier(f64::NAN, 0.0, 1.0)), None, &NoProgress)
        .unwrap_err()
        .to_string();
    assert!(e.contains("per-tier"), "{e}");
}

/// The expert's path, answered by the slow tier.
struct SlowReplay(ExpertReplay);

impl Planner for SlowReplay {
    fn plan(&self, req: &PlanRequest<'_>) -> Result<Planned, ClosedLoopError> {
        let mut p = self.0.plan(req)?;
        p.tier = Tier::Slow;
        Ok(p)
    }
}

#[test]
fn before_the_first_answer_the_controller_holds_speed_and_heading() {
    let cfg = SimConfig::default();
    let expert = run_expert(&cfg, Region::Us, 0, 1, 6.0).unwrap();
    let planner = SlowReplay(ExpertReplay {
        log: expert.pose_log().unwrap(),
        horizons: cfg.horizons.clone(),
        relative_to_expert: false,
    });
    let run = run_policy(&cfg, Region::Us, 0, 1, &planner, &per_tier(0.0, 700.0, 1.0)).unwrap();
    // The controller, not the expert, drives from the first request on.
    assert_eq!(run.takeover_s, Some(2.0));
    assert!((run.decisions[0].effect_s - 2.7).abs() < 1e-9);
    let (n0, n1) = (60, 80);
    let (a, b) = (run.samples[n0].pose, run.samples[n1].pose);
    // Held heading: a straight line from t = 2 s until the answer at 2.7 s.
    let turn = gvla_core::wrap_angle(b.theta - a.theta).abs();
    assert!(turn < 1e-3, "{turn}");
}
