//! Optimisation of the student and its verbalizer: one AdamW per parameter group (the
//! student's weights and V_ψ's live in separate [`Params`], saved to separate files), and
//! V_ψ's own phase after the student, on the student's final latents.

use crate::api::{model_err, PolicyError};
use crate::inputs::{batch_tensors, Prepared};
use crate::latent::config::LatentTrainConfig;
use crate::latent::policy::LatentVla;
use crate::model::net::KvCache;
use crate::model::params::Params;
use crate::train::adam::AdamW;
use candle_core::backprop::GradStore;
use candle_core::{Device, Tensor};
use gvla_core::Progress;
use rand::seq::SliceRandom;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

/// AdamW over the student's parameters and, where there is one, V_ψ's.
pub(crate) struct Optim<'a> {
    params: &'a Params,
    student: AdamW,
    verb: Option<(&'a Params, AdamW)>,
}

impl<'a> Optim<'a> {
    pub fn new(
        params: &'a Params,
        vparams: Option<&'a Params>,
        wd: f64,
    ) -> Result<Self, PolicyError> {
        Ok(Self {
            params,
            student: AdamW::new(params, wd).map_err(model_err)?,
            verb: vparams
                .map(|p| AdamW::new(p, wd).map(|o| (p, o)))
                .transpose()
                .map_err(model_err)?,
        })
    }

    /// Steps taken by the student's optimiser (the schedule's clock).
    pub fn steps(&self) -> usize {
        self.student.step
    }

    /// One update from one backward pass (each group clipped on its own norm): the
    /// student's group, and V_ψ's where `verb` (false: V_ψ frozen, the preference phase).
    pub fn step(
        &mut self,
        grads: &GradStore,
        lr: f64,
        clip: f64,
        verb: bool,
    ) -> Result<(), PolicyError> {
        self.student
            .step(self.params, grads, lr, clip)
            .map_err(model_err)?;
        if let (true, Some((p, o))) = (verb, &mut self.verb) {
            o.step(p, grads, lr, clip).map_err(model_err)?;
        }
        Ok(())
    }

    /// V_ψ's group, for its own phase.
    pub fn into_verb(self) -> Option<(&'a Params, AdamW)> {
        self.verb
    }
}

/// The student's latents `[M, d]` of every item, detached (the student is frozen now).
fn frozen_latents(student: &LatentVla, items: &[Prepared]) -> candle_core::Result<Vec<Tensor>> {
    let mut out = Vec::with_capacity(items.len());
    for chunk in items.chunks(64) {
        let refs: Vec<&Prepared> = chunk.iter().collect();
        let (patches, history) = batch_tensors(&refs, student.vla.config(), &Device::Cpu)?;
        let mut cache = KvCache::default();
        let last = student.lnet.prefill_slow(&patches, &history, &mut cache)?;
        let z = student.lnet.think(&mut cache, &last)?.detach();
        for i in 0..chunk.len() {
            out.push(z.get(i)?);
        }
    }
    Ok(out)
}

/// V_ψ alone for `cfg.verb_epochs` epochs: language modelling of τ⁺'s words (`texts`)
/// given the student's final latents. Returns each epoch's mean loss.
pub(crate) fn fit_verbalizer(
    student: &LatentVla,
    group: Option<(&Params, AdamW)>,
    items: &[Prepared],
    texts: &[Vec<u32>],
    cfg: &LatentTrainConfig,
    progress: &dyn Progress,
) -> Result<Vec<f64>, PolicyError> {
    let (Some(v), Some((vparams, mut opt))) = (student.verb.as_ref(), group) else {
        return Ok(Vec::new());
    };
    let t = &cfg.train;
    let zs = frozen_latents(student, items).map_err(model_err)?;
    let bs = t.batch_size.max(1);
    let total = items.len().div_ceil(bs) * cfg.verb_epochs;
    let task = progress.task("verbalizer", total as u64);
    let (mut losses, mut step) = (Vec::with_capacity(cfg.verb_epochs), 0usize);
    for epoch in 0..cfg.verb_epochs {
        let mut order: Vec<usize> = (0..items.len()).collect();
        order.shuffle(&mut ChaCha8Rng::seed_from_u64(
            t.seed ^ 0xB0B ^ epoch as u64,
        ));
        let (mut sum, mut n) = (0.0, 0usize);
        for idx in order.chunks(bs) {
            let f = model_err;
            let z = Tensor::stack(&idx.iter().map(|&i| zs[i].clone()).collect::<Vec<_>>(), 0)
                .map_err(f)?;
            let tx: Vec<Vec<u32>> = idx.iter().map(|&i| texts[i].clone()).collect();
            let loss = v.lm_loss(&z, &tx).map_err(f)?;
            let grads = loss.backward().map_err(f)?;
            opt.step(vparams, &grads, t.lr_at(step, total), t.grad_clip)
                .map_err(f)?;
            step += 1;
            sum += f64::from(loss.to_scalar::<f32>().map_err(f)?) * idx.len() as f64;
            n += idx.len();
            task.advance(1);
        }
        losses.push(sum / n.max(1) as f64);
    }
    Ok(losses)
}
