//! The hybrid runtime on real (tiny, quickly trained) models: routing follows eq. 8, the
//! KV-reuse slow path answers exactly what a fresh slow call answers, and the fast plan
//! is the anytime fallback — of the latent tier too (mode `latent`, three-tier `auto`).

#![allow(clippy::unwrap_used, clippy::expect_used)] // helpers outside #[test] fns

use gvla_governor::{
    Calibration, GovernorError, Mahalanobis, Router, RouterInput, RouterKind, Tier, TierThresholds,
};
use gvla_hybrid::{
    FallbackReason, FastPlanPolicy, HybridConfig, HybridError, HybridPolicy, RouteMode, SlowPath,
};
use gvla_policy::{ConstantVelocity, DecodeOptions, Mode, Policy, PolicyError};
use gvla_testkit::{fixture, latent_student};
use std::path::Path;
use std::sync::Arc;
use std::time::{Duration, Instant};

fn shared(config: HybridConfig) -> HybridPolicy {
    let f = fixture();
    HybridPolicy::builder(f.shared.clone(), f.governor.clone())
        .config(config)
        .build()
        .unwrap()
}

fn fast_plan_policy(p: FastPlanPolicy) -> HybridConfig {
    HybridConfig {
        fast_plan: p,
        ..HybridConfig::default()
    }
}

#[test]
fn fast_route_equals_a_direct_fast_call() {
    let f = fixture();
    let h = shared(HybridConfig::default());
    for ctx in &f.contexts[..6] {
        let out = h.plan(ctx, RouteMode::Fast, None).unwrap();
        let direct = f
            .shared
            .plan(ctx, Mode::Fast, &DecodeOptions::default())
            .unwrap();
        assert_eq!(out.waypoints, direct.waypoints);
        assert_eq!(out.waypoints.len(), 24);
        assert_eq!((out.route, out.mode_used), (Mode::Fast, Mode::Fast));
        assert_eq!(out.score, f.governor.score(&direct.embedding).unwrap());
        assert!(out.timings.decode_fast_ms.is_some() && out.timings.decode_slow_ms.is_none());
        assert!(out.timings.total_ms >= out.timings.prefill_ms + out.timings.governor_ms);
        assert!(out.reasoning.is_none() && out.fallback.is_none() && out.slow_path.is_none());
    }
}

#[test]
fn kv_reuse_slow_equals_a_fresh_slow_call() {
    let f = fixture();
    for policy in [FastPlanPolicy::Lazy, FastPlanPolicy::Eager] {
        let h = shared(fast_plan_policy(policy));
        assert_eq!(h.slow_path(), SlowPath::SharedKv);
        let mut slow_ok = 0;
        for ctx in &f.contexts[..8] {
            let out = h.plan(ctx, RouteMode::Slow, None).unwrap();
            assert_eq!(out.route, Mode::Slow);
            assert_eq!(
                out.decode_fast_ran(),
                policy == FastPlanPolicy::Eager || out.fallback.is_some()
            );
            match f.shared.plan(ctx, Mode::Slow, &DecodeOptions::default()) {
                Ok(fresh) => {
                    assert!(out.fallback.is_none(), "{:?}", out.fallback);
                    assert_eq!(out.mode_used, Mode::Slow);
                    assert_eq!(out.waypoints, fresh.waypoints);
                    assert_eq!(out.reasoning, fresh.reasoning);
                    assert!(out.reasoning.as_deref().is_some_and(|r| !r.is_empty()));
                    slow_ok += 1;
                }
                Err(PolicyError::Unparseable { .. }) => {
                    assert_eq!(out.fallback.unwrap().reason, FallbackReason::Unparseable);
                }
                Err(e) => panic!("fresh slow call failed: {e}"),
            }
        }
        assert!(
            slow_ok > 0,
            "the trained reasoner never produced a parseable chain of thought"
        );
    }
}

/// A tiny helper trait so the test reads plainly.
trait Ran {
    fn decode_fast_ran(&self) -> bool;
}
impl Ran for gvla_hybrid::HybridOutput {
    fn decode_fast_ran(&self) -> bool {
        self.timings.decode_fast_ms.is_some()
    }
}

