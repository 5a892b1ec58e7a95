//! `gvla governor`: train, calibrate and benchmark the governor r_φ; write synthetic tables.

use std::path::PathBuf;
use std::time::Instant;

use crate::cmd_eval::RoutedLatencyArg;
use anyhow::Context;
use clap::Subcommand;
use gvla_data::{read_scored, write_scored_chunks, ScoredDecision, ScoredMeta};
use gvla_governor::{
    train_governor, train_governor_streamed, untrained_governor, CalibrationTarget, Governor,
    GovernorConfig, GovernorError, StreamConfig, StreamSource, SyntheticConfig, SyntheticStream,
    TrainReport,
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
    /// Scored decisions of the training region (a file, a folder of part files, or a glob).
    #[arg(long)]
    pub scored: PathBuf,
    /// Output directory (governor.safetensors, governor.json).
    #[arg(long)]
    pub out: PathBuf,
    /// A GovernorConfig JSON; flags below override it.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Hidden width of the 3-layer MLP (default 256; 1..=8192).
    #[arg(long, value_parser = crate::bounds::hidden())]
    pub hidden: Option<usize>,
    /// Maximum training epochs (early stopping on validation AUROC).
    #[arg(long)]
    pub epochs: Option<usize>,
    /// Seed of initialisation, batch order and the scene split.
    #[arg(long)]
    pub seed: Option<u64>,
    /// Networks in the ensemble whose mean probability is r_φ (default 3; 1 = the paper's
    /// single network; 1..=64).
    #[arg(long, value_parser = crate::bounds::members())]
    pub members: Option<usize>,
    /// AdamW learning rate.
    #[arg(long)]
    pub lr: Option<f64>,
    /// FPR on the held-out training scenes the stored α is calibrated to (default 0.05).
    #[arg(long)]
    pub target_fpr: Option<f64>,
    /// For a table larger than memory: read it in record batches — one pass for the
    /// labels and split (no embeddings decoded), two for the standardisation, two per epoch
    /// — shuffling the training rows within a buffer of --buffer-rows rows instead of all
    /// at once (docs/governor.md). Same ε_90, split and standardisation as without.
    #[arg(long, default_value_t = false)]
    pub stream: bool,
    /// Training rows shuffled together with --stream (the bound on the rows held).
    #[arg(long, default_value_t = 65_536, value_parser = clap::value_parser!(u64).range(1..=16_777_216))]
    pub buffer_rows: u64,
    /// Only train on rows of this region (default: all rows of the table).
    #[arg(long)]
    pub region: Option<String>,
    /// No progress bars.
    #[arg(long, default_value_t = false)]
    pub quiet: bool,
}

/// How `gvla governor calibrate` chooses α (route where r_φ > α).
#[derive(clap::ValueEnum, Debug, Clone, Copy, PartialEq, Eq)]
pub enum CalibrateMode {
    /// The smallest α with FPR ≤ --target-fpr on the table's negatives (labels: base ADE ≥ ε_90).
    /// On held-out `us` scenes this is Table I's row a, on a labelled `de` split row c.
    Fpr,
    /// The smallest α routing at most --target-rate of the table's decisions; labels are not
    /// used for α, only to report TPR/FPR (row b: unlabelled `de` scores).
    Rate,
    /// Split-conformal: FPR ≤ δ (--conformal-delta, else --target-fpr) for new decisions
    /// exchangeable with the table's negatives (row c).
    Conformal,
    /// The α with the lowest mean ADE on the table whose mean latency (Table I's governor
    /// latency rule) is ≤ (1 + --latency-budget-rel) × the π_b-only mean latency (row d);
    /// needs the slow columns on every row.
    Budget,
}

