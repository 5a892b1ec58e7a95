//! `gvla serve`: the hybrid policy over HTTP (see docs/server.md), or with `--bench` the
//! runtime's latency benchmark (routed slow with KV reuse vs a fresh slow call, the
//! governor's share of a fast decision), or with `--bench-batch` the batching benchmark
//! (one thread's cost per decision unbatched against continuous batches of each size).

use crate::cmd_policy::load_policy;
use anyhow::{bail, Context as _};
use gvla_core::{Context, Horizons};
use gvla_data::Decision;
use gvla_governor::{load_router, TierCalibration};
use gvla_hybrid::{
    bench_batching, bench_routing, with_fast_plan, BatchBenchReport, FastPlanPolicy, HybridConfig,
    HybridPolicy, RouteMode,
};
use gvla_policy::{decision_context, DecodeOptions, Policy};
use gvla_server::{
    build_context, parse_plan_request, plan_request_json, serve_until_signal, BatchConfig,
    ServerConfig,
};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Duration;

#[derive(clap::Args, Debug, Clone)]
pub struct Args {
    /// Base (fast) policy: a micro VLA checkpoint directory, `constant-velocity`, or a
    /// mean-trajectory .json file.
    #[arg(long)]
    pub policy: String,
    /// Separate slow policy (theta_s != theta_b). Without it the base's own slow mode runs
    /// on shared weights, reusing the fast prefill's KV cache.
    #[arg(long)]
    pub reasoner: Option<String>,
    /// Router directory of any kind: a governor (`gvla governor train` output:
    /// governor.json + governor.safetensors) or a saved detector (router.json + weights).
    #[arg(long, alias = "router")]
    pub governor: PathBuf,
    /// A latent student checkpoint (`gvla train latent` output): adds the latent tier —
    /// `"mode": "latent"`, and `auto` routes fast / latent / textual by --tiers.
    #[arg(long, requires = "tiers")]
    pub latent: Option<PathBuf>,
    /// Three-tier thresholds on the router's score: the `tiers.json` that `gvla eval`
    /// writes (its three-tier row, calibrated on the `us` validation scenes). Needs --latent.
    #[arg(long, requires = "latent")]
    pub tiers: Option<PathBuf>,
    /// Address to listen on (host:port).
    #[arg(long, default_value = "127.0.0.1:8080")]
    pub addr: String,
    /// Decisions running at once (default: the number of cores).
    #[arg(long)]
    pub max_concurrency: Option<usize>,
    /// Admitted requests that may wait for a worker; beyond that, 503.
    #[arg(long, default_value_t = 8)]
    pub max_queue: usize,
    /// Per-request limit from arrival, ms (504 after).
    #[arg(long, default_value_t = 30_000)]
    pub timeout_ms: u64,
    /// Largest accepted request body, bytes (413 beyond).
    #[arg(long, default_value_t = 8 << 20)]
    pub max_body_bytes: usize,
    /// How long in-flight requests may take to drain after Ctrl-C/SIGTERM, ms.
    #[arg(long, default_value_t = 30_000)]
    pub shutdown_grace_ms: u64,
    /// A client must send a request's headers within this, ms (else the connection closes).
    #[arg(long, default_value_t = 5_000)]
    pub header_timeout_ms: u64,
    /// A request body must arrive completely within this, ms (408 after); read before
    /// the request takes an admission slot.
    #[arg(long, default_value_t = 10_000)]
    pub body_timeout_ms: u64,
    /// After its first second a body must arrive at no less than this many bytes/s on
    /// average (408 after); 0 = no minimum rate.
    #[arg(long, default_value_t = 4096)]
    pub body_min_rate: u64,
    /// A file holding a bearer token: `/v1/plan` and `/metrics` then need
    /// `Authorization: Bearer <token>`. Strongly advised with a non-loopback --addr.
    #[arg(long)]
    pub auth_token_file: Option<PathBuf>,
    /// When a slow decision decodes its fast fallback plan: eager, lazy, or
    /// eager-under-deadline (eager only when the request has a deadline).
    #[arg(long, default_value = "eager-under-deadline", value_parser = ["eager", "lazy", "eager-under-deadline"])]
    pub fast_plan: String,
    /// Cap on chain-of-thought tokens.
    #[arg(long, default_value_t = 96)]
    pub max_reasoning_tokens: usize,
    /// Plan every decision alone on a worker (no batching across requests).
    #[arg(long)]
    pub no_batch: bool,
    /// Batching: an idle lane waits this long after a request for others to join it, ms
    /// (later arrivals join its batch at the next decode step in any case).
    #[arg(long, default_value_t = BatchConfig::default().window_ms)]
    pub batch_window_ms: f64,
    /// Batching: decisions one lane (one of --max-concurrency) holds at once.
    #[arg(long, default_value_t = BatchConfig::default().max_batch)]
    pub max_batch: usize,
    /// Batching: a lane's row budget — new decisions only while their decode rows, counted
    /// at the most one can take (a slow consensus decision runs several), fit; also
    /// --bench-batch's row budget.
    #[arg(long, default_value_t = BatchConfig::default().max_rows)]
    pub max_rows: usize,
    /// Run the latency benchmark instead of serving.
    #[arg(long)]
    pub bench: bool,
    /// Decision dataset directory (`gvla sim` output) for --bench.
    #[arg(long)]
    pub bench_data: Option<PathBuf>,
    /// Decisions from --bench-data to measure.
    #[arg(long, default_value_t = 24)]
    pub bench_n: usize,
    /// Repetitions of each measured decision in --bench.
    #[arg(long, default_value_t = 3)]
    pub bench_reps: usize,
    /// Run the batching benchmark instead of serving: --bench-n decisions of --bench-data
    /// (mode --requests-mode) on one thread, unbatched and in continuous batches of each
    /// --bench-sizes, --bench-reps times; plus the cost of parsing their request bodies.
    #[arg(long)]
    pub bench_batch: bool,
    /// Batch sizes (decisions in flight) of --bench-batch.
    #[arg(long, value_delimiter = ',', default_value = "2,4,8,16,32")]
    pub bench_sizes: Vec<usize>,
    /// Write the benchmark report (JSON) here as well.
    #[arg(long)]
    pub bench_out: Option<PathBuf>,
    /// Write one `/v1/plan` body per line (JSON Lines) for --bench-n decisions of
    /// --bench-data to this file and exit (request files for scripts/loadtest).
    #[arg(long)]
    pub write_requests: Option<PathBuf>,
    /// Mode of the requests written by --write-requests and of --bench-batch's decisions.
    #[arg(long, default_value = "auto", value_parser = ["auto", "fast", "slow", "latent"])]
    pub requests_mode: String,
    /// TEST INSTRUMENTATION: delay every slow path by this many ms (stops at the request's
    /// deadline). For exercising fallbacks, overload and draining; never in production.
    #[arg(long, hide = true)]
    pub test_slow_delay_ms: Option<u64>,
}

