//! `train_latent`: the student π_z distilled from the textual reasoner (Algorithm 1 without
//! the teacher's GRPO update): initialised from the teacher's weights, trained on
//! L_ans + λ_d·L_distill + λ_v·L_lm, then (where `pref_weight` > 0) for its last
//! `pref_epochs()` epochs on L_ans + λ_d·L_distill + λ_p·L_pref with V_ψ frozen, where
//!
//! - **L_ans** is the mean Euclidean waypoint error in metres of the parallel readout
//!   (the ADE itself, smoothed at 0),
//! - **L_distill** is the mean squared difference between the student's final hidden
//!   state at `ACT` (after its M latents) and the teacher's at `ACT` on τ⁺ (`teacher`), and
//! - **L_lm** is the verbalizer's language-modelling loss on τ⁺ given the latents (the
//!   supplement's warm-up of V_ψ; its gradient also shapes the latents). V_ψ then trains
//!   alone on the final, frozen latents (`optim::fit_verbalizer`);
//! - **L_pref** is L_verb's preference term (Eq. 4, `Verbalizer::preference_loss`): τ⁺ over
//!   τ⁻ (the best / worst parsed rollout by ADE) under the frozen V_ψ, on the decisions that
//!   have a τ⁻; only the student moves.
//!
//! Seeded (init of the tier's parameters, batch order, rollouts) and deterministic.

use crate::api::{model_err, DecodeOptions, PolicyError};
use crate::inputs::{batch_tensors, Prepared};
use crate::latent::config::{LatentConfig, LatentTrainConfig, LATENT_FILE};
use crate::latent::net::{cv_tensor, LatentNet};
use crate::latent::optim::{fit_verbalizer, Optim};
use crate::latent::policy::LatentVla;
use crate::latent::teacher::{teacher_targets, TeacherStats};
use crate::latent::verbalizer::{Verbalizer, VERBALIZER_FILE};
use crate::model::net::{KvCache, ModelConfig};
use crate::model::params::Params;
use crate::tokens::cot::CotLabeller;
use crate::train::base::check_nonempty;
use crate::train::checkpoint::write_json;
use crate::train::examples::prepare_decisions;
use crate::vla::card::{CardData, ModelCard};
use crate::vla::micro_vla::{
    write_model_files, MicroVla, CODEBOOK_FILE, POLICY_FILE, WEIGHTS_FILE,
};
use candle_core::{Device, Tensor};
use gvla_core::{Progress, Waypoint};
use gvla_data::Decision;
use rand::seq::SliceRandom;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use std::path::Path;
use std::time::Instant;

/// One epoch of the student.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct LatentEpoch {
    pub epoch: usize,
    /// Mean L_ans (metres) and L_distill over the epoch's batches.
    pub loss_ans: f64,
    pub loss_distill: f64,
    /// Mean LM loss of the verbalizer on τ⁺ (0 without one); in a preference epoch, the
    /// mean preference term L_pref instead.
    #[serde(default)]
    pub loss_verb: f64,
    /// Whether this epoch was of the preference phase (V_ψ frozen, L_pref).
    #[serde(default)]
    pub preference: bool,
    /// Latent-tier validation ADE, metres.
    pub val_ade: f64,
    pub seconds: f64,
    pub samples_per_s: f64,
}

/// What a student run produced; saved as `train_report.json`.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct LatentTrainReport {
    pub latents: usize,
    pub queries: usize,
    pub params: usize,
    pub train_decisions: usize,
    pub val_decisions: usize,
    pub teacher: TeacherStats,
    pub epochs: Vec<LatentEpoch>,
    pub final_val_ade: f64,
    /// V_ψ's mean LM loss per epoch of its own phase (after the student).
    #[serde(default)]
    pub verbalizer_losses: Vec<f64>,
    /// Share of validation decisions whose verbalised reasoning parsed (ended in time).
    #[serde(default)]
    pub val_verbalizer_parse_rate: Option<f64>,
    pub total_s: f64,
}

