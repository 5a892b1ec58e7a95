//! `gvla eval`: every routing strategy of Table I on a withheld test region (or on a
//! synthetic table pair, for benchmarks), written as table.md, table.csv, metrics.json and
//! pictures.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::Context;
use gvla_data::{read_scored_columns, ScoredColumns, ScoredDecision};
use gvla_eval::{
    evaluate, evaluate_streamed, CalibrationData, EmbeddingSources, EvalConfig, RoutedLatency,
};
use gvla_governor::{
    synthetic_scored, train_governor, train_governor_streamed, Governor, GovernorConfig,
    StreamConfig, StreamSource, SyntheticConfig, TrainReport,
};

#[derive(clap::Args, Debug, Clone)]
pub struct Args {
    /// Scored decisions of the training region (ε_90, detector calibration, governor training).
    #[arg(long, required_unless_present = "synthetic")]
    pub train: Option<PathBuf>,
    /// Scored decisions of the withheld test region.
    #[arg(long, required_unless_present = "synthetic")]
    pub test: Option<PathBuf>,
    /// A saved governor; without it one is trained on --train with default settings and
    /// saved to OUT/governor.
    #[arg(long)]
    pub governor: Option<PathBuf>,
    /// Held-out scored decisions of the training region: adds the governor row
    /// "a: FPR on us val" (α at --target-fpr there) in place of the stored α.
    #[arg(long)]
    pub us_val: Option<PathBuf>,
    /// A calibration split of the test region, scene-disjoint from --test: adds the governor
    /// rows b (activation rate on its unlabelled scores), c (FPR and split-conformal on its
    /// labels) and d (latency budget).
    #[arg(long)]
    pub de_cal: Option<PathBuf>,
    /// Output directory (table.md/csv, metrics.json, figures, config.json).
    #[arg(long)]
    pub out: PathBuf,
    /// An EvalConfig JSON; flags below override it.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// FPR the score-based routers are calibrated to on the training region (default 0.05).
    #[arg(long)]
    pub target_fpr: Option<f64>,
    /// Seed of the random router and the bootstrap resamples (default 0).
    #[arg(long)]
    pub seed: Option<u64>,
    /// Scene-level bootstrap resamples for the 95% intervals (0: none; default 1000).
    #[arg(long)]
    pub bootstrap: Option<usize>,
    /// Governor row b: activation rate on the unlabelled --de-cal scores (default 0.14).
    #[arg(long)]
    pub target_rate: Option<f64>,
    /// Governor row d: mean latency ≤ (1 + REL) × the π_b-only mean latency on --de-cal
    /// (default 1.0).
    #[arg(long, value_name = "REL")]
    pub latency_budget_rel: Option<f64>,
    /// Activation rate of the random router (default: the oracle's rate).
    #[arg(long)]
    pub random_rate: Option<f64>,
    /// Cost of a routed decision: base prefill + router + slow call, or router + slow call.
    #[arg(long, value_enum)]
    pub routed_latency: Option<RoutedLatencyArg>,
    /// Instead of --train/--test: a synthetic pair of N decisions in all (N/2 training,
    /// N/2 shifted test) with embedding length --synthetic-d (N in 0..=2000000).
    #[arg(long, value_parser = crate::bounds::rows())]
    pub synthetic: Option<usize>,
    /// Embedding length of the --synthetic pair (1..=16384).
    #[arg(long, default_value_t = 2560, value_parser = crate::bounds::dim())]
    pub synthetic_d: usize,
    /// For tables larger than memory: read every table without its `embedding` column and
    /// read the embeddings from disk, one record batch at a time, only where a router
    /// needs them (and train the governor the same way, unless --governor). The same
    /// metrics.json as without, bit for bit; slower (several passes over the files). Not
    /// with --synthetic (docs/eval.md).
    #[arg(long, default_value_t = false, conflicts_with = "synthetic")]
    pub stream: bool,
    /// No progress bars or summary on stderr.
    #[arg(long, default_value_t = false)]
    pub quiet: bool,
}

#[derive(clap::ValueEnum, Debug, Clone, Copy)]
pub enum RoutedLatencyArg {
    /// Base prefill (for the embedding) + router + slow call.
    PrefillPlusSlow,
    /// Router + slow call (the slow call reuses the base prefill).
    SlowOnly,
}

impl From<RoutedLatencyArg> for RoutedLatency {
    fn from(r: RoutedLatencyArg) -> Self {
        match r {
            RoutedLatencyArg::PrefillPlusSlow => RoutedLatency::PrefillPlusSlow,
            RoutedLatencyArg::SlowOnly => RoutedLatency::SlowOnly,
        }
    }
}

fn config(a: &Args) -> anyhow::Result<EvalConfig> {
    let mut cfg: EvalConfig = match &a.config {
        Some(p) => serde_json::from_slice(
            &std::fs::read(p).with_context(|| format!("reading {}", p.display()))?,
        )
        .with_context(|| format!("parsing {}", p.display()))?,
        None => EvalConfig::default(),
    };
    cfg.target_fpr = a.target_fpr.unwrap_or(cfg.target_fpr);
    cfg.seed = a.seed.unwrap_or(cfg.seed);
    cfg.bootstrap = a.bootstrap.unwrap_or(cfg.bootstrap);
    cfg.target_rate = a.target_rate.unwrap_or(cfg.target_rate);
    cfg.latency_budget_rel = a.latency_budget_rel.unwrap_or(cfg.latency_budget_rel);
    cfg.random_rate = a.random_rate.or(cfg.random_rate);
    if let Some(r) = a.routed_latency {
        cfg.routed_latency = r.into();
    }
    Ok(cfg)
}

