//! Sanity baselines behind the same [`Policy`] interface: constant-velocity extrapolation
//! of the history and the mean training trajectory. Closed-form, so their "prefill" is the
//! feature computation and their "decode" is the extrapolation; slow mode is unsupported.

use crate::api::{
    DecodeOptions, Mode, PlanOutput, Policy, PolicyError, PolicyInfo, Prefilled, StageTimings,
    TokenCounts,
};
use gvla_core::{Context, Horizons, Waypoint};
use gvla_data::Decision;
use serde::{Deserialize, Serialize};
use std::path::Path;
use std::time::Instant;

/// The closed-form decoder of a baseline: history in, plan out.
type DecodeFn = dyn Fn(&[Waypoint]) -> Vec<Waypoint> + Send + Sync;

/// Embedding of a closed-form policy: the history itself, (dx, dy, dθ) of u_{t-k|t} for
/// k = 1..H_past-1 (index 0 is the identity and carries nothing).
fn history_features(history: &[Waypoint]) -> Vec<f32> {
    history
        .iter()
        .skip(1)
        .flat_map(|w| [w.dx as f32, w.dy as f32, w.dtheta as f32])
        .collect()
}

fn check_deadline(opts: &DecodeOptions, stage: &'static str) -> Result<(), PolicyError> {
    match opts.deadline {
        Some(d) if Instant::now() > d => Err(PolicyError::DeadlineExceeded { stage }),
        _ => Ok(()),
    }
}

/// A prefilled closed-form context: the embedding plus the function that decodes it.
struct ClosedFormPrefilled<'a> {
    history: Vec<Waypoint>,
    embedding: Vec<f32>,
    prefill_ms: f64,
    prompt_tokens: usize,
    decode: &'a DecodeFn,
}

impl Prefilled for ClosedFormPrefilled<'_> {
    fn embedding(&self) -> &[f32] {
        &self.embedding
    }

    fn prefill_ms(&self) -> f64 {
        self.prefill_ms
    }

    fn decode_fast(&mut self, opts: &DecodeOptions) -> Result<PlanOutput, PolicyError> {
        check_deadline(opts, "decode")?;
        let start = Instant::now();
        let waypoints = (self.decode)(&self.history);
        let decode_ms = start.elapsed().as_secs_f64() * 1e3;
        Ok(PlanOutput {
            mode: Mode::Fast,
            tokens: TokenCounts {
                prompt: self.prompt_tokens,
                reasoning: 0,
                action: waypoints.len(),
            },
            waypoints,
            reasoning: None,
            embedding: self.embedding.clone(),
            timings: StageTimings::sequential(self.prefill_ms, decode_ms),
        })
    }

    fn decode_slow(&mut self, _opts: &DecodeOptions) -> Result<PlanOutput, PolicyError> {
        Err(PolicyError::Unsupported("slow mode (closed-form baseline)"))
    }
}

fn prefill_closed_form<'a>(ctx: &Context, decode: &'a DecodeFn) -> ClosedFormPrefilled<'a> {
    let start = Instant::now();
    let history = ctx.history().to_vec();
    let embedding = history_features(&history);
    ClosedFormPrefilled {
        prompt_tokens: history.len(),
        history,
        embedding,
        prefill_ms: start.elapsed().as_secs_f64() * 1e3,
        decode,
    }
}

fn plan_closed_form(
    ctx: &Context,
    mode: Mode,
    opts: &DecodeOptions,
    decode: &DecodeFn,
) -> Result<PlanOutput, PolicyError> {
    let mut p = prefill_closed_form(ctx, decode);
    match mode {
        Mode::Fast => p.decode_fast(opts),
        Mode::Slow => p.decode_slow(opts),
    }
}

/// Constant-velocity extrapolation: the last history step's displacement (the motion from
/// t-1 to t, in the body frame of x_t) repeated H times, heading held.
pub struct ConstantVelocity {
    horizons: Horizons,
    decode: Box<DecodeFn>,
}

impl ConstantVelocity {
    pub fn new(horizons: Horizons) -> Self {
        let steps = horizons.future_steps;
        Self {
            horizons,
            decode: Box::new(move |h| constant_velocity(h, steps)),
        }
    }

    pub fn horizons(&self) -> &Horizons {
        &self.horizons
    }
}