#[derive(clap::Args, Debug, Clone)]
pub struct CalibrateArgs {
    /// Governor directory to calibrate (governor.json is rewritten unless --dry-run).
    #[arg(long)]
    pub governor: PathBuf,
    /// Calibration table (a file, a folder of part files, or a glob).
    #[arg(long)]
    pub scored: PathBuf,
    /// Calibration mode; without it, inferred from the flag given (--target-rate: rate,
    /// --conformal-delta: conformal, --latency-budget-rel: budget, else fpr).
    #[arg(long, value_enum)]
    pub mode: Option<CalibrateMode>,
    /// Target false-positive rate (fpr mode; δ of conformal mode without --conformal-delta).
    #[arg(long, conflicts_with_all = ["target_rate", "conformal_delta"])]
    pub target_fpr: Option<f64>,
    /// Target activation rate (rate mode).
    #[arg(long, conflicts_with = "conformal_delta")]
    pub target_rate: Option<f64>,
    /// Split-conformal: FPR ≤ δ for new decisions exchangeable with the calibration negatives.
    #[arg(long)]
    pub conformal_delta: Option<f64>,
    /// Budget mode: allowed mean-latency increase over π_b only, as a fraction (1.0 = up to
    /// twice the fast-only latency; default 1.0).
    #[arg(long, value_name = "REL")]
    pub latency_budget_rel: Option<f64>,
    /// Budget mode: cost of a routed decision (as `gvla eval --routed-latency`).
    #[arg(long, value_enum, default_value = "prefill-plus-slow")]
    pub routed_latency: RoutedLatencyArg,
    /// Budget mode: the governor's per-decision cost c in ms (default: measured here, the
    /// median of 200 single-decision calls).
    #[arg(long)]
    pub router_cost_ms: Option<f64>,
    /// Print the calibration without saving it into the governor.
    #[arg(long, default_value_t = false)]
    pub dry_run: bool,
}

#[derive(clap::Args, Debug, Clone)]
pub struct BenchArgs {
    /// Embedding length of the timed governor (1..=16384).
    #[arg(long, default_value_t = 2560, value_parser = crate::bounds::dim())]
    pub d: usize,
    /// Hidden width of the timed governor (1..=8192).
    #[arg(long, default_value_t = 256, value_parser = crate::bounds::hidden())]
    pub hidden: usize,
    /// Timed scoring calls (1..=10000000).
    #[arg(long, default_value_t = 2000,
          value_parser = crate::bounds::size(1, crate::bounds::MAX_ITERS))]
    pub iters: usize,
    /// Decision latency the overhead is compared with, ms (Table I: π_b ≈ 3.5 s).
    #[arg(long, default_value_t = 3500.0)]
    pub decision_ms: f64,
    /// Time a trained governor instead of an untrained one of the given shape.
    #[arg(long)]
    pub governor: Option<PathBuf>,
    /// Decisions scored together by `score_each`, as the online batch admits them
    /// (1..=4096).
    #[arg(long, default_value_t = 16, value_parser = crate::bounds::size(1, 4096))]
    pub group: usize,
    /// KiB written over before each timed call (0: none), so the weights come from where a
    /// served decision finds them after the VLA's own work (0..=1048576).
    #[arg(long, default_value_t = 0, value_parser = crate::bounds::size(0, 1 << 20))]
    pub evict_kb: usize,
}

