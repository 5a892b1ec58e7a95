//! The simulator and the controller are not the bottleneck: the closed-loop driver's expert
//! run is the open-loop scene, the expert's own future replayed through the tracking
//! controller reproduces the open-loop trajectory, and the expert has no at-fault collision.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use gvla_closedloop::{
    run_closed_loop, run_expert, ClosedLoopConfig, LatencyModel, LoopConfig, StrategyKey,
};
use gvla_core::NoProgress;
use gvla_data::{simulate_scene, Region, SimConfig};

/// Largest position deviation of the replay from the expert on any step of any scene, m.
const REPLAY_MAX_M: f64 = 1.0;
/// Mean deviation over scenes and steps, m.
const REPLAY_MEAN_M: f64 = 0.1;

fn config(region: Region, scenes: usize) -> ClosedLoopConfig {
    ClosedLoopConfig {
        sim: SimConfig::default(),
        region,
        scenes,
        seed: 1,
        looping: LoopConfig {
            latency: LatencyModel::PerTier {
                fast_ms: 0.0,
                slow_ms: 0.0,
            },
            ..LoopConfig::default()
        },
        resamples: 200,
        curve_rates: Vec::new(),
        calib_scenes: 0,
        picture: false,
    }
}

#[test]
fn the_driver_replays_the_open_loop_scene_exactly() {
    let cfg = SimConfig::default();
    for region in [Region::Us, Region::De] {
        for i in 0..4 {
            let open = simulate_scene(&cfg, region, i, 1).unwrap();
            let run = run_expert(&cfg, region, i, 1, 0.0).unwrap();
            let log = run.pose_log().unwrap();
            let h = &cfg.horizons;
            for d in &open.decisions {
                let origin = log.at(d.t_s).unwrap();
                for (k, u) in d.future.iter().enumerate() {
                    let p = log.at(d.t_s + (k + 1) as f64 * h.dt_s).unwrap();
                    let w = p.relative_to(&origin);
                    assert!(w.xy_dist(u) < 1e-9, "{}: future {k}: {w:?} vs {u:?}", d.id);
                }
            }
            assert_eq!(run.contacts.len(), open.collisions.len());
            assert_eq!((run.event, run.event_fired), (open.event, open.event_fired));
        }
    }
}

#[test]
fn expert_replay_reproduces_the_open_loop_trajectory() {
    for region in [Region::Us, Region::De] {
        let r = run_closed_loop(&config(region, 24), None, &NoProgress).unwrap();
        let c = r.replay;
        eprintln!("{region:?}: replay {c:?}");
        assert!(c.max_deviation_m <= REPLAY_MAX_M, "{c:?}");
        assert!(c.mean_deviation_m <= REPLAY_MEAN_M, "{c:?}");
        let replay = r
            .strategies
            .iter()
            .find(|s| s.key == StrategyKey::ExpertReplay)
            .unwrap();
        // One decision per stride from t = 2 s to the end of the 20 s scene.
        assert_eq!(replay.decisions, 24 * 18);
    }
}

#[test]
fn the_expert_scores_nc_at_least_0_99() {
    let r = run_closed_loop(&config(Region::De, 100), None, &NoProgress).unwrap();
    for s in &r.strategies {
        eprintln!(
            "{}: {:?} at fault {}",
            s.label,
            s.scores.iter().map(|x| x.mean).collect::<Vec<_>>(),
            s.at_fault_collisions
        );
    }
    let expert = &r.strategies[0];
    assert_eq!(expert.key, StrategyKey::Expert);
    assert!(expert.scores[0].mean >= 0.99, "{:?}", expert.scores[0]);
    let replay = &r.strategies[1];
    assert!(replay.scores[0].mean >= 0.99, "{:?}", replay.scores[0]);
}
