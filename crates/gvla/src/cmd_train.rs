//! `gvla train base|reasoner|latent|mean`: train the fast base policy π_b, post-train the slow
//! reasoner π_s from it, distil the latent student π_z from that (`cmd_latent`), or fit the
//! mean-trajectory baseline.

use anyhow::Context as _;
use clap::Subcommand;
use gvla_core::Horizons;
use gvla_data::{split_by_scene, Dataset, Decision};
use gvla_policy::{
    train_base, train_reasoner, MeanTrajectory, ReasonerConfig, TemplateLabeller, TrainConfig,
};
use std::path::{Path, PathBuf};

#[derive(clap::Args, Debug, Clone)]
pub struct Args {
    #[command(subcommand)]
    pub cmd: TrainCmd,
}

/// Options shared by every stage.
#[derive(clap::Args, Debug, Clone)]
pub struct Common {
    /// Decision dataset directory (`gvla sim` output).
    #[arg(long)]
    pub data: PathBuf,
    /// Output directory (model, config, tokenizer, codebook, report; `checkpoint/` to resume).
    #[arg(long)]
    pub out: PathBuf,
    /// Size/epochs preset: full, quick (CI) or tiny (tests).
    #[arg(long, default_value = "full", value_parser = ["full", "quick", "tiny"])]
    pub preset: String,
    /// A JSON training config overriding the preset (fields default to the preset's).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Exactly this many epochs (overrides the preset and --config, min_steps included).
    #[arg(long)]
    pub epochs: Option<usize>,
    /// Seed of initialisation and batch order (overrides the preset and --config).
    #[arg(long)]
    pub seed: Option<u64>,
    /// Share of scenes held out for validation (split by a seeded hash of the scene id).
    #[arg(long, default_value_t = 0.1)]
    pub val_frac: f64,
    /// Seed of the scene split (the demo and `gvla score --split` must use the same).
    #[arg(long, default_value_t = 0)]
    pub split_seed: u64,
    /// No progress bars.
    #[arg(long)]
    pub no_progress: bool,
}

#[derive(Subcommand, Debug, Clone)]
pub enum TrainCmd {
    /// Train the fast base policy π_b from scratch.
    Base(Common),
    /// Post-train the slow reasoner π_s from a base checkpoint with chain-of-thought data.
    Reasoner {
        #[command(flatten)]
        common: Common,
        /// The base checkpoint directory.
        #[arg(long)]
        base: PathBuf,
        /// Scored table of the training decisions (base ADE for curation); else the base is run.
        #[arg(long)]
        scored: Option<PathBuf>,
    },
    /// Distil the latent student π_z (Fast-ThinkAct, issue 11) from a reasoner checkpoint.
    Latent {
        #[command(flatten)]
        common: Common,
        /// The textual reasoner (teacher) checkpoint directory.
        #[arg(long)]
        teacher: PathBuf,
        /// M, latent reasoning steps (default: the preset's, 6).
        #[arg(long)]
        latents: Option<usize>,
    },
    /// Benchmark: latency and ADE of every tier (textual, answer-only, latent) in one run.
    BenchLatent(crate::cmd_latent::BenchArgs),
    /// Fit the mean-trajectory baseline (writes a JSON file).
    Mean(Common),
    /// Benchmark: training-step throughput of a preset's network on synthetic batches.
    BenchStep {
        /// Size preset of the benchmarked network: full, quick or tiny.
        #[arg(long, default_value = "full", value_parser = ["full", "quick", "tiny"])]
        preset: String,
        /// Sequences per synthetic batch.
        #[arg(long, default_value_t = 32)]
        batch: usize,
        /// Tokens after the prompt prefix (24 = a fast sequence).
        #[arg(long, default_value_t = 24)]
        tokens: usize,
        /// Timed training steps.
        #[arg(long, default_value_t = 20)]
        steps: usize,
        /// Vocabulary size of the synthetic batches.
        #[arg(long, default_value_t = 400)]
        vocab: usize,
        /// JSON overriding fields of the preset's model config.
        #[arg(long)]
        model: Option<String>,
        /// Gradient shards per step (default: the preset's `grad_shards`; 1 = one forward
        /// over the whole batch).
        #[arg(long)]
        shards: Option<usize>,
    },
    /// Benchmark: single-call latency of a policy, fast and slow, prefill/decode split.
    BenchLatency {
        #[arg(long)]
        policy: String,
        #[arg(long)]
        data: PathBuf,
        #[arg(long, default_value_t = 50)]
        calls: usize,
        /// Skip the slow mode.
        #[arg(long)]
        fast_only: bool,
    },
}

/// The dataset's horizons (its `meta.json`) and its (train, validation) scene split.
pub(crate) fn load_split(c: &Common) -> anyhow::Result<(Horizons, Vec<Decision>, Vec<Decision>)> {
    let Dataset { meta, decisions } = gvla_data::load_decisions(&c.data)
        .with_context(|| format!("loading {}", c.data.display()))?;
    let (train, val) = split_by_scene(decisions, c.val_frac, c.split_seed);
    anyhow::ensure!(
        !train.is_empty() && !val.is_empty(),
        "split left an empty side (val_frac {})",
        c.val_frac
    );
    tracing::info!(train = train.len(), val = val.len(), "scene split");
    Ok((meta.horizons, train, val))
}