#[derive(clap::Args, Debug, Clone)]
pub struct SynthArgs {
    /// Output Parquet file of synthetic scored decisions.
    #[arg(long)]
    pub out: PathBuf,
    /// Synthetic training-region decisions (0..=2000000).
    #[arg(long, default_value_t = 8000, value_parser = crate::bounds::rows())]
    pub n_train: usize,
    /// Synthetic shifted test-region decisions (0..=2000000).
    #[arg(long, default_value_t = 4000, value_parser = crate::bounds::rows())]
    pub n_test: usize,
    /// Embedding length (1..=16384).
    #[arg(long, default_value_t = 64, value_parser = crate::bounds::dim())]
    pub d: usize,
    /// Failure-signal strength in the embedding (0: none).
    #[arg(long, default_value_t = 1.0)]
    pub signal: f64,
    /// Seed of the synthetic generator.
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
    cfg.members = a.members.unwrap_or(cfg.members);
    cfg.lr = a.lr.unwrap_or(cfg.lr);
    cfg.target_fpr = a.target_fpr.unwrap_or(cfg.target_fpr);
    let (mut g, rep) = if a.stream {
        train_streamed(&a, &cfg)?
    } else {
        let mut rows = read_scored(&a.scored)?;
        if let Some(r) = &a.region {
            rows.retain(|x| in_region(x, &a.region));
            anyhow::ensure!(
                !rows.is_empty(),
                "{}: no rows of region `{r}`",
                a.scored.display()
            );
        }
        train_governor(&rows, &cfg, &*crate::progress::progress(a.quiet))?
    };
    let region = a
        .region
        .as_deref()
        .map(|r| format!(" (region `{r}`)"))
        .unwrap_or_default();
    g.set_provenance(format!("{}{region}", a.scored.display()));
    g.save(&a.out)?;
    let c = g.calibration();
    println!(
        "trained on {} decisions ({} scenes), validated on {} ({} scenes); ε_90 = {:.4} m; {} ({:.1} s)",
        rep.n_train, rep.train_scenes, rep.n_val, rep.val_scenes, rep.epsilon_90, rep.summary(), rep.seconds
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

/// Whether `--region` keeps row `r` (every row without it), in memory and streamed.
fn in_region(r: &ScoredDecision, region: &Option<String>) -> bool {
    region.as_ref().is_none_or(|g| &r.region == g)
}

/// `gvla governor train --stream`: the table read in record batches.
fn train_streamed(a: &TrainArgs, cfg: &GovernorConfig) -> anyhow::Result<(Governor, TrainReport)> {
    let keep = |r: &ScoredDecision| in_region(r, &a.region);
    let src = StreamSource {
        path: &a.scored,
        keep: &keep,
    };
    let stream = StreamConfig {
        buffer_rows: usize::try_from(a.buffer_rows)?,
    };
    let bars = crate::progress::progress(a.quiet);
    match train_governor_streamed(src, cfg, &stream, &*bars) {
        Err(GovernorError::Empty { what }) if what == "training table" => {
            let r = a.region.as_deref().unwrap_or("any");
            anyhow::bail!("{}: no rows of region `{r}`", a.scored.display())
        }
        other => Ok(other?),
    }
}

fn mode_of(a: &CalibrateArgs) -> CalibrateMode {
    a.mode.unwrap_or(
        match (a.target_rate, a.conformal_delta, a.latency_budget_rel) {
            (Some(_), _, _) => CalibrateMode::Rate,
            (_, Some(_), _) => CalibrateMode::Conformal,
            (_, _, Some(_)) => CalibrateMode::Budget,
            _ => CalibrateMode::Fpr,
        },
    )
}

/// Mode d: lowest mean ADE within the latency budget, under Table I's governor latency rule.
fn calibrate_budget(
    g: &Governor,
    rows: &[gvla_data::ScoredDecision],
    a: &CalibrateArgs,
    set: &str,
) -> anyhow::Result<gvla_governor::Calibration> {
    let cost_ms = match a.router_cost_ms {
        Some(c) => c,
        None => gvla_eval::router_cost_ms(g, rows, 200)?,
    };
    let rule = gvla_eval::LatencyRule::Router {
        cost_ms,
        routed: a.routed_latency.into(),
    };
    let (s, y) = g.scores_and_labels(rows)?;
    let rel = a.latency_budget_rel.unwrap_or(1.0);
    Ok(gvla_eval::calibrate_latency_budget(
        &s, rows, &y, rule, rel, set,
    )?)
}

fn calibrate(a: CalibrateArgs) -> anyhow::Result<()> {
    let mut g = Governor::load(&a.governor)?;
    let rows = read_scored(&a.scored)?;
    let set = a.scored.display().to_string();
    let target = match mode_of(&a) {
        CalibrateMode::Rate => Some(CalibrationTarget::Rate(a.target_rate.unwrap_or(0.14))),
        CalibrateMode::Conformal => Some(CalibrationTarget::Conformal(
            a.conformal_delta.or(a.target_fpr).unwrap_or(0.05),
        )),
        CalibrateMode::Fpr => Some(CalibrationTarget::Fpr(a.target_fpr.unwrap_or(0.05))),
        CalibrateMode::Budget => None,
    };
    let c = match target {
        Some(t) => g.calibrate(&rows, t, &set)?,
        None => calibrate_budget(&g, &rows, &a, &set)?,
    };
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

/// The median of `iters` timed calls of `f` (after a tenth as many untimed ones), each
/// after an untimed `before()`.
fn median_us(
    mut before: impl FnMut(),
    f: &mut dyn FnMut() -> anyhow::Result<()>,
    iters: usize,
) -> anyhow::Result<f64> {
    for _ in 0..iters / 10 + 1 {
        before();
        f()?; // warm-up
    }
    let mut t = Vec::with_capacity(iters);
    for _ in 0..iters {
        before();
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
    let xs: Vec<Vec<f32>> = (0..a.group)
        .map(|k| {
            (0..d)
                .map(|i| (((i + 31 * k) * 7919) % 1000) as f32 / 500.0 - 1.0)
                .collect()
        })
        .collect();
    let refs: Vec<&[f32]> = xs.iter().map(Vec::as_slice).collect();
    let x = *refs.first().context("no embeddings")?;
    let mut junk = vec![0u8; a.evict_kb * 1024];
    let mut pass = 0u8;
    let mut evict = || {
        pass = pass.wrapping_add(1);
        junk.fill(pass);
        std::hint::black_box(&junk);
    };
    // The scores' sum, so that no call is optimised away.
    let sink = std::cell::Cell::new(0.0f32);
    let add = |s: f32| -> anyhow::Result<()> {
        sink.set(sink.get() + s);
        Ok(())
    };
    // Each timed call: one decision; the group one at a time; the group together; candle.
    let calls: [&mut dyn FnMut() -> anyhow::Result<()>; 4] = [
        &mut || add(g.score(x)?),
        &mut || refs.iter().try_for_each(|x| add(g.score(x)?)),
        &mut || g.score_each(&refs).into_iter().try_for_each(|s| add(s?)),
        &mut || add(g.score_batch(&[x])?[0]),
    ];
    let mut t = [0.0f64; 4];
    for (ti, f) in t.iter_mut().zip(calls) {
        *ti = median_us(&mut evict, f, a.iters)?;
    }
    let [plain, one_by_one, together, candle] = t;
    let (one_by_one, together) = (one_by_one / a.group as f64, together / a.group as f64);
    let share = plain / (a.decision_ms * 1e3) * 100.0;
    println!(
        "governor d = {d}, h = {h}, {} network(s), {} iterations, {} KiB evicted before each (checksum {:.3})",
        g.members(),
        a.iters,
        a.evict_kb,
        sink.get()
    );
    println!(
        "  plain f32 score():        median {plain:.1} µs  ({share:.5}% of a {:.0} ms decision)",
        a.decision_ms
    );
    let n = a.group;
    println!("  {n} x score():             median {one_by_one:.2} µs per decision");
    println!(
        "  score_each({n}):           median {together:.2} µs per decision ({:.2}× one by one)",
        one_by_one / together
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
    // Generated and written chunk by chunk (one record batch of rows held at a time), so
    // a table larger than memory can be written; the rows equal `synthetic_scored`'s.
    let mut stream = SyntheticStream::new(&cfg);
    std::fs::create_dir_all(&a.out)?;
    let no_meta = ScoredMeta::default();
    let chunk = 4096;
    let train_chunks =
        std::iter::from_fn(|| Some(stream.next_train(chunk)).filter(|c| !c.is_empty()));
    let n_train = write_scored_chunks(&a.out.join("train.parquet"), train_chunks, &no_meta)?;
    let test_chunks =
        std::iter::from_fn(|| Some(stream.next_test(chunk)).filter(|c| !c.is_empty()));
    let n_test = write_scored_chunks(&a.out.join("test.parquet"), test_chunks, &no_meta)?;
    let cfg_path = a.out.join("synthetic.json");
    gvla_data::write_atomic(&cfg_path, &serde_json::to_vec_pretty(&cfg)?)?;
    println!(
        "wrote {n_train} train + {n_test} test decisions (d = {}) to {}",
        cfg.d,
        a.out.display()
    );
    Ok(())
}