/// The constant-velocity plan for a history (index k = u_{t-k|t}); zero velocity when the
/// history holds only the identity.
pub fn constant_velocity(history: &[Waypoint], steps: usize) -> Vec<Waypoint> {
    let (vx, vy) = history.get(1).map_or((0.0, 0.0), |w| (-w.dx, -w.dy));
    (1..=steps)
        .map(|k| Waypoint::new(vx * k as f64, vy * k as f64, 0.0))
        .collect()
}

/// THE fast-fallback rule, the floor under `gvla_core::slow_or_fallback`: a fast output
/// that does not parse (`PolicyError::Unparseable`, e.g. a checkpoint not fine-tuned for the
/// driving text contract) has no plan of its own, so the decision takes the
/// constant-velocity extrapolation of its history over `steps` waypoints. `embedding` stays
/// the policy's h_last^(L) of the same prefill (the governor still scores the policy) and
/// `timings` are the failed attempt's. Scoring applies it to the base columns
/// (`base_parsed = false`), the hybrid runtime to its fast plan (`fast_unparseable`).
pub fn fast_fallback(
    ctx: &Context,
    steps: usize,
    embedding: Vec<f32>,
    timings: StageTimings,
) -> PlanOutput {
    let waypoints = constant_velocity(ctx.history(), steps);
    PlanOutput {
        mode: Mode::Fast,
        tokens: TokenCounts::default(),
        waypoints,
        reasoning: None,
        embedding,
        timings,
    }
}

impl Policy for ConstantVelocity {
    fn info(&self) -> PolicyInfo {
        PolicyInfo {
            name: "constant-velocity".into(),
            embedding_dim: 3 * self.horizons.past_steps().saturating_sub(1),
            supports_slow: false,
        }
    }

    fn plan(
        &self,
        ctx: &Context,
        mode: Mode,
        opts: &DecodeOptions,
    ) -> Result<PlanOutput, PolicyError> {
        plan_closed_form(ctx, mode, opts, self.decode.as_ref())
    }

    fn prefill(&self, ctx: &Context) -> Result<Box<dyn Prefilled + '_>, PolicyError> {
        Ok(Box::new(prefill_closed_form(ctx, self.decode.as_ref())))
    }
}

/// The mean training trajectory, stored as JSON beside whatever it is evaluated with.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct MeanTrajectoryModel {
    pub horizons: Horizons,
    pub mean: Vec<Waypoint>,
    pub n_train: usize,
}

/// Predicts the same trajectory, the training mean of u_{t+k|t}, for every input.
pub struct MeanTrajectory {
    model: MeanTrajectoryModel,
    decode: Box<DecodeFn>,
}

impl MeanTrajectory {
    /// Averages the future waypoints of the training decisions.
    pub fn fit(horizons: Horizons, train: &[Decision]) -> Result<Self, PolicyError> {
        let h = horizons.future_steps;
        if train.is_empty() {
            return Err(PolicyError::Input(
                "mean trajectory: no training decisions".into(),
            ));
        }
        let mut sum = vec![(0.0f64, 0.0f64, 0.0f64); h];
        for d in train {
            if d.future.len() != h {
                return Err(PolicyError::Input(format!(
                    "decision {}: future has {} waypoints, expected {h}",
                    d.id,
                    d.future.len()
                )));
            }
            for (s, w) in sum.iter_mut().zip(&d.future) {
                s.0 += w.dx;
                s.1 += w.dy;
                s.2 += w.dtheta;
            }
        }
        let n = train.len() as f64;
        let mean = sum
            .into_iter()
            .map(|(x, y, t)| Waypoint::new(x / n, y / n, t / n))
            .collect();
        Ok(Self::from_model(MeanTrajectoryModel {
            horizons,
            mean,
            n_train: train.len(),
        }))
    }

    pub fn from_model(model: MeanTrajectoryModel) -> Self {
        let mean = model.mean.clone();
        Self {
            model,
            decode: Box::new(move |_| mean.clone()),
        }
    }

    pub fn model(&self) -> &MeanTrajectoryModel {
        &self.model
    }

    /// Writes the model as JSON atomically.
    pub fn save(&self, path: &Path) -> Result<(), PolicyError> {
        let json = serde_json::to_vec_pretty(&self.model).map_err(|e| PolicyError::Checkpoint {
            path: path.display().to_string(),
            reason: e.to_string(),
        })?;
        crate::io::write_atomic(path, &json)
    }

