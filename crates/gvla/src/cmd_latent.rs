//! The latent tier on the command line (issue 11): `gvla train latent` (distil the student
//! π_z from a textual reasoner), `gvla score --mode latent` (the scored table's latent
//! columns, merged into a table with the base columns), `gvla train bench-latent`
//! (Table 6 on our data: latency and ADE of every tier, measured in one run) and
//! `gvla explain` (the verbalised reasoning of latent decisions).

use crate::cmd_score;
use crate::cmd_train::{load_split, train_cfg, Common};
use anyhow::Context as _;
use gvla_core::{Horizons, LongTail};
use gvla_data::{split_by_scene, Dataset, Decision};
use gvla_policy::{
    decision_context, LatentTrainConfig, LatentVla, MicroVla, Mode, Policy, ScoreOptions,
    TemplateLabeller,
};
use std::path::{Path, PathBuf};

/// `gvla train latent`: the student from the reasoner checkpoint `teacher`.
pub fn train(c: &Common, teacher: &Path, latents: Option<usize>) -> anyhow::Result<()> {
    let mut cfg = LatentTrainConfig::preset(&c.preset)
        .with_context(|| format!("unknown preset {:?}", c.preset))?;
    cfg = crate::overlay::from_file(cfg, c.config.as_deref())?;
    cfg.train = train_cfg(
        &Common {
            config: None,
            ..c.clone()
        },
        cfg.train,
    )?;
    if let Some(m) = latents {
        cfg.latents = m;
    }
    let (_, train, val) = load_split(c)?;
    let rep = gvla_policy::train_latent(
        &cfg,
        teacher,
        &train,
        &val,
        &TemplateLabeller,
        &c.out,
        &*crate::progress::progress(c.no_progress),
    )?;
    println!("{}", serde_json::to_string_pretty(&rep)?);
    Ok(())
}

/// `gvla score --mode latent`: the student `--policy` over the selected decisions, its
/// columns merged into `--merge` (the table with the base columns), written to `--out`.
pub fn score(
    args: &cmd_score::Args,
    decisions: &[Decision],
    h: &Horizons,
    long_tail: Option<LongTail>,
) -> anyhow::Result<()> {
    let merge = args
        .merge
        .as_ref()
        .context("--mode latent needs --merge TABLE.parquet (the base columns)")?;
    let student = LatentVla::load(Path::new(&args.policy))
        .with_context(|| format!("loading the latent student {}", args.policy))?;
    let mut rows =
        gvla_data::read_scored(merge).with_context(|| format!("reading {}", merge.display()))?;
    let mut opts = ScoreOptions {
        batch: args.batch,
        shard_size: args.shard_size,
        ..ScoreOptions::default()
    };
    opts.decode.max_reasoning_tokens = args.max_reasoning_tokens;
    let mut s = gvla_policy::score_latent(
        &student,
        &mut rows,
        decisions,
        h,
        &opts,
        args.explain_max,
        &*crate::progress::progress(args.no_progress),
    )?;
    if let Some(lt) = long_tail {
        s.set_long_tail(&rows, lt);
    }
    gvla_data::write_scored(&args.out, &rows)
        .with_context(|| format!("writing {}", args.out.display()))?;
    let summary = args.out.with_extension("latent_summary.json");
    gvla_data::write_atomic(&summary, &serde_json::to_vec_pretty(&s)?)
        .with_context(|| format!("writing {}", summary.display()))?;
    println!("{}", serde_json::to_string_pretty(&s)?);
    Ok(())
}

/// Options of `gvla train bench-latent`.
#[derive(clap::Args, Debug, Clone)]
pub struct BenchArgs {
    /// The textual reasoner (teacher) checkpoint.
    #[arg(long)]
    pub teacher: PathBuf,
    /// The latent student checkpoint.
    #[arg(long)]
    pub student: PathBuf,
    /// The base policy π_b: its ADE defines the long tail (ε_90 of the training scenes).
    #[arg(long)]
    pub base: PathBuf,
    /// Decision dataset directory (split by scene as in `gvla train`).
    #[arg(long)]
    pub data: PathBuf,
    /// Timed single calls per tier (validation decisions).
    #[arg(long, default_value_t = 40)]
    pub calls: usize,
    /// Validation decisions whose ADE is measured.
    #[arg(long, default_value_t = 512)]
    pub val_max: usize,
    /// Training decisions whose base ADE fits ε_90 (0 = all).
    #[arg(long, default_value_t = 0)]
    pub train_max: usize,
    #[arg(long, default_value_t = 0.1)]
    pub val_frac: f64,
    #[arg(long, default_value_t = 0)]
    pub split_seed: u64,
    /// Measure ADE and latency on this dataset's decisions (all its scenes, e.g. the
    /// withheld region `de`) instead of `--data`'s validation scenes; the long tail stays
    /// the one fitted on `--data`'s training scenes (one definition in every report).
    #[arg(long)]
    pub eval_data: Option<PathBuf>,
}

