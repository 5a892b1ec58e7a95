//! `gvla score`: run a policy over a decision dataset and write the scored-decisions
//! table (ADE, latency, embeddings, waypoints, reasoning). Resumable: finished shards are
//! kept in `<out>.parts/` until the table is written. With `--shard k/n` it scores the
//! k-th of n scene-whole slices into the part file `<out>/part-k-of-n.parquet` of the
//! table folder `<out>` (which reads as one table once its n parts are there); a rerun
//! keeps a finished part with the same inputs.

use crate::cmd_policy::load_policy;
use anyhow::Context as _;
use clap::ValueEnum;
use gvla_data::is_val_scene;
use gvla_data::ScoredDecision;
use gvla_policy::{
    merge_slow, run_provenance, score_decisions, score_part, write_summary, PartOutcome, ScoreMode,
    ScoreOptions,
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
    /// `constant-velocity`, a mean-trajectory .json, a micro VLA checkpoint directory, or a
    /// remote engine `openai:URL`, `sglang:URL`, `vllm:URL` (`#CONFIG.json`; docs/engines.md).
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
    /// Output Parquet file; with `--shard`, the table's folder (its part files).
    #[arg(long)]
    pub out: PathBuf,
    /// Score only part k of n deterministic, scene-whole slices (`k/n`, k in 0..n, e.g.
    /// 0/4), into `<out>/part-KKKKK-of-NNNNN.parquet`; run it once per k (on any machines).
    #[arg(long)]
    pub shard: Option<gvla_data::ScenePart>,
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
    /// With `--mode latent`: verbalise the reasoning of at most this many decisions, the
    /// first ones (default: all; the verbalizer is off the action path but costs time).
    #[arg(long)]
    pub explain_max: Option<usize>,
    /// Cap on chain-of-thought tokens of a slow decision.
    #[arg(long, default_value_t = 96)]
    pub max_reasoning_tokens: usize,
    /// Single calls per mode timed for the latency model of batched rows (after one
    /// warm-up call); with `--batch 1` every row carries its own measured times instead.
    #[arg(long, default_value_t = 12, value_parser = crate::bounds::size(0, 10_000))]
    pub calibration_calls: usize,
    /// ε_90 of the training region (the base policy's 90th ADE percentile on its training
    /// scenes, e.g. `epsilon_90` in governor.json): the summary then reports base vs slow
    /// (or latent) ADE on that long tail. Without it the summary has no long-tail figures:
    /// a table alone cannot know the training region's threshold.
    #[arg(long)]
    pub epsilon_90: Option<f64>,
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
    let long_tail = long_tail(&args)?;
    let (horizons, decisions) = selected(&args)?;
    if args.mode == ModeArg::Latent {
        anyhow::ensure!(
            args.shard.is_none(),
            "--shard does not apply to --mode latent"
        );
        return crate::cmd_latent::score(&args, &decisions, &horizons, long_tail);
    }
    let policy = load_policy(&args.policy, &horizons)?;
    let slow = args
        .slow_policy
        .as_deref()
        .map(|s| load_policy(s, &horizons))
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
        calibration_calls: args.calibration_calls,
        ..ScoreOptions::default()
    };
    opts.decode.max_reasoning_tokens = args.max_reasoning_tokens;
    // In slow-only mode the slow policy is the one that runs.
    let (first, second) = match (mode, &slow) {
        (ScoreMode::Slow, Some(s)) => (s.as_ref(), None),
        _ => (policy.as_ref(), slow.as_deref()),
    };
    let progress = crate::progress::progress(args.no_progress);
    let target = (decisions.as_slice(), &horizons, &opts);
    let Some((out, meta, rows, mut summary)) = score(&args, (first, second), target, &*progress)?
    else {
        return Ok(());
    };
    let rows = merged(&args, rows)?;
    if let Some(lt) = long_tail {
        summary.set_long_tail(&rows, lt);
    }
    write_table(&out, &meta, &rows, &summary)
}

/// `--epsilon-90`, checked: the training region's long tail, if given.
pub(crate) fn long_tail(args: &Args) -> anyhow::Result<Option<gvla_core::LongTail>> {
    args.epsilon_90
        .map(|e| {
            anyhow::ensure!(
                e.is_finite() && e >= 0.0,
                "--epsilon-90 {e}: must be a finite ADE in metres, >= 0"
            );
            Ok(gvla_core::LongTail::new(e))
        })
        .transpose()
}

/// What one scoring run produced: the table (or part) path, its metadata, rows, summary.
type Scored = (
    PathBuf,
    gvla_data::ScoredMeta,
    Vec<ScoredDecision>,
    gvla_policy::ScoreSummary,
);