/// Std per step and axis of the residual future − constant velocity (floor 5 cm).
fn readout_scale(items: &[Prepared], future: &[Vec<Waypoint>], k: usize) -> Vec<[f64; 2]> {
    let mut acc = vec![[0.0f64; 4]; k];
    for (it, f) in items.iter().zip(future) {
        let cv = crate::baselines::constant_velocity(&it.raw_history, k);
        for (j, (c, w)) in cv.iter().zip(f).enumerate() {
            let (rx, ry) = (w.dx - c.dx, w.dy - c.dy);
            acc[j][0] += rx;
            acc[j][1] += rx * rx;
            acc[j][2] += ry;
            acc[j][3] += ry * ry;
        }
    }
    let n = items.len().max(1) as f64;
    let sd = |s: f64, s2: f64| ((s2 / n - (s / n).powi(2)).max(0.0)).sqrt().max(0.05);
    acc.iter()
        .map(|a| [sd(a[0], a[1]), sd(a[2], a[3])])
        .collect()
}

/// The student's parameters: the tier's seeded init, then the teacher's backbone weights,
/// and `in_proj` a scaled identity — a fed-back state (layer-normed, norm ≈ √d·gain)
/// enters at the norm of a token embedding, as a word of the teacher's chain of thought would.
fn init_params(
    teacher_dir: &Path,
    model: &ModelConfig,
    lcfg: &LatentConfig,
    seed: u64,
) -> Result<Params, PolicyError> {
    let mut specs = model.param_specs();
    specs.extend(lcfg.param_specs(model));
    let params = Params::init(&specs, seed, &Device::Cpu).map_err(model_err)?;
    let teacher = Params::load(
        &teacher_dir.join(WEIGHTS_FILE),
        &model.param_specs(),
        &Device::Cpu,
    )?;
    let set = |name: &str, t: &Tensor| -> Result<(), PolicyError> {
        params
            .vars()
            .get(name)
            .ok_or_else(|| PolicyError::Model(format!("missing parameter {name}")))?
            .set(t)
            .map_err(model_err)
    };
    for (name, v) in teacher.vars() {
        set(name, v.as_tensor())?;
    }
    let f = model_err;
    let tok = teacher.get("tok_embed.weight").map_err(f)?;
    let tok_norm = tok
        .sqr()
        .and_then(|t| t.sum_keepdim(1))
        .and_then(|t| t.sqrt())
        .and_then(|t| t.mean_all())
        .and_then(|t| t.to_scalar::<f32>())
        .map_err(f)?;
    let gain = teacher.get("ln_f.weight").map_err(f)?;
    let gain_rms = gain
        .sqr()
        .and_then(|t| t.mean_all())
        .and_then(|t| t.to_scalar::<f32>())
        .map_err(f)?
        .sqrt();
    let d = model.d_model;
    let s = tok_norm / ((d as f32).sqrt() * gain_rms.max(1e-3));
    let eye = Tensor::eye(d, candle_core::DType::F32, &Device::Cpu)
        .and_then(|t| t * s as f64)
        .map_err(f)?;
    set("latent.in_proj", &eye)?;
    Ok(params)
}

/// Everything one epoch reads.
struct Epoch<'a> {
    lnet: &'a LatentNet,
    items: &'a [Prepared],
    future: &'a [Vec<Waypoint>],
    answer: &'a [Vec<f32>],
    /// V_ψ (where trained) and τ⁺'s word tokens per decision, its target; τ⁻'s where
    /// a decision has one (the preference term's).
    verb: Option<&'a Verbalizer>,
    texts: &'a [Vec<u32>],
    neg_texts: &'a [Option<Vec<u32>>],
    cfg: &'a LatentTrainConfig,
    total_steps: usize,
}

