//! `HybridPolicy`: one prefill of the fast context, the governor's score on its terminal
//! embedding, and the route of eq. 8 — or, with a latent tier, three-tier routing (fast /
//! latent / textual by `gvla_governor::TierThresholds`) — with the fast plan as the anytime
//! fallback of the slow and the latent tier alike, and the constant-velocity plan of
//! `gvla_policy::fast_fallback` under a fast output that does not parse.

use crate::output::{Fallback, FallbackReason, HybridOutput, HybridTimings, RouteMode, SlowPath};
use crate::HybridError;
use gvla_core::{Context, Horizons};
use gvla_governor::{Router, RouterInput, Tier, TierThresholds};
use gvla_policy::{
    fast_fallback, DecodeOptions, Mode, PlanOutput, Policy, PolicyError, Prefilled, StageTimings,
};
use serde::{Deserialize, Serialize};
use std::sync::Arc;
use std::time::{Duration, Instant};

/// When the fast plan is decoded on a decision routed to the slow path.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FastPlanPolicy {
    /// Decode the fast plan before starting the slow path, so that a fallback at the
    /// deadline returns at once (anytime). Costs one fast decode per slow decision.
    Eager,
    /// Decode the fast plan only after the slow path failed: cheaper, but a deadline
    /// fallback arrives one fast decode after the deadline.
    Lazy,
    /// `Eager` when the call has a deadline, `Lazy` otherwise.
    #[default]
    EagerUnderDeadline,
}

/// Runtime settings of the hybrid policy (saved beside benchmark results).
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct HybridConfig {
    pub fast_plan: FastPlanPolicy,
    /// Decoding settings for both modes (greedy by default); the deadline is per call.
    pub decode: DecodeOptions,
    /// The horizons plans are made on: the length of the constant-velocity plan a fast
    /// output that does not parse falls back to.
    pub horizons: Horizons,
}

/// Builds a [`HybridPolicy`].
pub struct HybridPolicyBuilder {
    base: Arc<dyn Policy>,
    router: Arc<dyn Router>,
    reasoner: Option<Arc<dyn Policy>>,
    latent: Option<LatentTier>,
    config: HybridConfig,
    slow_delay: Option<Duration>,
}

/// The latent tier: the student π_z (its `Mode::Slow` is the latent decision) and the
/// three-tier thresholds on the router's score that `auto` routes by.
#[derive(Clone)]
pub struct LatentTier {
    pub student: Arc<dyn Policy>,
    pub tiers: TierThresholds,
}

impl HybridPolicyBuilder {
    /// Adds the latent tier: `mode: latent` calls `student`, and `auto` routes three ways
    /// by `tiers` (fast / latent / textual) instead of eq. 8.
    pub fn latent(mut self, student: Arc<dyn Policy>, tiers: TierThresholds) -> Self {
        self.latent = Some(LatentTier { student, tiers });
        self
    }

    /// A separate reasoner (theta_s != theta_b); without one, the base's shared-weight
    /// slow decode with KV reuse is used.
    pub fn reasoner(mut self, reasoner: Arc<dyn Policy>) -> Self {
        self.reasoner = Some(reasoner);
        self
    }

    pub fn config(mut self, config: HybridConfig) -> Self {
        self.config = config;
        self
    }

    /// TEST INSTRUMENTATION: sleep this long at the start of every slow path (stopping
    /// early, with `DeadlineExceeded`, at the call's deadline), to exercise deadline
    /// fallbacks, overload and draining without a slower model. Never set in
    /// production paths; `gvla serve` exposes it only behind a flag named as such.
    pub fn inject_slow_delay(mut self, delay: Duration) -> Self {
        self.slow_delay = Some(delay);
        self
    }

    /// Fails when neither the base (shared weights) nor a reasoner can run slow mode, or
    /// when the router reads an input other than the terminal embedding.
    pub fn build(self) -> Result<HybridPolicy, HybridError> {
        if self.router.input() != RouterInput::Embedding {
            return Err(HybridError::RouterInput {
                router: self.router.name(),
                input: self.router.input(),
            });
        }
        let slow_path = match &self.reasoner {
            Some(r) if r.info().supports_slow => SlowPath::Reasoner,
            Some(r) => return Err(HybridError::ReasonerCannotReason(r.info().name)),
            None if self.base.info().supports_slow => SlowPath::SharedKv,
            None => return Err(HybridError::NoSlowPath(self.base.info().name)),
        };
        if let Some(l) = &self.latent {
            l.tiers.check()?;
            if !l.student.info().supports_slow {
                return Err(HybridError::LatentCannotReason(l.student.info().name));
            }
        }
        Ok(HybridPolicy {
            base: self.base,
            router: self.router,
            reasoner: self.reasoner,
            latent: self.latent,
            config: self.config,
            slow_path,
            slow_delay: self.slow_delay,
        })
    }
}