/// Scores the whole selection, or with `--shard` its part; `None` where a finished part
/// with the same inputs was kept.
fn score(
    args: &Args,
    (first, second): (&dyn gvla_policy::Policy, Option<&dyn gvla_policy::Policy>),
    (decisions, horizons, opts): (&[gvla_data::Decision], &gvla_core::Horizons, &ScoreOptions),
    progress: &dyn gvla_core::Progress,
) -> anyhow::Result<Option<Scored>> {
    Ok(Some(match args.shard {
        Some(part) => {
            std::fs::create_dir_all(&args.out)
                .with_context(|| format!("creating {}", args.out.display()))?;
            if args.fresh {
                remove_part(&args.out.join(part.file_name()))?;
            }
            gvla_data::remove_stale_temps(&args.out)?;
            let h = horizons;
            match score_part(first, second, decisions, h, opts, part, &args.out, progress)? {
                PartOutcome::Kept { path } => {
                    println!(
                        "part {part} already scored with these inputs: {}",
                        path.display()
                    );
                    return Ok(None);
                }
                PartOutcome::Scored {
                    path,
                    meta,
                    rows,
                    summary,
                } => (path, meta, rows, summary),
            }
        }
        None => {
            let parts = PathBuf::from(format!("{}.parts", args.out.display()));
            if args.fresh && parts.exists() {
                std::fs::remove_dir_all(&parts)
                    .with_context(|| format!("removing {}", parts.display()))?;
            }
            // Temp files a killed run left beside the table (the shards' are cleaned on resume).
            let out_dir = args.out.parent().filter(|d| !d.as_os_str().is_empty());
            gvla_data::remove_stale_temps(out_dir.unwrap_or(std::path::Path::new(".")))?;
            anyhow::ensure!(!decisions.is_empty(), "no decisions to score");
            let meta = run_provenance(first, second, decisions, horizons, opts)?.table_meta(None);
            let (rows, summary) = score_decisions(
                first,
                second,
                decisions,
                horizons,
                opts,
                Some(&parts),
                progress,
            )?;
            (args.out.clone(), meta, rows, summary)
        }
    }))
}

/// The decisions `args` select (split side, `--max`), and their dataset's horizons.
fn selected(args: &Args) -> anyhow::Result<(gvla_core::Horizons, Vec<gvla_data::Decision>)> {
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
    Ok((meta.horizons, decisions))
}

/// `--fresh` with `--shard`: the earlier part file at `out` and its shards are discarded.
fn remove_part(out: &std::path::Path) -> anyhow::Result<()> {
    let parts = PathBuf::from(format!("{}.parts", out.display()));
    if parts.exists() {
        std::fs::remove_dir_all(&parts).with_context(|| format!("removing {}", parts.display()))?;
    }
    if out.is_file() {
        std::fs::remove_file(out).with_context(|| format!("removing {}", out.display()))?;
    }
    Ok(())
}

/// With `--merge`: the fast table's rows of these decisions, with the slow columns of `rows`.
fn merged(args: &Args, rows: Vec<ScoredDecision>) -> anyhow::Result<Vec<ScoredDecision>> {
    let Some(m) = &args.merge else {
        return Ok(rows);
    };
    let mut fast = gvla_data::read_scored(m).with_context(|| format!("reading {}", m.display()))?;
    let keep: std::collections::HashSet<&str> =
        rows.iter().map(|r| r.decision_id.as_str()).collect();
    fast.retain(|r| keep.contains(r.decision_id.as_str()));
    merge_slow(&mut fast, &rows)?;
    Ok(fast)
}

/// Writes the table (or part) with its metadata and summary, then drops its shards.
fn write_table(
    out: &std::path::Path,
    meta: &gvla_data::ScoredMeta,
    rows: &[ScoredDecision],
    summary: &gvla_policy::ScoreSummary,
) -> anyhow::Result<()> {
    gvla_data::write_scored_with_meta(out, rows, meta)
        .with_context(|| format!("writing {}", out.display()))?;
    write_summary(&out.with_extension("summary.json"), summary)?;
    let parts = PathBuf::from(format!("{}.parts", out.display()));
    if parts.exists() {
        std::fs::remove_dir_all(&parts).with_context(|| format!("removing {}", parts.display()))?;
    }
    println!("{}", serde_json::to_string_pretty(summary)?);
    report_parse_rate("fast", summary.fast_parse_rate, "the constant-velocity plan of the \
         history (the fast-fallback rule), so their base columns measure that extrapolation, not the \
         policy (its embedding is still the policy's h_last)");
    report_parse_rate(
        "slow",
        summary.slow_parse_rate,
        "the base plan, so their slow columns \
         measure the fallback, not the reasoner",
    );
    Ok(())
}

/// Below this share of parsed outputs a mode's columns mostly hold its fallback.
const MIN_PARSE_RATE: f64 = 0.9;

/// Prints one mode's parse rate; warns loudly (log and stderr) below 90%, saying what the
/// other rows hold instead (`instead`).
fn report_parse_rate(mode: &str, rate: Option<f64>, instead: &str) {
    let Some(rate) = rate else { return };
    println!("{mode} outputs parsed: {:.1}%", rate * 100.0);
    if rate < MIN_PARSE_RATE {
        let msg = format!(
            "only {:.1}% of the {mode} outputs parsed (< {:.0}%): the other rows fall back to \
             {instead}",
            rate * 100.0,
            MIN_PARSE_RATE * 100.0
        );
        tracing::warn!("{msg}");
        eprintln!("WARNING: {msg}");
    }
}