fn overlay<T: serde::de::DeserializeOwned + serde::Serialize>(
    base: T,
    path: &Option<PathBuf>,
) -> anyhow::Result<T> {
    crate::overlay::from_file(base, path.as_deref())
}

pub(crate) fn train_cfg(c: &Common, base: TrainConfig) -> anyhow::Result<TrainConfig> {
    let mut cfg = overlay(base, &c.config)?;
    if let Some(e) = c.epochs {
        (cfg.epochs, cfg.min_steps) = (e, 0);
    }
    if let Some(s) = c.seed {
        cfg.seed = s;
    }
    Ok(cfg)
}

pub fn run(args: Args) -> anyhow::Result<()> {
    match args.cmd {
        TrainCmd::Base(c) => {
            let preset = TrainConfig::preset(&c.preset)
                .with_context(|| format!("unknown preset {:?}", c.preset))?;
            let cfg = train_cfg(&c, preset)?;
            let (horizons, train, val) = load_split(&c)?;
            let bars = crate::progress::progress(c.no_progress);
            let rep = train_base(&cfg, &horizons, &train, &val, &c.out, bars.as_ref())?;
            println!("{}", serde_json::to_string_pretty(&rep)?);
        }
        TrainCmd::Reasoner {
            common: c,
            base,
            scored,
        } => reasoner(&c, &base, scored.as_deref())?,
        TrainCmd::Latent {
            common: c,
            teacher,
            latents,
        } => crate::cmd_latent::train(&c, &teacher, latents)?,
        TrainCmd::BenchLatent(a) => crate::cmd_latent::bench(&a)?,
        TrainCmd::Mean(c) => {
            let (horizons, train, _) = load_split(&c)?;
            let m = MeanTrajectory::fit(horizons, &train)?;
            m.save(&c.out)?;
            println!(
                "mean trajectory of {} decisions written to {}",
                train.len(),
                c.out.display()
            );
        }
        TrainCmd::BenchStep {
            preset,
            batch,
            tokens,
            steps,
            vocab,
            model,
            shards,
        } => {
            let train = TrainConfig::preset(&preset)
                .with_context(|| format!("unknown preset {preset:?}"))?;
            let shards = shards.unwrap_or(train.grad_shards);
            let mut cfg = train.model;
            if let Some(m) = model {
                let over = serde_json::from_str(&m).context("--model JSON")?;
                cfg = crate::overlay::apply(&cfg, over).context("--model JSON")?;
            }
            cfg.vocab_size = vocab;
            let b = gvla_policy::bench_train(&cfg, batch, tokens, steps, shards)?;
            println!("{}", serde_json::to_string_pretty(&b)?);
        }
        TrainCmd::BenchLatency {
            policy,
            data,
            calls,
            fast_only,
        } => bench_latency(&policy, &data, calls, fast_only)?,
    }
    Ok(())
}

/// `gvla train reasoner`: π_s post-trained from the base checkpoint `base`.
fn reasoner(c: &Common, base: &Path, scored: Option<&Path>) -> anyhow::Result<()> {
    let mut cfg = ReasonerConfig::preset(&c.preset)
        .with_context(|| format!("unknown preset {:?}", c.preset))?;
    cfg = overlay(cfg, &c.config)?;
    cfg.train = train_cfg(
        &Common {
            config: None,
            ..c.clone()
        },
        cfg.train,
    )?;
    let (_, train, val) = load_split(c)?;
    let rows = match scored {
        Some(p) => {
            Some(gvla_data::read_scored(p).with_context(|| format!("reading {}", p.display()))?)
        }
        None => None,
    };
    let (rep, lt) = train_reasoner(
        &cfg,
        base,
        &train,
        rows.as_deref(),
        &val,
        &TemplateLabeller,
        &c.out,
        &*crate::progress::progress(c.no_progress),
    )?;
    println!(
        "{}",
        serde_json::to_string_pretty(&serde_json::json!({"train": rep, "long_tail": lt}))?
    );
    Ok(())
}

/// `gvla train bench-latency`: measured decision latency of a policy on real decisions.
fn bench_latency(policy: &str, data: &Path, calls: usize, fast_only: bool) -> anyhow::Result<()> {
    let Dataset { meta, decisions } =
        gvla_data::load_decisions(data).with_context(|| format!("loading {}", data.display()))?;
    let ctxs = decisions
        .iter()
        .take(calls)
        .map(|d| gvla_policy::decision_context(d, &meta.horizons))
        .collect::<Result<Vec<_>, _>>()?;
    let p = crate::cmd_policy::load_policy(policy, &meta.horizons)?;
    let b = gvla_policy::bench_latency(
        p.as_ref(),
        &ctxs,
        &gvla_policy::DecodeOptions::default(),
        !fast_only,
    )?;
    println!("{}", serde_json::to_string_pretty(&b)?);
    Ok(())
}