/// The online hybrid policy of GovernorVLA §IV (eq. 8).
pub struct HybridPolicy {
    base: Arc<dyn Policy>,
    router: Arc<dyn Router>,
    reasoner: Option<Arc<dyn Policy>>,
    latent: Option<LatentTier>,
    config: HybridConfig,
    slow_path: SlowPath,
    slow_delay: Option<Duration>,
}

pub(crate) fn ms(d: Duration) -> f64 {
    d.as_secs_f64() * 1e3
}

/// What routing decided for one decision (the answer's header).
pub(crate) struct Routed {
    pub mode: RouteMode,
    pub tier: Tier,
    pub score: f64,
    pub deadline: Option<Instant>,
}

/// A slow path that may not start: the deadline has passed already.
pub(crate) fn missed_at_start(deadline: Option<Instant>) -> Option<PolicyError> {
    deadline
        .is_some_and(|d| Instant::now() >= d)
        .then_some(PolicyError::DeadlineExceeded {
            stage: "slow path start",
        })
}

/// The fallback to the fast plan after the slow (or latent) path failed with `error`.
pub(crate) fn fallback_of(error: &PolicyError) -> Fallback {
    let reason = match error {
        PolicyError::DeadlineExceeded { .. } => FallbackReason::DeadlineExceeded,
        PolicyError::Unparseable { .. } => FallbackReason::Unparseable,
        _ => FallbackReason::SlowError,
    };
    tracing::debug!(reason = reason.as_str(), %error, "slow path fell back to the fast plan");
    Fallback {
        reason,
        detail: error.to_string(),
    }
}

/// The fast plan and its decode time, once decoded; `unparsed` holds the error where the
/// fast text did not parse and `plan` is the constant-velocity fallback.
struct FastPlan {
    plan: PlanOutput,
    ms: f64,
    unparsed: Option<PolicyError>,
}

/// The fallback a returned fast plan states: `fast_unparseable` where it is the
/// constant-velocity plan (after the slow path's fallback `slow`, if it ran), else `slow`.
fn stated_fallback(fast: &FastPlan, slow: Option<Fallback>) -> Option<Fallback> {
    match (&fast.unparsed, slow) {
        (Some(f), None) => Some(Fallback {
            reason: FallbackReason::FastUnparseable,
            detail: f.to_string(),
        }),
        (Some(f), Some(s)) => Some(Fallback {
            reason: FallbackReason::FastUnparseable,
            detail: format!("slow: {}; fast: {f}", s.detail),
        }),
        (None, slow) => slow,
    }
}

impl HybridPolicy {
    pub fn builder(base: Arc<dyn Policy>, router: Arc<dyn Router>) -> HybridPolicyBuilder {
        HybridPolicyBuilder {
            base,
            router,
            reasoner: None,
            latent: None,
            config: HybridConfig::default(),
            slow_delay: None,
        }
    }

    pub fn base(&self) -> &Arc<dyn Policy> {
        &self.base
    }

    pub fn reasoner(&self) -> Option<&Arc<dyn Policy>> {
        self.reasoner.as_ref()
    }

    pub fn router(&self) -> &Arc<dyn Router> {
        &self.router
    }

    /// The latent tier, where one was given.
    pub fn latent(&self) -> Option<&LatentTier> {
        self.latent.as_ref()
    }

    pub fn slow_path(&self) -> SlowPath {
        self.slow_path
    }

    /// Whether the test instrumentation `inject_slow_delay` is set.
    pub(crate) fn has_slow_delay(&self) -> bool {
        self.slow_delay.is_some()
    }

    pub fn config(&self) -> &HybridConfig {
        &self.config
    }

    /// α as reported (`HybridOutput::threshold`, `/healthz`); routing compares in f64.
    pub fn threshold(&self) -> f32 {
        self.router.threshold() as f32
    }

