//! `gvla closed-loop`: drive the policy in the built-in simulator (docs/closed-loop.md) and
//! score every strategy — expert, expert replay, π_b only, and with a governor π_s only,
//! the governor hybrid and random routing at its rate — on the same scenes.

use crate::cmd_policy::load_policy;
use anyhow::{bail, Context as _};
use gvla_closedloop::{
    markdown, run_closed_loop, write_report, ClosedLoopConfig, LatencyModel, LoopConfig, Policies,
    REPORT_JSON, REPORT_MD,
};
use gvla_core::Horizons;
use gvla_data::Region;
use gvla_governor::load_router;
use gvla_hybrid::HybridPolicy;
use gvla_policy::Policy;
use std::path::PathBuf;
use std::sync::Arc;

#[derive(clap::Args, Debug, Clone)]
pub struct Args {
    /// Base (fast) policy: a micro VLA checkpoint directory, `constant-velocity`, or a
    /// mean-trajectory .json file.
    #[arg(long)]
    pub policy: String,
    /// Separate slow policy (theta_s != theta_b); without it the base's own slow mode.
    #[arg(long)]
    pub reasoner: Option<String>,
    /// Router directory (`gvla governor train` output). Without it only the expert, the
    /// expert replay and π_b only run.
    #[arg(long, alias = "router")]
    pub governor: Option<PathBuf>,
    /// Region of the scenes.
    #[arg(long, default_value = "de", value_parser = ["us", "de"])]
    pub region: String,
    /// Number of scenes (scene i is scene i of `gvla sim` under the same seed).
    #[arg(long, default_value_t = 50)]
    pub scenes: usize,
    /// Master seed of the scenes (and of the random router and the bootstrap).
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Output directory: closed_loop.md and closed_loop.json.
    #[arg(long)]
    pub out: PathBuf,
    /// Multiplies every decision latency (e.g. to emulate a slower real VLM).
    #[arg(long, default_value_t = 1.0)]
    pub latency_scale: f64,
    /// Configured fast-tier latency, ms (with --slow-ms): reproducible runs. Without both,
    /// each decision's measured wall time is its latency.
    #[arg(long, requires = "slow_ms")]
    pub fast_ms: Option<f64>,
    /// Configured slow-tier latency, ms (with --fast-ms).
    #[arg(long, requires = "fast_ms")]
    pub slow_ms: Option<f64>,
    /// Scene-bootstrap resamples for the 95 % intervals (0: none).
    #[arg(long, default_value_t = 1000)]
    pub resamples: usize,
    /// Generator configuration (JSON, any subset of fields), as for `gvla sim`.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Target activation rates of the score-vs-activation curve's extra governor
    /// thresholds (read off the governor's closed-loop scores), comma-separated; `none`
    /// for no extra thresholds.
    #[arg(long, default_value = "0.1,0.3,0.6", value_parser = parse_rates)]
    pub curve_rates: Rates,
    /// Calibration scenes (after the evaluated ones) on which the latency-scaled
    /// governor's α is re-picked; 0: no latency-scaled governor.
    #[arg(long, default_value_t = 0)]
    pub calib_scenes: usize,
    /// Skip the replay picture and the curve.
    #[arg(long)]
    pub no_pictures: bool,
    /// Hide the progress bar.
    #[arg(long)]
    pub quiet: bool,
}

/// Comma-separated rates (clap stores the whole list as one value).
#[derive(Debug, Clone)]
pub struct Rates(pub Vec<f64>);

fn parse_rates(s: &str) -> Result<Rates, String> {
    if s == "none" || s.is_empty() {
        return Ok(Rates(Vec::new()));
    }
    s.split(',')
        .map(|x| {
            let r: f64 = x.trim().parse().map_err(|e| format!("{x:?}: {e}"))?;
            if (0.0..=1.0).contains(&r) {
                Ok(r)
            } else {
                Err(format!("rate {r} is not in [0, 1]"))
            }
        })
        .collect::<Result<Vec<_>, _>>()
        .map(Rates)
}

fn open_policy(spec: &str, what: &str, horizons: &Horizons) -> anyhow::Result<Arc<dyn Policy>> {
    let p = load_policy(spec, horizons).with_context(|| format!("loading {what} {spec:?}"))?;
    Ok(Arc::from(p))
}

fn policies(args: &Args, horizons: &Horizons) -> anyhow::Result<Policies> {
    let base = open_policy(&args.policy, "--policy", horizons)?;
    let Some(dir) = &args.governor else {
        if args.reasoner.is_some() {
            bail!("--reasoner needs --governor (the slow strategies run in the hybrid runtime)");
        }
        return Ok(Policies { base, hybrid: None });
    };
    let router =
        load_router(dir).with_context(|| format!("loading --governor {}", dir.display()))?;
    let dim = base.info().embedding_dim;
    if router.dim() != dim {
        bail!(
            "--governor {} expects embeddings of dimension {}, but --policy {} produces {dim}",
            dir.display(),
            router.dim(),
            args.policy
        );
    }
    let mut b = HybridPolicy::builder(base.clone(), Arc::from(router));
    if let Some(r) = &args.reasoner {
        b = b.reasoner(open_policy(r, "--reasoner", horizons)?);
    }
    let hybrid = b.build()?;
    Ok(Policies {
        base,
        hybrid: Some(Arc::new(hybrid)),
    })
}

pub fn run(args: Args) -> anyhow::Result<()> {
    let region: Region = args.region.parse()?;
    let sim = crate::cmd_sim::load_config(args.config.as_ref())?;
    let latency = match (args.fast_ms, args.slow_ms) {
        (Some(fast_ms), Some(slow_ms)) => LatencyModel::PerTier { fast_ms, slow_ms },
        _ => LatencyModel::Measured,
    };
    let cfg = ClosedLoopConfig {
        region,
        scenes: args.scenes,
        seed: args.seed,
        looping: LoopConfig {
            latency,
            latency_scale: args.latency_scale,
            ..LoopConfig::default()
        },
        resamples: args.resamples,
        curve_rates: args.curve_rates.0.clone(),
        calib_scenes: args.calib_scenes,
        picture: !args.no_pictures,
        sim,
    };
    let policies = policies(&args, &cfg.sim.horizons)?;
    let progress = crate::progress::progress(args.quiet);
    let report = run_closed_loop(&cfg, Some(&policies), &*progress)?;
    write_report(&report, &args.out)?;
    let pictures = if args.no_pictures {
        Vec::new()
    } else {
        crate::closed_loop_plots::write_pictures(&report, &args.out)?
    };
    print!("{}", markdown(&report));
    eprintln!(
        "wrote {} and {} in {}",
        REPORT_MD,
        REPORT_JSON,
        args.out.display()
    );
    for p in pictures {
        eprintln!("wrote {}", p.display());
    }
    Ok(())
}
