//! `gvla governor`: train, calibrate and benchmark the governor r_φ; write synthetic tables.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::Context;
use clap::Subcommand;
use gvla_data::{read_scored, write_scored};
use gvla_governor::{
    synthetic_scored, train_governor, untrained_governor, CalibrationTarget, Governor,
    GovernorConfig, SyntheticConfig,
};

#[derive(clap::Args, Debug, Clone)]
pub struct Args {
    #[command(subcommand)]
    pub cmd: GovernorCmd,
}

#[derive(Subcommand, Debug, Clone)]
pub enum GovernorCmd {
    /// Train r_φ on a scored-decisions table (the training region) and save it to a directory.
    Train(TrainArgs),
    /// Re-calibrate the threshold α of a saved governor on a calibration table.
    Calibrate(CalibrateArgs),
    /// Time single-decision inference (plain f32 hot path vs candle batch-1).
    Bench(BenchArgs),
    /// Write a synthetic scored table pair (train.parquet, test.parquet) with a known failure function.
    Synth(SynthArgs),
}

#[derive(clap::Args, Debug, Clone)]
pub struct TrainArgs {
    /// Scored decisions of the training region.
    #[arg(long)]
    pub scored: PathBuf,
    /// Output directory (governor.safetensors, governor.json).
    #[arg(long)]
    pub out: PathBuf,
    /// A GovernorConfig JSON; flags below override it.
    #[arg(long)]
    pub config: Option<PathBuf>,
    #[arg(long)]
    pub hidden: Option<usize>,
    #[arg(long)]
    pub epochs: Option<usize>,
    #[arg(long)]
    pub seed: Option<u64>,
    #[arg(long)]
    pub lr: Option<f64>,
    #[arg(long)]
    pub target_fpr: Option<f64>,
    /// Only train on rows of this region (default: all rows of the table).
    #[arg(long)]
    pub region: Option<String>,
    #[arg(long, default_value_t = false)]
    pub quiet: bool,
}

#[derive(clap::Args, Debug, Clone)]
pub struct CalibrateArgs {
    #[arg(long)]
    pub governor: PathBuf,
    /// Calibration table.
    #[arg(long)]
    pub scored: PathBuf,
    #[arg(long, conflicts_with_all = ["target_rate", "conformal_delta"])]
    pub target_fpr: Option<f64>,
    #[arg(long, conflicts_with = "conformal_delta")]
    pub target_rate: Option<f64>,
    /// Split-conformal: FPR ≤ δ for new decisions exchangeable with the calibration negatives.
    #[arg(long)]
    pub conformal_delta: Option<f64>,
    /// Print the calibration without saving it into the governor.
    #[arg(long, default_value_t = false)]
    pub dry_run: bool,
}

#[derive(clap::Args, Debug, Clone)]
pub struct BenchArgs {
    #[arg(long, default_value_t = 2560)]
    pub d: usize,
    #[arg(long, default_value_t = 256)]
    pub hidden: usize,
    #[arg(long, default_value_t = 2000)]
    pub iters: usize,
    /// Decision latency the overhead is compared with, ms (Table I: π_b ≈ 3.5 s).
    #[arg(long, default_value_t = 3500.0)]
    pub decision_ms: f64,
    /// Time a trained governor instead of an untrained one of the given shape.
    #[arg(long)]
    pub governor: Option<PathBuf>,
}

#[derive(clap::Args, Debug, Clone)]
pub struct SynthArgs {
    #[arg(long)]
    pub out: PathBuf,
    #[arg(long, default_value_t = 8000)]
    pub n_train: usize,
    #[arg(long, default_value_t = 4000)]
    pub n_test: usize,
    #[arg(long, default_value_t = 64)]
    pub d: usize,
    /// Failure-signal strength in the embedding (0: none).
    #[arg(long, default_value_t = 1.0)]
    pub signal: f64,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
}

pub fn run(args: Args) -> anyhow::Result<()> {
    match args.cmd {
        GovernorCmd::Train(a) => train(a),
        GovernorCmd::Calibrate(a) => calibrate(a),
        GovernorCmd::Bench(a) => bench(a),
        GovernorCmd::Synth(a) => synth(a),
    }
}