/// The preference term over the rows of `idx` that have a τ⁻ (zero where none does).
fn pref_loss(
    e: &Epoch<'_>,
    v: &Verbalizer,
    z: &Tensor,
    idx: &[usize],
) -> candle_core::Result<Tensor> {
    let rows: Vec<usize> = (0..idx.len())
        .filter(|&j| e.neg_texts[idx[j]].is_some())
        .collect();
    if rows.is_empty() {
        return Tensor::new(0f32, &Device::Cpu);
    }
    let sel: Vec<u32> = rows.iter().map(|&j| j as u32).collect();
    let z = z.index_select(&Tensor::from_vec(sel, rows.len(), &Device::Cpu)?, 0)?;
    let pos: Vec<Vec<u32>> = rows.iter().map(|&j| e.texts[idx[j]].clone()).collect();
    let neg: Vec<Vec<u32>> = rows
        .iter()
        .map(|&j| e.neg_texts[idx[j]].clone().unwrap_or_default())
        .collect();
    v.preference_loss(&z, &pos, &neg, e.cfg.pref_beta)
}

/// L_ans, L_distill and V_ψ's LM loss (zero without one; the preference term where `pref`)
/// of one batch, graph kept.
fn batch_loss(
    e: &Epoch<'_>,
    idx: &[usize],
    pref: bool,
) -> candle_core::Result<(Tensor, Tensor, Tensor)> {
    let refs: Vec<&Prepared> = idx.iter().map(|&i| &e.items[i]).collect();
    let (b, k) = (idx.len(), e.lnet.cfg.queries);
    let (patches, history) = batch_tensors(&refs, e.lnet.net.config(), &Device::Cpu)?;
    let mut cache = KvCache::default();
    let last = e.lnet.prefill_slow(&patches, &history, &mut cache)?;
    let z = e.lnet.think(&mut cache, &last)?;
    let r = e.lnet.read(&mut cache, b)?;
    let pred = (cv_tensor(&refs, k)? + &r.residual)?;
    let truth: Vec<f32> = idx
        .iter()
        .flat_map(|&i| e.future[i].iter().take(k))
        .flat_map(|w| [w.dx as f32, w.dy as f32])
        .collect();
    let truth = Tensor::from_vec(truth, (b, k, 2), &Device::Cpu)?;
    let l_ans = ((pred - truth)?.sqr()?.sum_keepdim(2)? + 1e-4)?
        .sqrt()?
        .mean_all()?;
    let d = e.lnet.net.config().d_model;
    let target: Vec<f32> = idx.iter().flat_map(|&i| e.answer[i].clone()).collect();
    let target = Tensor::from_vec(target, (b, d), &Device::Cpu)?;
    let l_distill = (r.answer - target)?.sqr()?.mean_all()?;
    let l_verb = match e.verb {
        Some(v) if pref => pref_loss(e, v, &z, idx)?,
        Some(v) => {
            let texts: Vec<Vec<u32>> = idx.iter().map(|&i| e.texts[i].clone()).collect();
            v.lm_loss(&z, &texts)?
        }
        None => Tensor::new(0f32, &Device::Cpu)?,
    };
    Ok((l_ans, l_distill, l_verb))
}

/// Mean losses of one epoch and the samples it saw.
struct EpochLoss {
    ans: f64,
    distill: f64,
    verb: f64,
    seen: usize,
}