fn fast_plan(s: &str) -> anyhow::Result<FastPlanPolicy> {
    Ok(match s {
        "eager" => FastPlanPolicy::Eager,
        "lazy" => FastPlanPolicy::Lazy,
        "eager-under-deadline" => FastPlanPolicy::EagerUnderDeadline,
        other => bail!("--fast-plan {other:?}: expected eager, lazy or eager-under-deadline"),
    })
}

fn open_policy(spec: &str, what: &str) -> anyhow::Result<Arc<dyn Policy>> {
    // The service parses requests with its config's horizons; a baseline plans on the same.
    let horizons = ServerConfig::default().horizons;
    let p = load_policy(spec, &horizons).with_context(|| format!("loading {what} {spec:?}"))?;
    Ok(Arc::from(p))
}

/// The three-tier thresholds saved by `gvla eval` (`tiers.json`).
fn read_tiers(path: &Path) -> anyhow::Result<TierCalibration> {
    let bytes =
        std::fs::read(path).with_context(|| format!("reading --tiers {}", path.display()))?;
    let c: TierCalibration = serde_json::from_slice(&bytes)
        .with_context(|| format!("parsing --tiers {}", path.display()))?;
    c.thresholds
        .check()
        .with_context(|| format!("--tiers {}", path.display()))?;
    Ok(c)
}

fn build(args: &Args, config: HybridConfig) -> anyhow::Result<HybridPolicy> {
    let base = open_policy(&args.policy, "--policy")?;
    let router = load_router(&args.governor)
        .with_context(|| format!("loading --governor {}", args.governor.display()))?;
    let dim = base.info().embedding_dim;
    if router.dim() != dim {
        bail!(
            "--governor {} expects embeddings of dimension {}, but --policy {} produces {dim}",
            args.governor.display(),
            router.dim(),
            args.policy
        );
    }
    let mut b = HybridPolicy::builder(base, Arc::from(router)).config(config);
    if let Some(r) = &args.reasoner {
        b = b.reasoner(open_policy(r, "--reasoner")?);
    }
    if let (Some(z), Some(t)) = (&args.latent, &args.tiers) {
        let tiers = read_tiers(t)?;
        let student = open_policy(&z.display().to_string(), "--latent")?;
        b = b.latent(student, tiers.thresholds);
    }
    if let Some(ms) = args.test_slow_delay_ms {
        tracing::warn!(ms, "TEST INSTRUMENTATION: every slow path is delayed");
        b = b.inject_slow_delay(Duration::from_millis(ms));
    }
    Ok(b.build()?)
}