#[test]
fn unparseable_slow_text_falls_back_to_the_exact_fast_plan() {
    // A one-token reasoning cap makes the slow grammar fail (no end of reasoning): the
    // fallback must be the fast plan, also when it is decoded only after the slow attempt
    // has used the same KV cache (lazy).
    let f = fixture();
    for policy in [FastPlanPolicy::Lazy, FastPlanPolicy::Eager] {
        let config = HybridConfig {
            fast_plan: policy,
            decode: DecodeOptions {
                max_reasoning_tokens: 0,
                ..DecodeOptions::default()
            },
            ..HybridConfig::default()
        };
        let h = shared(config);
        let mut fallbacks = 0;
        for ctx in &f.contexts[..8] {
            let out = h.plan(ctx, RouteMode::Slow, None).unwrap();
            let Some(fb) = &out.fallback else { continue };
            fallbacks += 1;
            assert_eq!(fb.reason, FallbackReason::Unparseable);
            assert_eq!((out.route, out.mode_used), (Mode::Slow, Mode::Fast));
            let fast = f
                .shared
                .plan(ctx, Mode::Fast, &DecodeOptions::default())
                .unwrap();
            assert_eq!(
                out.waypoints, fast.waypoints,
                "{policy:?}: fallback is not the fast plan"
            );
            assert!(out.reasoning.is_none());
        }
        assert!(fallbacks > 0);
    }
}

#[test]
fn auto_routes_slow_exactly_where_the_score_exceeds_the_threshold() {
    let f = fixture();
    let h = shared(HybridConfig::default());
    let (mut fast, mut slow) = (0, 0);
    for ctx in &f.contexts[..40] {
        let out = h.plan(ctx, RouteMode::Auto, None).unwrap();
        let expected = if out.score > out.threshold {
            Mode::Slow
        } else {
            Mode::Fast
        };
        assert_eq!(out.route, expected);
        assert_eq!(out.threshold, f.governor.threshold());
        match out.route {
            Mode::Fast => fast += 1,
            Mode::Slow => slow += 1,
        }
    }
    assert!(
        fast > 0 && slow > 0,
        "fast {fast}, slow {slow}: calibration to 50% should give both"
    );
}

/// `mode` on `ctx` with a 40 ms deadline: the output, the direct fast plan, the time taken.
fn at_deadline(
    h: &HybridPolicy,
    ctx: &gvla_core::Context,
    mode: RouteMode,
) -> (gvla_hybrid::HybridOutput, gvla_policy::PlanOutput, Duration) {
    let fast = fixture()
        .shared
        .plan(ctx, Mode::Fast, &DecodeOptions::default())
        .unwrap();
    let t = Instant::now();
    let out = h
        .plan(ctx, mode, Some(t + Duration::from_millis(40)))
        .unwrap();
    (out, fast, t.elapsed())
}

#[test]
fn deadline_returns_the_fast_plan_at_the_deadline() {
    let f = fixture();
    let delay = Duration::from_millis(1000);
    let h = HybridPolicy::builder(f.shared.clone(), f.governor.clone())
        .inject_slow_delay(delay)
        .build()
        .unwrap();
    let ctx = &f.contexts[3];
    let (out, fast, took) = at_deadline(&h, ctx, RouteMode::Slow);
    assert_eq!(
        out.fallback.as_ref().unwrap().reason,
        FallbackReason::DeadlineExceeded
    );
    assert_eq!((out.route, out.mode_used), (Mode::Slow, Mode::Fast));
    assert_eq!(out.waypoints, fast.waypoints);
    // Anytime: the answer comes at the deadline, not when the slow path would finish.
    assert!(took < delay, "took {took:?}");
    assert!(
        out.timings.decode_fast_ms.is_some(),
        "under a deadline the fast plan is decoded first"
    );

    // An already-expired deadline: no slow work at all.
    let out = h.plan(ctx, RouteMode::Slow, Some(Instant::now())).unwrap();
    assert_eq!(
        out.fallback.unwrap().reason,
        FallbackReason::DeadlineExceeded
    );
    assert!(out.deadline_missed);
    assert_eq!(out.waypoints, fast.waypoints);
}

#[test]
fn separate_reasoner_runs_a_complete_slow_call() {
    let f = fixture();
    let h = HybridPolicy::builder(f.base.clone(), f.governor.clone())
        .reasoner(f.shared.clone())
        .build()
        .unwrap();
    assert_eq!(h.slow_path(), SlowPath::Reasoner);
    for ctx in &f.contexts[..4] {
        let out = h.plan(ctx, RouteMode::Slow, None).unwrap();
        assert_eq!(out.slow_path, Some(SlowPath::Reasoner));
        match f.shared.plan(ctx, Mode::Slow, &DecodeOptions::default()) {
            Ok(fresh) => assert_eq!(out.waypoints, fresh.waypoints),
            Err(_) => assert!(out.fallback.is_some()),
        }
        // The score is on the *base*'s embedding.
        let base_emb = f
            .base
            .plan(ctx, Mode::Fast, &DecodeOptions::default())
            .unwrap()
            .embedding;
        assert_eq!(out.score, f.governor.score(&base_emb).unwrap());
    }
}

