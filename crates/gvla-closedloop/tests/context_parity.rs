//! The policy sees the same input in closed loop as in open loop: at the first decision
//! (t = 2 s, before any plan has driven the ego) the closed-loop context — ego history in
//! the body frame of x_t and the rendered front view — equals the one `Decision::context`
//! builds from the logged open-loop decision of the same scene, field by field and pixel
//! by pixel, so a policy's closed-loop drift is not a frame, sign or unit mismatch.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::sync::Mutex;

use gvla_closedloop::{
    run_policy, ClosedLoopError, LatencyModel, LoopConfig, PlanRequest, Planned, Planner, Tier,
};
use gvla_core::{Context, Waypoint};
use gvla_data::{simulate_scene, Region, SimConfig};

/// Records every context it is asked to plan for and answers a straight,
/// constant-speed plan.
struct Recorder(Mutex<Vec<(f64, Context)>>);

impl Planner for Recorder {
    fn plan(&self, req: &PlanRequest<'_>) -> Result<Planned, ClosedLoopError> {
        self.0.lock().unwrap().push((req.t_s, req.context.clone()));
        let v = -req.context.history()[1].dx / 0.25;
        Ok(Planned {
            waypoints: (1..=24)
                .map(|k| Waypoint::new(v * 0.25 * k as f64, 0.0, 0.0))
                .collect(),
            tier: Tier::Fast,
            measured_ms: 0.0,
            score: None,
            start: None,
        })
    }
}

#[test]
fn the_closed_loop_context_at_the_first_decision_is_the_open_loop_one() {
    let cfg = SimConfig::default();
    let lc = LoopConfig {
        latency: LatencyModel::PerTier {
            fast_ms: 0.0,
            slow_ms: 0.0,
        },
        ..LoopConfig::default()
    };
    let mut curved = 0;
    for (region, scene) in [(Region::Us, 0), (Region::De, 1)] {
        let open = simulate_scene(&cfg, region, scene, 1).unwrap();
        let d0 = &open.decisions[0];
        let want = d0.context(&cfg.horizons).unwrap();
        let rec = Recorder(Mutex::new(Vec::new()));
        run_policy(&cfg, region, scene, 1, &rec, &lc).unwrap();
        let got = rec.0.lock().unwrap();
        let (t, ctx) = &got[0];
        assert!((t - d0.t_s).abs() < 1e-9, "{t} vs {}", d0.t_s);
        assert_eq!(ctx.history().len(), want.history().len());
        for (k, (a, b)) in ctx.history().iter().zip(want.history()).enumerate() {
            for (name, x, y) in [
                ("dx", a.dx, b.dx),
                ("dy", a.dy, b.dy),
                ("dtheta", a.dtheta, b.dtheta),
            ] {
                assert!(
                    (x - y).abs() < 1e-9,
                    "{}: history {k}.{name}: {x} vs {y}",
                    d0.id
                );
            }
        }
        // The history is not trivially zero (the comparison could not fail otherwise).
        assert!(want.history()[8].dx < -1.0, "{:?}", want.history());
        curved += usize::from(want.history()[8].dy.abs() > 1e-6);
        assert_eq!(ctx.image().dimensions(), want.image().dimensions());
        let differing = ctx
            .image()
            .pixels()
            .zip(want.image().pixels())
            .filter(|(a, b)| a != b)
            .count();
        assert_eq!(differing, 0, "{}: {differing} pixels differ", d0.id);
        // Later decisions see the ego's own (straight) driving: a different history.
        assert!(got.len() > 1);
    }
    assert!(curved > 0, "no scene has a lateral history component");
}