pub fn run(args: Args) -> anyhow::Result<()> {
    let config = HybridConfig {
        fast_plan: fast_plan(&args.fast_plan)?,
        decode: DecodeOptions {
            max_reasoning_tokens: args.max_reasoning_tokens,
            ..DecodeOptions::default()
        },
        // The horizons the service parses requests with (`open_policy`'s).
        horizons: ServerConfig::default().horizons,
    };
    if let Some(out) = &args.write_requests {
        return write_requests(&args, out);
    }
    if args.bench {
        return bench(&args, &config);
    }
    if args.bench_batch {
        return bench_batch(&args, config);
    }
    let hybrid = Arc::new(build(&args, config)?);
    let mut server = ServerConfig {
        max_queue: args.max_queue,
        request_timeout_ms: args.timeout_ms,
        max_body_bytes: args.max_body_bytes,
        shutdown_grace_ms: args.shutdown_grace_ms,
        header_timeout_ms: args.header_timeout_ms,
        body_timeout_ms: args.body_timeout_ms,
        body_min_rate: args.body_min_rate,
        auth_token: read_token(args.auth_token_file.as_deref())?,
        batch: BatchConfig {
            enabled: !args.no_batch,
            window_ms: args.batch_window_ms,
            max_batch: args.max_batch,
            max_rows: args.max_rows,
        },
        ..ServerConfig::default()
    };
    if let Some(n) = args.max_concurrency {
        server.max_concurrency = n;
    }
    serve_until_signal(hybrid, server, &args.addr)?;
    Ok(())
}

/// The bearer token of `--auth-token-file` (surrounding whitespace trimmed; empty refused).
fn read_token(path: Option<&Path>) -> anyhow::Result<Option<String>> {
    let Some(p) = path else { return Ok(None) };
    let text = std::fs::read_to_string(p)
        .with_context(|| format!("reading --auth-token-file {}", p.display()))?;
    let token = text.trim();
    if token.is_empty() {
        bail!("--auth-token-file {}: the file is empty", p.display());
    }
    Ok(Some(token.to_string()))
}

/// `n` decisions spread over the whole dataset (not just its first scene).
fn sample_decisions(dir: &Path, n: usize) -> anyhow::Result<(Horizons, Vec<Decision>)> {
    let gvla_data::Dataset { meta, decisions } = gvla_data::load_decisions(dir)
        .with_context(|| format!("loading --bench-data {}", dir.display()))?;
    if decisions.is_empty() {
        bail!("--bench-data {}: no decisions", dir.display());
    }
    let step = (decisions.len() / n.max(1)).max(1);
    let sample = decisions.into_iter().step_by(step).take(n).collect();
    Ok((meta.horizons, sample))
}

fn bench_contexts(dir: &Path, n: usize) -> anyhow::Result<Vec<Context>> {
    let (horizons, decisions) = sample_decisions(dir, n)?;
    contexts_of(&decisions, &horizons)
}

/// The policy contexts of `decisions`.
fn contexts_of(decisions: &[Decision], horizons: &Horizons) -> anyhow::Result<Vec<Context>> {
    decisions
        .iter()
        .map(|d| decision_context(d, horizons).with_context(|| format!("decision {}", d.id)))
        .collect()
}

/// A benchmark report: printed as JSON, and written atomically to `out` where given.
fn print_report(report: &impl serde::Serialize, out: Option<&Path>) -> anyhow::Result<()> {
    let json = serde_json::to_string_pretty(report)?;
    println!("{json}");
    if let Some(out) = out {
        gvla_data::write_atomic(out, format!("{json}\n").as_bytes())?;
    }
    Ok(())
}