    /// One decision: prefill, governor score, route, and (on the slow route) the anytime
    /// fallback to the fast plan. `deadline` bounds the slow path only: the fast plan is
    /// the floor and is always completed (`deadline_missed` says when it came back late).
    pub fn plan(
        &self,
        ctx: &Context,
        mode: RouteMode,
        deadline: Option<Instant>,
    ) -> Result<HybridOutput, HybridError> {
        let t0 = Instant::now();
        let mut prefilled = self.base.prefill(ctx).map_err(HybridError::Base)?;
        let prefill_ms = ms(t0.elapsed());

        let t = Instant::now();
        let score = self.router.score(prefilled.embedding())?;
        let governor_ms = ms(t.elapsed());
        let threshold = self.router.threshold();

        let tier = self.tier_of(mode, score, threshold)?;
        let mut timings = HybridTimings {
            prefill_ms,
            governor_ms,
            ..HybridTimings::default()
        };
        let (plan, fallback) = match tier {
            Tier::Fast => {
                let fast = self.decode_fast(ctx, prefilled.as_mut())?;
                timings.decode_fast_ms = Some(fast.ms);
                let fallback = stated_fallback(&fast, None);
                (fast.plan, fallback)
            }
            _ => self.run_slow(ctx, prefilled.as_mut(), tier, deadline, &mut timings)?,
        };
        timings.total_ms = ms(t0.elapsed());
        let routed = Routed {
            mode,
            tier,
            score,
            deadline,
        };
        Ok(self.finish(&routed, plan, fallback, timings))
    }

    /// The answer of a routed decision from the plan it returns.
    pub(crate) fn finish(
        &self,
        r: &Routed,
        plan: PlanOutput,
        fallback: Option<Fallback>,
        timings: HybridTimings,
    ) -> HybridOutput {
        HybridOutput {
            waypoints: plan.waypoints,
            mode_requested: r.mode,
            route: if r.tier == Tier::Fast {
                Mode::Fast
            } else {
                Mode::Slow
            },
            tier: r.tier,
            mode_used: plan.mode,
            // Reported in f32 (the governor's own precision; the API's number type).
            score: r.score as f32,
            threshold: self.router.threshold() as f32,
            reasoning: plan.reasoning,
            fallback,
            slow_path: (r.tier == Tier::Textual).then_some(self.slow_path),
            deadline_missed: r.deadline.is_some_and(|d| Instant::now() > d),
            tokens: plan.tokens,
            timings,
        }
    }

    /// Whether a slow decision decodes its fast plan before the slow path (`fast_plan`).
    pub(crate) fn eager(&self, deadline: Option<Instant>) -> bool {
        match self.config.fast_plan {
            FastPlanPolicy::Eager => true,
            FastPlanPolicy::Lazy => false,
            FastPlanPolicy::EagerUnderDeadline => deadline.is_some(),
        }
    }

    /// Decoding options of the slow path: the configured ones under the call's deadline.
    pub(crate) fn slow_options(&self, deadline: Option<Instant>) -> DecodeOptions {
        DecodeOptions {
            deadline,
            ..self.config.decode.clone()
        }
    }

    /// Decoding options of the fast plan: no deadline, it is the answer of last resort.
    pub(crate) fn fast_options(&self) -> DecodeOptions {
        DecodeOptions {
            deadline: None,
            ..self.config.decode.clone()
        }
    }

    /// The tier of a decision: forced by `mode`, or for `auto` eq. 8 (fast where
    /// r_phi ≤ α; the governor's f32 score and α widen to f64 exactly, so this is its f32
    /// comparison) or, with a latent tier, its three-tier thresholds.
    pub(crate) fn tier_of(
        &self,
        mode: RouteMode,
        score: f64,
        threshold: f64,
    ) -> Result<Tier, HybridError> {
        Ok(match (mode, &self.latent) {
            (RouteMode::Fast, _) => Tier::Fast,
            (RouteMode::Slow, _) => Tier::Textual,
            (RouteMode::Latent, Some(_)) => Tier::Latent,
            (RouteMode::Latent, None) => return Err(HybridError::NoLatentTier),
            (RouteMode::Auto, Some(l)) => l.tiers.tier(score),
            (RouteMode::Auto, None) if score > threshold => Tier::Textual,
            (RouteMode::Auto, None) => Tier::Fast,
        })
    }