/// The decisions a bench measures: `--eval-data`'s (same horizons as `--data`), else
/// `--data`'s validation scenes; at most `--val-max`.
fn bench_decisions(
    a: &BenchArgs,
    h: &gvla_core::Horizons,
    val: Vec<Decision>,
) -> anyhow::Result<Vec<Decision>> {
    let mut out = match &a.eval_data {
        None => val,
        Some(p) => {
            let Dataset { meta, decisions } =
                gvla_data::load_decisions(p).with_context(|| format!("loading {}", p.display()))?;
            anyhow::ensure!(
                meta.horizons == *h,
                "{}: horizons {:?} differ from {}'s {:?}",
                p.display(),
                meta.horizons,
                a.data.display(),
                h
            );
            decisions
        }
    };
    out.truncate(a.val_max.max(1));
    Ok(out)
}

/// `gvla train bench-latent`: latency (same run, interleaved single calls) and ADE of
/// every tier on the validation scenes, the long tail fitted on the training scenes.
pub fn bench(a: &BenchArgs) -> anyhow::Result<()> {
    let Dataset { meta, decisions } = gvla_data::load_decisions(&a.data)
        .with_context(|| format!("loading {}", a.data.display()))?;
    let h = meta.horizons;
    let (mut train, val) = split_by_scene(decisions, a.val_frac, a.split_seed);
    if a.train_max > 0 {
        train.truncate(a.train_max);
    }
    let val = bench_decisions(a, &h, val)?;
    let (base, teacher) = (MicroVla::load(&a.base)?, MicroVla::load(&a.teacher)?);
    let student = LatentVla::load(&a.student)?;
    let long_tail = LongTail::fit(&gvla_policy::base_ades(&base, &train, None)?);
    let val_base = gvla_policy::base_ades(&base, &val, None)?;
    let items: Vec<_> = val
        .iter()
        .map(|d| decision_context(d, &h).map(|c| teacher.prepare(&c)))
        .collect::<Result<_, _>>()?;
    let future: Vec<_> = val.iter().map(|d| d.future.clone()).collect();
    let ade = gvla_policy::eval_tiers(&teacher, &student, &items, &future, &val_base, long_tail)?;
    let ctxs = val
        .iter()
        .take(a.calls)
        .map(|d| decision_context(d, &h))
        .collect::<Result<Vec<_>, _>>()?;
    let m = student.latent_config().latents;
    let lat = gvla_policy::bench_tiers(&teacher, &student, &ctxs, &Default::default(), m)?;
    let examples = explanations(Some(&teacher), &student, &val, &ctxs, 3);
    let out = serde_json::json!({
        "teacher": teacher.info().name, "student": student.info().name,
        "latents": student.latent_config().latents, "ade": ade, "latency": lat,
        "examples": examples,
    });
    println!("{}", serde_json::to_string_pretty(&out)?);
    Ok(())
}

/// The teacher's chain of thought (where given) beside the verbalised latent reasoning,
/// for the first `n` decisions (an error is shown as its message: the report is for people).
fn explanations(
    teacher: Option<&MicroVla>,
    student: &LatentVla,
    val: &[Decision],
    ctxs: &[gvla_core::Context],
    n: usize,
) -> Vec<serde_json::Value> {
    let opts = gvla_policy::DecodeOptions::default();
    val.iter()
        .zip(ctxs)
        .take(n)
        .map(|(d, c)| {
            let textual = teacher.map(|t| {
                t.plan(c, Mode::Slow, &opts)
                    .map(|p| p.reasoning.unwrap_or_default())
                    .unwrap_or_else(|e| e.to_string())
            });
            let latent = student.plan(c, Mode::Slow, &opts);
            serde_json::json!({
                "decision": d.id,
                "latent_ade": latent.ok().and_then(|p| gvla_core::ade(&p.waypoints, &d.future)),
                "teacher": textual,
                "verbalised": student.explain(c).unwrap_or_else(|e| e.to_string()),
            })
        })
        .collect()
}

/// Options of `gvla explain`.
#[derive(clap::Args, Debug, Clone)]
pub struct ExplainArgs {
    /// The latent student checkpoint (with a verbalizer).
    #[arg(long)]
    pub policy: PathBuf,
    /// Decision dataset directory.
    #[arg(long)]
    pub data: PathBuf,
    /// A textual reasoner whose chain of thought is printed beside each explanation.
    #[arg(long)]
    pub teacher: Option<PathBuf>,
    /// Decisions to explain (from the start of the validation scenes).
    #[arg(long, default_value_t = 5)]
    pub max: usize,
    #[arg(long, default_value_t = 0.1)]
    pub val_frac: f64,
    #[arg(long, default_value_t = 0)]
    pub split_seed: u64,
}

/// `gvla explain`: the verbalised reasoning of latent decisions on validation scenes.
pub fn explain(a: &ExplainArgs) -> anyhow::Result<()> {
    let Dataset { meta, decisions } = gvla_data::load_decisions(&a.data)
        .with_context(|| format!("loading {}", a.data.display()))?;
    let (_, mut val) = split_by_scene(decisions, a.val_frac, a.split_seed);
    val.truncate(a.max);
    let student = LatentVla::load(&a.policy)?;
    let teacher = a.teacher.as_deref().map(MicroVla::load).transpose()?;
    let ctxs = val
        .iter()
        .map(|d| decision_context(d, &meta.horizons))
        .collect::<Result<Vec<_>, _>>()?;
    let out = explanations(teacher.as_ref(), &student, &val, &ctxs, a.max);
    println!("{}", serde_json::to_string_pretty(&out)?);
    Ok(())
}