/// One pass in this epoch's seeded order (`pref`: of the preference phase, V_ψ frozen).
fn train_epoch(
    e: &Epoch<'_>,
    opt: &mut Optim<'_>,
    (epoch, pref): (usize, bool),
    progress: &dyn Progress,
) -> Result<EpochLoss, PolicyError> {
    let t = &e.cfg.train;
    let bs = t.batch_size.max(1);
    let mut order: Vec<usize> = (0..e.items.len()).collect();
    order.shuffle(&mut ChaCha8Rng::seed_from_u64(
        t.seed ^ ((epoch as u64 + 1) * 0x9E37_79B9),
    ));
    let task = progress.task(
        &format!("latent epoch {}/{}", epoch + 1, t.epochs),
        order.len().div_ceil(bs) as u64,
    );
    let (mut sa, mut sd, mut sv, mut seen) = (0.0, 0.0, 0.0, 0usize);
    for idx in order.chunks(bs) {
        let (la, ld, lv) = batch_loss(e, idx, pref).map_err(model_err)?;
        let f = |r: candle_core::Result<Tensor>| r.map_err(model_err);
        let loss = f(&la + f(&ld * e.cfg.distill_weight)?)?;
        let lambda_v = if pref {
            e.cfg.pref_weight
        } else {
            e.cfg.verb_weight
        };
        let loss = f(&loss + f(&lv * lambda_v)?)?;
        let grads = loss.backward().map_err(model_err)?;
        let lr = t.lr_at(opt.steps(), e.total_steps);
        opt.step(&grads, lr, t.grad_clip, !pref)?;
        let scalar = |t: &Tensor| t.to_scalar::<f32>().map(f64::from).map_err(model_err);
        let (a, d, v) = (scalar(&la)?, scalar(&ld)?, scalar(&lv)?);
        sa += a * idx.len() as f64;
        sd += d * idx.len() as f64;
        sv += v * idx.len() as f64;
        seen += idx.len();
        task.set_message(&format!(
            "L_ans {a:.3} m, L_distill {d:.4}, L_verb {v:.3}, lr {lr:.1e}"
        ));
        task.advance(1);
    }
    let n = seen.max(1) as f64;
    Ok(EpochLoss {
        ans: sa / n,
        distill: sd / n,
        verb: sv / n,
        seen,
    })
}

/// Mean latent-tier ADE over `items` (an unparseable readout counts as an error).
pub(crate) fn latent_val_ade(
    student: &LatentVla,
    items: &[Prepared],
    future: &[Vec<Waypoint>],
) -> Result<f64, PolicyError> {
    let mut sum = 0.0;
    for (chunk, fut) in items.chunks(64).zip(future.chunks(64)) {
        let refs: Vec<&Prepared> = chunk.iter().collect();
        let g = student.latent_batch(&refs, &DecodeOptions::default())?;
        for (p, f) in g.plans.iter().zip(fut) {
            let w = p.as_ref().ok_or_else(|| PolicyError::Unparseable {
                reason: "the latent readout is not finite".into(),
                text: String::new(),
            })?;
            sum += gvla_core::ade(w, f).unwrap_or(f64::NAN);
        }
    }
    Ok(sum / items.len().max(1) as f64)
}

/// The preprocessed training and validation decisions.
struct Data {
    items: Vec<Prepared>,
    val_items: Vec<Prepared>,
    future: Vec<Vec<Waypoint>>,
    val_future: Vec<Vec<Waypoint>>,
}

impl Data {
    fn prepare(
        train: &[Decision],
        val: &[Decision],
        model: &ModelConfig,
        horizons: &gvla_core::Horizons,
    ) -> Result<Self, PolicyError> {
        Ok(Self {
            items: prepare_decisions(train, model, horizons)?,
            val_items: prepare_decisions(val, model, horizons)?,
            future: train.iter().map(|d| d.future.clone()).collect(),
            val_future: val.iter().map(|d| d.future.clone()).collect(),
        })
    }
}

/// The student on `params` (the teacher's files, stage `latent`).
fn student_of(
    teacher: &MicroVla,
    lcfg: &LatentConfig,
    params: &Params,
    vparams: Option<&Params>,
) -> Result<LatentVla, PolicyError> {
    let mut meta = teacher.meta().clone();
    meta.stage = "latent".into();
    meta.trained_slow = true;
    let vla = MicroVla::from_parts(
        teacher.config().clone(),
        params,
        teacher.tok.clone(),
        teacher.book.clone(),
        meta,
    )?;
    LatentVla::from_parts(vla, lcfg, params, vparams)
}