fn write_requests(args: &Args, out: &Path) -> anyhow::Result<()> {
    let dir = args
        .bench_data
        .as_ref()
        .context("--write-requests needs --bench-data DIR")?;
    let mode = RouteMode::parse(&args.requests_mode).with_context(|| {
        format!(
            "--requests-mode {:?}: expected auto, fast or slow",
            args.requests_mode
        )
    })?;
    let (_, decisions) = sample_decisions(dir, args.bench_n)?;
    let mut text = String::new();
    for d in &decisions {
        let body = plan_request_json(&d.image_png, &d.history, mode, None);
        text.push_str(&serde_json::to_string(&body)?);
        text.push('\n');
    }
    gvla_data::write_atomic(out, text.as_bytes())?;
    eprintln!("wrote {} requests to {}", decisions.len(), out.display());
    Ok(())
}

fn bench(args: &Args, config: &HybridConfig) -> anyhow::Result<()> {
    let dir = args
        .bench_data
        .as_ref()
        .context("--bench needs --bench-data DIR (a `gvla sim` dataset)")?;
    let contexts = bench_contexts(dir, args.bench_n)?;
    let lazy = build(args, with_fast_plan(config, FastPlanPolicy::Lazy))?;
    let eager = build(args, with_fast_plan(config, FastPlanPolicy::Eager))?;
    eprintln!(
        "gvla serve --bench: {} decisions x {} reps, slow path {}",
        contexts.len(),
        args.bench_reps,
        lazy.slow_path().as_str()
    );
    let report = bench_routing(&lazy, &eager, &contexts, args.bench_reps)?;
    print_report(&report, args.bench_out.as_deref())
}

/// `--bench-batch`'s report: the batching figures, and what parsing a request body costs
/// (the share of a served decision that batching cannot touch).
#[derive(serde::Serialize)]
struct BatchBench {
    batching: BatchBenchReport,
    /// Median over bodies and repetitions: JSON, base64 and image decoding of one request.
    request_parse_ms: f64,
    /// (parse + unbatched ms) / (parse + ms at each size): the per-core ceiling of a
    /// batched server over an unbatched one, before HTTP and the load generator.
    speedup_with_parse: Vec<(usize, f64)>,
}

fn bench_batch(args: &Args, config: HybridConfig) -> anyhow::Result<()> {
    let dir = args
        .bench_data
        .as_ref()
        .context("--bench-batch needs --bench-data DIR (a `gvla sim` dataset)")?;
    let mode = RouteMode::parse(&args.requests_mode)
        .with_context(|| format!("--requests-mode {:?}", args.requests_mode))?;
    let (horizons, decisions) = sample_decisions(dir, args.bench_n)?;
    let bodies = decisions
        .iter()
        .map(|d| serde_json::to_vec(&plan_request_json(&d.image_png, &d.history, mode, None)))
        .collect::<Result<Vec<_>, _>>()?;
    let contexts = contexts_of(&decisions, &horizons)?;
    let hybrid = build(args, config)?;
    eprintln!(
        "gvla serve --bench-batch: {} decisions ({}) x {} reps, sizes 1 and {:?}, one thread",
        contexts.len(),
        mode.as_str(),
        args.bench_reps,
        args.bench_sizes
    );
    // One thread, as a lane runs (its rows are not split over a pool).
    let pool = rayon::ThreadPoolBuilder::new().num_threads(1).build()?;
    let (sizes, rows) = (&args.bench_sizes, args.max_rows);
    let batching =
        pool.install(|| bench_batching(&hybrid, &contexts, mode, sizes, rows, args.bench_reps))?;
    let mut parse_ms = Vec::new();
    for _ in 0..args.bench_reps.max(1) {
        for (i, b) in bodies.iter().enumerate() {
            let t = std::time::Instant::now();
            let req = parse_plan_request(b, &horizons).with_context(|| format!("body {i}"))?;
            build_context(&req.image_bytes, req.history, &horizons)
                .with_context(|| format!("body {i}"))?;
            parse_ms.push(t.elapsed().as_secs_f64() * 1e3);
        }
    }
    let request_parse_ms = gvla_core::median(&parse_ms).unwrap_or(f64::NAN);
    let base = batching
        .sizes
        .first()
        .map_or(f64::NAN, |r| r.ms_per_decision);
    let speedup_with_parse = batching
        .sizes
        .iter()
        .map(|r| {
            let s = (request_parse_ms + base) / (request_parse_ms + r.ms_per_decision);
            (r.max_batch, s)
        })
        .collect();
    let report = BatchBench {
        batching,
        request_parse_ms,
        speedup_with_parse,
    };
    print_report(&report, args.bench_out.as_deref())
}