#[test]
fn no_slow_path_is_refused_at_construction() {
    let f = fixture();
    let cv: Arc<dyn Policy> = Arc::new(ConstantVelocity::new(gvla_core::Horizons::default()));
    let err = HybridPolicy::builder(cv.clone(), f.governor.clone())
        .build()
        .err()
        .unwrap();
    assert!(matches!(err, HybridError::NoSlowPath(_)), "{err}");
    let err = HybridPolicy::builder(f.shared.clone(), f.governor.clone())
        .reasoner(cv)
        .build()
        .err()
        .unwrap();
    assert!(matches!(err, HybridError::ReasonerCannotReason(_)), "{err}");
}

#[test]
fn governor_of_the_wrong_dimension_is_an_error_not_a_panic() {
    let f = fixture();
    let err = Router::score(f.governor.as_ref(), &[0.0; 3]).unwrap_err();
    assert!(err.to_string().contains("dimension"), "{err}");
}

#[test]
fn any_router_on_the_embedding_is_served() {
    // A Mahalanobis detector on the base's embeddings, α at the median score: the hybrid
    // routes by its score exactly as by the governor's.
    let f = fixture();
    let opts = DecodeOptions::default();
    let embs: Vec<Vec<f32>> = f.contexts[..30]
        .iter()
        .map(|c| f.shared.plan(c, Mode::Fast, &opts).unwrap().embedding)
        .collect();
    let refs: Vec<&[f32]> = embs.iter().map(|e| e.as_slice()).collect();
    let mut m = Mahalanobis::from_embeddings(&refs).unwrap();
    let mut scores = m.score_batch(&refs).unwrap();
    scores.sort_by(f64::total_cmp);
    m.set_calibration(Calibration::manual(scores[15], "test median"));
    let router: Arc<dyn Router> = Arc::new(m);
    let h = HybridPolicy::builder(f.shared.clone(), router.clone())
        .build()
        .unwrap();
    assert!(h.router().name().starts_with("mahalanobis("));
    for (ctx, e) in f.contexts[..30].iter().zip(&embs) {
        let out = h.plan(ctx, RouteMode::Auto, None).unwrap();
        let s = router.score(e).unwrap();
        assert_eq!(out.score, s as f32);
        let expected = if s > router.threshold() {
            Mode::Slow
        } else {
            Mode::Fast
        };
        assert_eq!(out.route, expected);
    }
}

/// A router of the scene embedding, which the runtime does not have.
#[derive(Debug)]
struct SceneRouter(Calibration);

impl Router for SceneRouter {
    fn kind(&self) -> RouterKind {
        RouterKind::Aesop
    }
    fn name(&self) -> String {
        "scene".into()
    }
    fn input(&self) -> RouterInput {
        RouterInput::SceneEmbedding
    }
    fn dim(&self) -> usize {
        1
    }
    fn score(&self, _x: &[f32]) -> Result<f64, GovernorError> {
        Ok(0.0)
    }
    fn score_batch(&self, xs: &[&[f32]]) -> Result<Vec<f64>, GovernorError> {
        Ok(vec![0.0; xs.len()])
    }
    fn calibration(&self) -> &Calibration {
        &self.0
    }
    fn set_calibration(&mut self, c: Calibration) {
        self.0 = c;
    }
    fn save(&self, _dir: &Path) -> Result<(), GovernorError> {
        Ok(())
    }
}

#[test]
fn a_router_of_another_input_is_refused_at_construction() {
    let f = fixture();
    let router = Arc::new(SceneRouter(Calibration::manual(0.5, "test")));
    let err = HybridPolicy::builder(f.shared.clone(), router)
        .build()
        .err()
        .unwrap();
    assert!(matches!(err, HybridError::RouterInput { .. }), "{err}");
    assert!(err.to_string().contains("scene_embedding"), "{err}");
}