/// Share of `items` whose verbalised reasoning ends within the cap (`None`: no verbalizer).
fn verbalizer_parse_rate(s: &LatentVla, items: &[Prepared]) -> Result<Option<f64>, PolicyError> {
    if s.verb.is_none() || items.is_empty() {
        return Ok(None);
    }
    let mut ok = 0usize;
    for chunk in items.chunks(64) {
        let refs: Vec<&Prepared> = chunk.iter().collect();
        ok += s.explain_items(&refs)?.iter().filter(|t| t.is_ok()).count();
    }
    Ok(Some(ok as f64 / items.len() as f64))
}

/// τ⁺'s and (where there is one) τ⁻'s word tokens per decision.
type Texts = (Vec<Vec<u32>>, Vec<Option<Vec<u32>>>);

fn encode_targets(teacher: &MicroVla, t: &crate::latent::teacher::TeacherTargets) -> Texts {
    let enc = |c: &String| teacher.tok.encode_text(c);
    (
        t.cot.iter().map(enc).collect(),
        t.cot_neg.iter().map(|c| c.as_ref().map(enc)).collect(),
    )
}

/// The teacher, checked to be a trained reasoner.
fn load_teacher(dir: &Path) -> Result<MicroVla, PolicyError> {
    let t = MicroVla::load(dir)?;
    if !t.meta().trained_slow {
        return Err(PolicyError::Input(format!(
            "teacher {}: not a reasoner checkpoint (trained_slow is false)",
            dir.display()
        )));
    }
    Ok(t)
}

/// Distils the student from the textual reasoner at `teacher_dir` (module doc) and writes
/// a loadable student directory to `out`: the micro-VLA files (weights with the `latent.*`
/// tensors), `latent.json`, `train_config.json` and `train_report.json`.
pub fn train_latent(
    cfg: &LatentTrainConfig,
    teacher_dir: &Path,
    train: &[Decision],
    val: &[Decision],
    labeller: &dyn CotLabeller,
    out: &Path,
    progress: &dyn Progress,
) -> Result<LatentTrainReport, PolicyError> {
    check_nonempty("training set", train)?;
    check_nonempty("validation set", val)?;
    cfg.check_whole_batches()?;
    let t0 = Instant::now();
    let teacher = load_teacher(teacher_dir)?;
    let model = teacher.config().clone();
    let horizons = teacher.meta().horizons.clone();
    let train = cfg.train.capped(train);
    let resolved = LatentTrainConfig {
        train: cfg.train.resolved(train.len()),
        ..cfg.clone()
    };
    let (cfg, tc) = (&resolved, &resolved.train);
    let val = &val[..val.len().min(tc.val_max.max(1))];
    let data = Data::prepare(train, val, &model, &horizons)?;
    let (items, future) = (&data.items, &data.future);
    let k = horizons.future_steps;
    let lcfg = LatentConfig {
        latents: cfg.latents,
        queries: k,
        readout_scale: readout_scale(items, future, k),
        verbalizer: cfg.verbalizer.clone(),
    };
    lcfg.validate(&model).map_err(PolicyError::Input)?;
    let targets = teacher_targets(&teacher, train, items, cfg, labeller, progress)?;
    tracing::info!(stats = ?targets.stats, "tau+ of the training decisions");
    let (texts, neg_texts) = encode_targets(&teacher, &targets);
    let params = init_params(teacher_dir, &model, &lcfg, tc.seed)?;
    let mut report = LatentTrainReport {
        latents: lcfg.latents,
        queries: k,
        params: params.num_params(),
        train_decisions: train.len(),
        val_decisions: val.len(),
        teacher: targets.stats.clone(),
        ..LatentTrainReport::default()
    };
    let vparams = lcfg
        .verbalizer_specs(&model)
        .map(|s| Params::init(&s, tc.seed ^ 0x7E4B, &Device::Cpu))
        .transpose()
        .map_err(model_err)?;
    let lnet = LatentNet::new(&model, &lcfg, &params).map_err(model_err)?;
    let student = student_of(&teacher, &lcfg, &params, vparams.as_ref())?;
    let mut opt = Optim::new(&params, vparams.as_ref(), tc.weight_decay)?;
    let e = Epoch {
        lnet: &lnet,
        items,
        future,
        answer: &targets.answer,
        verb: student.verb.as_ref(),
        texts: &texts,
        neg_texts: &neg_texts,
        cfg,
        total_steps: items.len().div_ceil(tc.batch_size.max(1)) * tc.epochs,
    };
    fit(&e, &mut opt, &student, &data, &mut report, progress)?;
    report.verbalizer_losses =
        fit_verbalizer(&student, opt.into_verb(), items, &texts, cfg, progress)?;
    report.val_verbalizer_parse_rate = verbalizer_parse_rate(&student, &data.val_items)?;
    report.total_s = t0.elapsed().as_secs_f64();
    let h = &student.vla.meta().horizons;
    let data = CardData::pair(train, val, h)?;
    save_student(out, &student, (&params, vparams.as_ref()), cfg, &report)?;
    ModelCard::of_latent(&report, &cfg.train.preset, data).write(out)?;
    Ok(report)
}