fn train(a: TrainArgs) -> anyhow::Result<()> {
    // candle splits every gemm over all cores; for the governor's sizes that is up to 3×
    // slower than one thread (BENCHMARKS.md). Set before any thread exists; a user's
    // RAYON_NUM_THREADS wins.
    if std::env::var_os("RAYON_NUM_THREADS").is_none() {
        std::env::set_var("RAYON_NUM_THREADS", "1");
    }
    let mut cfg: GovernorConfig = match &a.config {
        Some(p) => serde_json::from_slice(
            &std::fs::read(p).with_context(|| format!("reading {}", p.display()))?,
        )
        .with_context(|| format!("parsing {}", p.display()))?,
        None => GovernorConfig::default(),
    };
    cfg.hidden = a.hidden.unwrap_or(cfg.hidden);
    cfg.epochs = a.epochs.unwrap_or(cfg.epochs);
    cfg.seed = a.seed.unwrap_or(cfg.seed);
    cfg.lr = a.lr.unwrap_or(cfg.lr);
    cfg.target_fpr = a.target_fpr.unwrap_or(cfg.target_fpr);
    let mut rows = read_scored(&a.scored)?;
    if let Some(r) = &a.region {
        rows.retain(|x| &x.region == r);
        anyhow::ensure!(
            !rows.is_empty(),
            "{}: no rows of region `{r}`",
            a.scored.display()
        );
    }
    let (mut g, rep) = train_governor(&rows, &cfg, !a.quiet)?;
    let region = a
        .region
        .as_deref()
        .map(|r| format!(" (region `{r}`)"))
        .unwrap_or_default();
    g.set_provenance(format!("{}{region}", a.scored.display()));
    g.save(&a.out)?;
    let c = g.calibration();
    println!(
        "trained on {} decisions ({} scenes), validated on {} ({} scenes); ε_90 = {:.4} m; best val AUROC {:.4} at epoch {}/{} ({:.1} s)",
        rep.n_train, rep.train_scenes, rep.n_val, rep.val_scenes, rep.epsilon_90, rep.best_val_auroc, rep.best_epoch, rep.epochs_run, rep.seconds
    );
    println!(
        "α = {:.6} ({:?} on the {}): FPR {:.2}%, TPR {:.2}%; saved to {}",
        c.threshold,
        c.method,
        c.calibration_set,
        c.achieved.fpr * 100.0,
        c.achieved.tpr * 100.0,
        a.out.display()
    );
    Ok(())
}

fn calibrate(a: CalibrateArgs) -> anyhow::Result<()> {
    let mut g = Governor::load(&a.governor)?;
    let rows = read_scored(&a.scored)?;
    let target = match (a.target_fpr, a.target_rate, a.conformal_delta) {
        (_, Some(r), _) => CalibrationTarget::Rate(r),
        (_, _, Some(d)) => CalibrationTarget::Conformal(d),
        (f, _, _) => CalibrationTarget::Fpr(f.unwrap_or(0.05)),
    };
    let c = g.calibrate(&rows, target, &a.scored.display().to_string())?;
    println!(
        "α = {:.6} ({:?}) on {} decisions: FPR {:.2}%, TPR {:.2}%, activation {:.2}%{}",
        c.threshold,
        c.method,
        rows.len(),
        c.achieved.fpr * 100.0,
        c.achieved.tpr * 100.0,
        c.achieved.activation * 100.0,
        c.fpr_bound
            .map(|b| format!("; conformal FPR bound {:.4}", b))
            .unwrap_or_default()
    );
    if !a.dry_run {
        g.set_calibration(c);
        g.save(&a.governor)?;
        println!("saved into {}", a.governor.display());
    }
    Ok(())
}

fn median_us(mut f: impl FnMut() -> anyhow::Result<()>, iters: usize) -> anyhow::Result<f64> {
    for _ in 0..iters / 10 + 1 {
        f()?; // warm-up
    }
    let mut t = Vec::with_capacity(iters);
    for _ in 0..iters {
        let s = Instant::now();
        f()?;
        t.push(s.elapsed().as_secs_f64() * 1e6);
    }
    gvla_core::median(&t).context("no timings")
}

fn bench(a: BenchArgs) -> anyhow::Result<()> {
    let g = match &a.governor {
        Some(p) => Governor::load(p)?,
        None => untrained_governor(a.d, a.hidden, 0)?,
    };
    let (d, h) = (g.dim(), g.meta().hidden);
    let x: Vec<f32> = (0..d)
        .map(|i| ((i * 7919) % 1000) as f32 / 500.0 - 1.0)
        .collect();
    let mut sink = 0.0f32;
    let plain = median_us(
        || {
            sink += g.score(&x)?;
            Ok(())
        },
        a.iters,
    )?;
    let candle = median_us(
        || {
            sink += g.score_batch(&[x.as_slice()])?[0];
            Ok(())
        },
        a.iters,
    )?;
    let share = plain / (a.decision_ms * 1e3) * 100.0;
    println!(
        "governor d = {d}, h = {h}, {} iterations (checksum {sink:.3})",
        a.iters
    );
    println!(
        "  plain f32 score():        median {plain:.1} µs  ({share:.5}% of a {:.0} ms decision)",
        a.decision_ms
    );
    println!(
        "  candle score_batch(1):    median {candle:.1} µs  (plain is {:.2}× faster)",
        candle / plain
    );
    Ok(())
}

fn synth(a: SynthArgs) -> anyhow::Result<()> {
    let cfg = SyntheticConfig {
        d: a.d,
        n_train: a.n_train,
        n_test: a.n_test,
        signal: a.signal,
        seed: a.seed,
        ..Default::default()
    };
    let (train, test) = synthetic_scored(&cfg);
    std::fs::create_dir_all(&a.out)?;
    write_scored(&a.out.join("train.parquet"), &train)?;
    write_scored(&a.out.join("test.parquet"), &test)?;
    let cfg_path = a.out.join("synthetic.json");
    gvla_data::write_atomic(&cfg_path, &serde_json::to_vec_pretty(&cfg)?)?;
    println!(
        "wrote {} train + {} test decisions (d = {}) to {}",
        train.len(),
        test.len(),
        cfg.d,
        a.out.display()
    );
    Ok(())
}