/// The hybrid with the fixture's latent student and `tiers`.
fn three_tier(tiers: TierThresholds, delay: Option<Duration>) -> HybridPolicy {
    let f = fixture();
    let mut b = HybridPolicy::builder(f.shared.clone(), f.governor.clone())
        .latent(latent_student().student.clone(), tiers);
    if let Some(d) = delay {
        b = b.inject_slow_delay(d);
    }
    b.build().unwrap()
}

/// Governor scores of `ctxs` (on the base prefill's embedding, as the runtime scores).
fn scores(ctxs: &[gvla_core::Context]) -> Vec<f64> {
    let f = fixture();
    ctxs.iter()
        .map(|c| {
            let fast = f.shared.plan(c, Mode::Fast, &DecodeOptions::default());
            f64::from(f.governor.score(&fast.unwrap().embedding).unwrap())
        })
        .collect()
}

#[test]
fn latent_mode_equals_a_direct_latent_call() {
    let f = fixture();
    let z = latent_student();
    let h = three_tier(TierThresholds::new(0.0, 1.0).unwrap(), None);
    for ctx in &f.contexts[200..206] {
        let out = h.plan(ctx, RouteMode::Latent, None).unwrap();
        let direct = z.student.plan(ctx, Mode::Slow, &DecodeOptions::default());
        assert_eq!((out.tier, out.route), (Tier::Latent, Mode::Slow));
        assert!(out.slow_path.is_none() && out.timings.decode_slow_ms.is_none());
        assert!(out.timings.decode_latent_ms.is_some());
        match direct {
            Ok(d) => {
                assert!(out.fallback.is_none(), "{:?}", out.fallback);
                assert_eq!(out.waypoints, d.waypoints);
            }
            Err(e) => assert!(out.fallback.is_some(), "{e}"),
        }
    }
    // Without a latent tier, `latent` is refused; with inverted thresholds, the build is.
    let plain = shared(HybridConfig::default());
    let e = plain
        .plan(&f.contexts[0], RouteMode::Latent, None)
        .unwrap_err();
    assert!(matches!(e, HybridError::NoLatentTier), "{e}");
    let bad = TierThresholds {
        latent: 0.9,
        textual: 0.1,
    };
    let b = HybridPolicy::builder(f.shared.clone(), f.governor.clone())
        .latent(latent_student().student.clone(), bad);
    assert!(b.build().is_err());
    assert_eq!(RouteMode::parse("latent"), Some(RouteMode::Latent));
}

#[test]
fn auto_routes_three_ways_by_the_tier_thresholds() {
    let f = fixture();
    let ctxs = &f.contexts[..18];
    let mut s = scores(ctxs);
    let by_ctx = s.clone();
    s.sort_by(f64::total_cmp);
    // Thresholds at the 1/3 and 2/3 points of these scores: every tier is used.
    let tiers = TierThresholds::new(s[5], s[11]).unwrap();
    let h = three_tier(tiers, None);
    let mut seen = std::collections::HashSet::new();
    for (ctx, &score) in ctxs.iter().zip(&by_ctx) {
        let out = h.plan(ctx, RouteMode::Auto, None).unwrap();
        assert_eq!(out.tier, tiers.tier(score), "score {score}");
        assert_eq!(out.route == Mode::Fast, out.tier == Tier::Fast);
        assert_eq!(out.slow_path.is_some(), out.tier == Tier::Textual);
        seen.insert(out.tier);
    }
    assert_eq!(seen.len(), 3, "{seen:?}");
}

#[test]
fn a_latent_call_past_the_deadline_returns_the_fast_plan() {
    let f = fixture();
    let delay = Duration::from_millis(1000);
    let h = three_tier(TierThresholds::new(0.0, 1.0).unwrap(), Some(delay));
    let ctx = &f.contexts[3];
    let (out, fast, took) = at_deadline(&h, ctx, RouteMode::Latent);
    assert!(
        took < delay,
        "anytime: back at the deadline, not after {took:?}"
    );
    let fb = out.fallback.as_ref().unwrap();
    assert_eq!(fb.reason, FallbackReason::DeadlineExceeded);
    assert_eq!((out.tier, out.mode_used), (Tier::Latent, Mode::Fast));
    assert_eq!(out.waypoints, fast.waypoints);
    // A deadline already past when the latent call would start: the fast plan too.
    let h = three_tier(TierThresholds::new(0.0, 1.0).unwrap(), None);
    let out = h
        .plan(ctx, RouteMode::Latent, Some(Instant::now()))
        .unwrap();
    assert_eq!(out.mode_used, Mode::Fast);
    assert_eq!(out.waypoints, fast.waypoints);
}