/// The epochs: one pass each, then the student's validation ADE.
fn fit(
    e: &Epoch<'_>,
    opt: &mut Optim<'_>,
    student: &LatentVla,
    data: &Data,
    report: &mut LatentTrainReport,
    progress: &dyn Progress,
) -> Result<(), PolicyError> {
    let tc = &e.cfg.train;
    let pref_from = tc.epochs.saturating_sub(e.cfg.pref_epochs());
    for epoch in 0..tc.epochs {
        let t = Instant::now();
        let pref = epoch >= pref_from && e.cfg.pref_epochs() > 0;
        let l = train_epoch(e, opt, (epoch, pref), progress)?;
        let train_s = t.elapsed().as_secs_f64();
        let val_ade = latent_val_ade(student, &data.val_items, &data.val_future)?;
        tracing::info!(
            "latent epoch {}/{}: L_ans {:.3} m, L_distill {:.4}, L_verb {:.3}, val ADE {val_ade:.3} m, {:.0} s",
            epoch + 1,
            tc.epochs,
            l.ans,
            l.distill,
            l.verb,
            t.elapsed().as_secs_f64()
        );
        report.epochs.push(LatentEpoch {
            epoch: epoch + 1,
            loss_ans: l.ans,
            loss_distill: l.distill,
            loss_verb: l.verb,
            preference: pref,
            val_ade,
            seconds: t.elapsed().as_secs_f64(),
            samples_per_s: l.seen as f64 / train_s.max(1e-9),
        });
        report.final_val_ade = val_ade;
    }
    Ok(())
}

/// Writes the student directory (weights last, so a partial write is not loadable).
fn save_student(
    dir: &Path,
    s: &LatentVla,
    (params, vparams): (&Params, Option<&Params>),
    cfg: &LatentTrainConfig,
    report: &LatentTrainReport,
) -> Result<(), PolicyError> {
    let v = &s.vla;
    write_model_files(dir, v.config(), v.tokenizer())?;
    write_json(&dir.join(CODEBOOK_FILE), v.codebook())?;
    write_json(&dir.join(POLICY_FILE), v.meta())?;
    write_json(&dir.join(LATENT_FILE), s.latent_config())?;
    write_json(&dir.join("train_config.json"), cfg)?;
    write_json(&dir.join("train_report.json"), report)?;
    if let Some(v) = vparams {
        v.save(&dir.join(VERBALIZER_FILE))?;
    }
    params.save(&dir.join(WEIGHTS_FILE))
}