fn tables(a: &Args) -> anyhow::Result<(Vec<ScoredDecision>, Vec<ScoredDecision>)> {
    if let Some(n) = a.synthetic {
        let cfg = SyntheticConfig {
            d: a.synthetic_d,
            n_train: n / 2,
            n_test: n - n / 2,
            ..Default::default()
        };
        return Ok(synthetic_scored(&cfg));
    }
    let (Some(tr), Some(te)) = (&a.train, &a.test) else {
        anyhow::bail!("--train and --test are required without --synthetic");
    };
    Ok((read_table(tr, a.stream)?, read_table(te, a.stream)?))
}

/// A table with its embeddings, or, streaming, without them (`--stream`).
fn read_table(p: &Path, stream: bool) -> anyhow::Result<Vec<ScoredDecision>> {
    let columns = if stream {
        ScoredColumns::NoEmbedding
    } else {
        ScoredColumns::All
    };
    read_scored_columns(p, columns).with_context(|| format!("reading {}", p.display()))
}

/// The governor of --governor, or one trained on the training table with default
/// settings (streamed with --stream), with its report.
fn governor(a: &Args, train: &[ScoredDecision]) -> anyhow::Result<(Governor, Option<TrainReport>)> {
    if let Some(p) = &a.governor {
        return Ok((Governor::load(p)?, None));
    }
    let bars = crate::progress::progress(a.quiet);
    let cfg = GovernorConfig::default();
    let (mut g, rep) = match (&a.train, a.stream) {
        (Some(p), true) => {
            let src = StreamSource {
                path: p,
                keep: &|_| true,
            };
            train_governor_streamed(src, &cfg, &StreamConfig::default(), &*bars)?
        }
        _ => train_governor(train, &cfg, &*bars)?,
    };
    g.set_provenance(match (a.synthetic, &a.train) {
        (Some(n), _) => format!("gvla eval --synthetic {n} --synthetic-d {}", a.synthetic_d),
        (None, Some(p)) => format!("gvla eval --train {}", p.display()),
        (None, None) => "gvla eval".into(),
    });
    Ok((g, Some(rep)))
}

/// Peak resident memory of this process (Linux VmHWM), MiB.
fn peak_rss_mib() -> Option<f64> {
    let s = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = s.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kb: f64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb / 1024.0)
}

pub fn run(a: Args) -> anyhow::Result<()> {
    let t0 = Instant::now();
    let cfg = config(&a)?;
    let (train, test) = tables(&a)?;
    let t_load = t0.elapsed().as_secs_f64();
    // Every input is read before the governor is trained, and a trained governor is saved
    // only after the evaluation succeeded: a failed run leaves no governor behind that
    // looks like the output of a finished one.
    let read = |p: &Option<PathBuf>| -> anyhow::Result<Option<Vec<ScoredDecision>>> {
        p.as_deref().map(|p| read_table(p, a.stream)).transpose()
    };
    let (us_val, de_cal) = (read(&a.us_val)?, read(&a.de_cal)?);
    let t1 = Instant::now();
    let (governor, trained) = governor(&a, &train)?;
    let t_gov = t1.elapsed().as_secs_f64();
    let t2 = Instant::now();
    let data = CalibrationData {
        us_val: us_val.as_deref(),
        de_cal: de_cal.as_deref(),
    };
    let report = match (&a.train, &a.test, a.stream) {
        (Some(tr), Some(te), true) => {
            let sources = EmbeddingSources {
                train: tr,
                test: te,
                us_val: a.us_val.as_deref(),
                de_cal: a.de_cal.as_deref(),
            };
            evaluate_streamed(&train, &test, &governor, &data, sources, &cfg)?
        }
        _ => evaluate(&train, &test, &governor, &data, &cfg)?,
    };
    let t_eval = t2.elapsed().as_secs_f64();
    let t3 = Instant::now();
    if let Some(rep) = trained {
        let dir = a.out.join("governor");
        governor.save(&dir)?;
        eprintln!(
            "trained a governor ({}); saved to {}",
            rep.summary(),
            dir.display()
        );
    }
    report.write(&a.out)?;
    let t_write = t3.elapsed().as_secs_f64();
    println!("{}", report.table_markdown());
    println!("{}", report.notes_markdown());
    println!("{}", report.latency_accounting());
    for w in report.warnings() {
        eprintln!("{w}");
    }
    println!(
        "\n{} train + {} test decisions, d = {}: load/generate {t_load:.1} s, governor {t_gov:.1} s, evaluate {t_eval:.1} s, write {t_write:.1} s; total {:.1} s; peak RSS {} MiB. Report in {}",
        train.len(),
        test.len(),
        governor.dim(),
        t0.elapsed().as_secs_f64(),
        peak_rss_mib().map_or("?".into(), |m| format!("{m:.0}")),
        a.out.display()
    );
    Ok(())
}