    pub fn load(path: &Path) -> Result<Self, PolicyError> {
        let bytes = std::fs::read(path).map_err(|source| PolicyError::Io {
            path: path.display().to_string(),
            source,
        })?;
        let model: MeanTrajectoryModel =
            serde_json::from_slice(&bytes).map_err(|e| PolicyError::Checkpoint {
                path: path.display().to_string(),
                reason: e.to_string(),
            })?;
        if model.mean.len() != model.horizons.future_steps {
            return Err(PolicyError::Checkpoint {
                path: path.display().to_string(),
                reason: format!(
                    "mean has {} waypoints, horizons say {}",
                    model.mean.len(),
                    model.horizons.future_steps
                ),
            });
        }
        Ok(Self::from_model(model))
    }
}

impl Policy for MeanTrajectory {
    fn info(&self) -> PolicyInfo {
        PolicyInfo {
            name: "mean-trajectory".into(),
            embedding_dim: 3 * self.model.horizons.past_steps().saturating_sub(1),
            supports_slow: false,
        }
    }

    fn plan(
        &self,
        ctx: &Context,
        mode: Mode,
        opts: &DecodeOptions,
    ) -> Result<PlanOutput, PolicyError> {
        plan_closed_form(ctx, mode, opts, self.decode.as_ref())
    }

    fn prefill(&self, ctx: &Context) -> Result<Box<dyn Prefilled + '_>, PolicyError> {
        Ok(Box::new(prefill_closed_form(ctx, self.decode.as_ref())))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use image::RgbImage;

    fn ctx_moving(vx: f64, vy: f64) -> Context {
        let h = Horizons::default();
        let history = (0..h.past_steps())
            .map(|k| Waypoint::new(-vx * k as f64, -vy * k as f64, 0.0))
            .collect();
        Context::new(RgbImage::new(8, 8), history, &h).unwrap()
    }

    #[test]
    fn constant_velocity_extrapolates_the_last_step() {
        let p = ConstantVelocity::new(Horizons::default());
        let out = p
            .plan(&ctx_moving(2.5, 0.1), Mode::Fast, &DecodeOptions::default())
            .unwrap();
        assert_eq!(out.waypoints.len(), 24);
        assert!((out.waypoints[0].dx - 2.5).abs() < 1e-12);
        assert!((out.waypoints[23].dx - 60.0).abs() < 1e-9);
        assert!((out.waypoints[23].dy - 2.4).abs() < 1e-9);
        assert_eq!(out.embedding.len(), p.info().embedding_dim);
        // Prefill then decode gives the same plan and embedding.
        let mut pre = p.prefill(&ctx_moving(2.5, 0.1)).unwrap();
        let again = pre.decode_fast(&DecodeOptions::default()).unwrap();
        assert_eq!(again.waypoints, out.waypoints);
        assert_eq!(pre.embedding(), out.embedding.as_slice());
        assert!(matches!(
            pre.decode_slow(&DecodeOptions::default()),
            Err(PolicyError::Unsupported(_))
        ));
    }

    #[test]
    fn deadline_in_the_past_is_reported() {
        let p = ConstantVelocity::new(Horizons::default());
        let opts = DecodeOptions {
            deadline: Some(Instant::now() - std::time::Duration::from_millis(1)),
            ..DecodeOptions::default()
        };
        let r = p.plan(&ctx_moving(1.0, 0.0), Mode::Fast, &opts);
        assert!(matches!(r, Err(PolicyError::DeadlineExceeded { .. })));
    }

    #[test]
    fn mean_trajectory_fits_saves_and_loads() {
        let h = Horizons::default();
        let mk = |v: f64| Decision {
            id: format!("d{v}"),
            scene_id: "s".into(),
            region: "us".into(),
            t_s: 0.0,
            history: vec![Waypoint::ZERO; 9],
            future: (1..=24)
                .map(|k| Waypoint::new(v * k as f64, 0.0, 0.0))
                .collect(),
            image_png: vec![],
            facts: Default::default(),
        };
        let m = MeanTrajectory::fit(h.clone(), &[mk(1.0), mk(3.0)]).unwrap();
        assert!((m.model().mean[9].dx - 20.0).abs() < 1e-12);
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("mean.json");
        m.save(&path).unwrap();
        let back = MeanTrajectory::load(&path).unwrap();
        let out = back
            .plan(&ctx_moving(9.0, 0.0), Mode::Fast, &DecodeOptions::default())
            .unwrap();
        assert_eq!(out.waypoints, m.model().mean);
        assert!(MeanTrajectory::fit(h, &[]).is_err());
    }
}