    /// The fast plan, or where its text does not parse the fast-fallback rule's
    /// constant-velocity plan (`gvla_policy::fast_fallback`).
    fn decode_fast(
        &self,
        ctx: &Context,
        prefilled: &mut dyn Prefilled,
    ) -> Result<FastPlan, HybridError> {
        let t = Instant::now();
        let (plan, unparsed) = match prefilled.decode_fast(&self.fast_options()) {
            Ok(plan) => (plan, None),
            Err(e @ PolicyError::Unparseable { .. }) => {
                let spent = ms(t.elapsed());
                let timings = StageTimings::sequential(prefilled.prefill_ms(), spent);
                let steps = self.config.horizons.future_steps;
                let embedding = prefilled.embedding().to_vec();
                (fast_fallback(ctx, steps, embedding, timings), Some(e))
            }
            Err(e) => return Err(HybridError::Base(e)),
        };
        Ok(FastPlan {
            plan,
            ms: ms(t.elapsed()),
            unparsed,
        })
    }

    /// The slow route (`tier`: textual or latent): optionally the fast plan first, then the
    /// slow or latent call under the deadline; on deadline, unparseable output or a model
    /// error, the fast plan (the fallback rule of `gvla_core::slow_or_fallback`, applied to
    /// plans).
    fn run_slow(
        &self,
        ctx: &Context,
        prefilled: &mut dyn Prefilled,
        tier: Tier,
        deadline: Option<Instant>,
        timings: &mut HybridTimings,
    ) -> Result<(PlanOutput, Option<Fallback>), HybridError> {
        let mut fast = None;
        if self.eager(deadline) {
            let plan = self.decode_fast(ctx, prefilled)?;
            timings.decode_fast_ms = Some(plan.ms);
            fast = Some(plan);
        }

        let t = Instant::now();
        let slow = self.slow_call(ctx, prefilled, tier, deadline);
        let spent = Some(ms(t.elapsed()));
        if tier == Tier::Latent {
            timings.decode_latent_ms = spent;
        } else {
            timings.decode_slow_ms = spent;
        }
        let error = match slow {
            Ok(plan) => return Ok((plan, None)),
            Err(e) => e,
        };
        let fallback = fallback_of(&error);
        let fast = match fast {
            Some(plan) => plan,
            None => {
                let plan = self.late_fast_plan(ctx, prefilled, tier)?;
                timings.decode_fast_ms = Some(plan.ms);
                plan
            }
        };
        let fallback = stated_fallback(&fast, Some(fallback));
        Ok((fast.plan, fallback))
    }

    /// The fast plan after a failed slow attempt. With a reasoner or the latent student the
    /// base's prefill is untouched and is reused. With shared weights the slow attempt has written l_s and
    /// its tokens into the same cache; the `Prefilled` contract does not promise that a
    /// fast decode is still exact after that (a backend may keep l_s at the instruction
    /// position; the micro VLA decodes l_s on a copy of its row, a remote engine's cache is
    /// its own), so the context is prefilled afresh: one extra prefill, only on this path,
    /// counted in `decode_fast_ms`.
    fn late_fast_plan(
        &self,
        ctx: &Context,
        prefilled: &mut dyn Prefilled,
        tier: Tier,
    ) -> Result<FastPlan, HybridError> {
        if self.slow_path == SlowPath::Reasoner || tier == Tier::Latent {
            return self.decode_fast(ctx, prefilled);
        }
        let t = Instant::now();
        let mut fresh = self.base.prefill(ctx).map_err(HybridError::Base)?;
        let plan = self.decode_fast(ctx, fresh.as_mut())?;
        Ok(FastPlan {
            ms: ms(t.elapsed()),
            ..plan
        })
    }

    fn slow_call(
        &self,
        ctx: &Context,
        prefilled: &mut dyn Prefilled,
        tier: Tier,
        deadline: Option<Instant>,
    ) -> Result<PlanOutput, PolicyError> {
        if let Some(delay) = self.slow_delay {
            // Test instrumentation (see `inject_slow_delay`): a slow path that, like the
            // real decoder, checks the deadline and stops there.
            let now = Instant::now();
            let until = deadline.map_or(now + delay, |d| d.min(now + delay));
            std::thread::sleep(until.saturating_duration_since(now));
            if until < now + delay {
                return Err(PolicyError::DeadlineExceeded {
                    stage: "injected slow delay",
                });
            }
        }
        if let Some(e) = missed_at_start(deadline) {
            return Err(e);
        }
        let opts = self.slow_options(deadline);
        if let (Tier::Latent, Some(l)) = (tier, &self.latent) {
            return l.student.plan(ctx, Mode::Slow, &opts);
        }
        match (&self.reasoner, self.slow_path) {
            (Some(reasoner), SlowPath::Reasoner) => reasoner.plan(ctx, Mode::Slow, &opts),
            _ => prefilled.decode_slow(&opts),
        }
    }
}
