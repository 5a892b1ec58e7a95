//! `gvla score`: run a policy over a decision dataset and write the scored-decisions
//! table (ADE, latency, embeddings, waypoints, reasoning). Resumable: finished shards are
//! kept in `<out>.parts/` until the table is written.

use anyhow::Context as _;
use clap::ValueEnum;
use gvla_data::is_val_scene;
use gvla_policy::{
    load_policy, merge_slow, score_decisions, write_summary, ScoreMode, ScoreOptions,
};
use std::path::PathBuf;

#[derive(ValueEnum, Debug, Clone, Copy, PartialEq, Eq)]
pub enum ModeArg {
    /// Base columns (π_b under l_b).
    Fast,
    /// Slow columns (π_s under l_s), merged into the table given by `--merge`.
    Slow,
    /// Base and slow columns in one run.
    Both,
    /// Latent columns (the student π_z at `--policy`), merged into the table given by `--merge`.
    Latent,
}

#[derive(ValueEnum, Debug, Clone, Copy, PartialEq, Eq)]
pub enum SplitArg {
    All,
    Train,
    Val,
}

#[derive(clap::Args, Debug, Clone)]
pub struct Args {
    /// `constant-velocity`, a mean-trajectory .json, or a micro VLA checkpoint directory.
    #[arg(long)]
    pub policy: String,
    /// Separate slow weights (θ_b ≠ θ_s); default: `--policy` answers l_s too.
    #[arg(long)]
    pub slow_policy: Option<String>,
    /// Which columns to compute: fast (π_b), slow (π_s, with --merge), both, or latent (π_z, with --merge).
    #[arg(long, value_enum, default_value = "fast")]
    pub mode: ModeArg,
    /// Decision dataset directory.
    #[arg(long)]
    pub data: PathBuf,
    /// Output Parquet file.
    #[arg(long)]
    pub out: PathBuf,
    /// With `--mode slow`: the fast table whose rows receive the slow columns.
    #[arg(long)]
    pub merge: Option<PathBuf>,
    /// Decisions per forward batch (1 = every row carries its own measured wall times).
    #[arg(long, default_value_t = 32)]
    pub batch: usize,
    /// Score only one side of the scene split used in training.
    #[arg(long, value_enum, default_value = "all")]
    pub split: SplitArg,
    /// Share of scenes in the validation side of --split (as in `gvla train`).
    #[arg(long, default_value_t = 0.1)]
    pub val_frac: f64,
    /// Seed of the scene split (as in `gvla train`).
    #[arg(long, default_value_t = 0)]
    pub split_seed: u64,
    /// Score at most this many decisions (0 = all).
    #[arg(long, default_value_t = 0)]
    pub max: usize,
    /// Cap on chain-of-thought tokens of a slow decision.
    #[arg(long, default_value_t = 96)]
    pub max_reasoning_tokens: usize,
    /// No progress bars.
    #[arg(long)]
    pub no_progress: bool,
    /// Decisions per resumable shard (`<out>.parts/shard-*.parquet`): a killed run loses at
    /// most one shard of work.
    #[arg(long, default_value_t = 1024, value_parser = crate::bounds::size(1, 1 << 24))]
    pub shard_size: usize,
    /// Discard the finished shards of an earlier, interrupted run (`<out>.parts/`) and
    /// start over; without it they are resumed if their inputs match, else refused.
    #[arg(long)]
    pub fresh: bool,
}

pub fn run(args: Args) -> anyhow::Result<()> {
    anyhow::ensure!(
        args.mode != ModeArg::Slow || args.merge.is_some(),
        "--mode slow needs --merge FAST.parquet (the base columns), or use --mode both"
    );
    let gvla_data::Dataset {
        meta,
        mut decisions,
    } = gvla_data::load_decisions(&args.data)
        .with_context(|| format!("loading {}", args.data.display()))?;
    decisions.retain(|d| match args.split {
        SplitArg::All => true,
        SplitArg::Val => is_val_scene(&d.scene_id, args.val_frac, args.split_seed),
        SplitArg::Train => !is_val_scene(&d.scene_id, args.val_frac, args.split_seed),
    });
    if args.max > 0 {
        decisions.truncate(args.max);
    }
    if args.mode == ModeArg::Latent {
        return crate::cmd_latent::score(&args, &decisions, &meta.horizons);
    }
    let policy = load_policy(&args.policy, &meta.horizons)?;
    let slow = args
        .slow_policy
        .as_deref()
        .map(|s| load_policy(s, &meta.horizons))
        .transpose()?;
    let mode = match args.mode {
        ModeArg::Fast => ScoreMode::Fast,
        ModeArg::Slow => ScoreMode::Slow,
        ModeArg::Both => ScoreMode::Both,
        ModeArg::Latent => anyhow::bail!("--mode latent is scored by cmd_latent::score"),
    };
    let mut opts = ScoreOptions {
        mode,
        batch: args.batch,
        shard_size: args.shard_size,
        ..ScoreOptions::default()
    };
    opts.decode.max_reasoning_tokens = args.max_reasoning_tokens;
    let parts = PathBuf::from(format!("{}.parts", args.out.display()));
    if args.fresh && parts.exists() {
        std::fs::remove_dir_all(&parts).with_context(|| format!("removing {}", parts.display()))?;
    }
    // Temp files a killed run left beside the table (the shards' are cleaned on resume).
    let out_dir = args.out.parent().filter(|d| !d.as_os_str().is_empty());
    gvla_data::remove_stale_temps(out_dir.unwrap_or(std::path::Path::new(".")))?;
    // In slow-only mode the slow policy is the one that runs.
    let (first, second) = match (mode, &slow) {
        (ScoreMode::Slow, Some(s)) => (s.as_ref(), None),
        _ => (policy.as_ref(), slow.as_deref()),
    };
    let (mut rows, summary) = score_decisions(
        first,
        second,
        &decisions,
        &meta.horizons,
        &opts,
        Some(&parts),
        &*crate::progress::progress(args.no_progress),
    )?;
    if let Some(m) = &args.merge {
        let mut fast =
            gvla_data::read_scored(m).with_context(|| format!("reading {}", m.display()))?;
        let keep: std::collections::HashSet<&str> =
            rows.iter().map(|r| r.decision_id.as_str()).collect();
        fast.retain(|r| keep.contains(r.decision_id.as_str()));
        merge_slow(&mut fast, &rows)?;
        rows = fast;
    }
    gvla_data::write_scored(&args.out, &rows)
        .with_context(|| format!("writing {}", args.out.display()))?;
    write_summary(&args.out.with_extension("summary.json"), &summary)?;
    std::fs::remove_dir_all(&parts).with_context(|| format!("removing {}", parts.display()))?;
    println!("{}", serde_json::to_string_pretty(&summary)?);
    report_parse_rate(summary.slow_parse_rate);
    Ok(())
}

/// Below this share of parsed slow outputs the slow columns mostly hold the fallback.
const MIN_PARSE_RATE: f64 = 0.9;

/// Prints the slow policy's parse rate; warns loudly (log and stderr) below 90%.
fn report_parse_rate(rate: Option<f64>) {
    let Some(rate) = rate else { return };
    println!("slow outputs parsed: {:.1}%", rate * 100.0);
    if rate < MIN_PARSE_RATE {
        let msg = format!(
            "only {:.1}% of the slow policy's outputs parsed (< {:.0}%): the other rows fall back \
             to the base plan, so their slow columns measure the fallback, not the reasoner",
            rate * 100.0,
            MIN_PARSE_RATE * 100.0
        );
        tracing::warn!("{msg}");
        eprintln!("WARNING: {msg}");
    }
}
