//! `gvla demo`: the whole GovernorVLA loop on the embedded default, one stage after the
//! other, through the same library calls as the individual subcommands. Every stage caches
//! its artifacts under `--out` (see `stages.rs`), so a rerun resumes.

mod closed_loop;
mod crossfit;
mod examples;
mod flow;
mod latent;
mod pipeline;
mod preset;
mod report;
mod seeds;
mod stages;
mod summary;

use anyhow::{bail, Result};
use std::path::PathBuf;

pub use preset::DemoConfig;

#[derive(clap::Args, Debug, Clone)]
pub struct Args {
    /// `full` (the README's run) or `quick` (CI-sized).
    #[arg(long, default_value = "full", value_parser = ["full", "quick"])]
    pub preset: String,
    /// Output directory (artifacts, caches, report).
    #[arg(long, default_value = "runs/demo")]
    pub out: PathBuf,
    /// Master seed of every random step (default: the --config file's seed, else 1).
    #[arg(long)]
    pub seed: Option<u64>,
    /// A JSON `DemoConfig` overriding fields of --preset (nested objects merge field by
    /// field; missing fields keep the preset's values).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Run the loop for this many master seeds (`--seed`, `--seed`+1, …) into `OUT/seed-S/`
    /// and write the seed means with 95 % intervals to `OUT/seeds.md` / `OUT/seeds.json`.
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u64).range(1..=10))]
    pub seeds: u64,
    /// Only aggregate the finished `OUT/seed-S/` runs of `--seeds` (no training).
    #[arg(long)]
    pub aggregate_only: bool,
    /// Hide progress bars (logs only).
    #[arg(long)]
    pub no_progress: bool,
    /// Reuse a cached stage that another build of `gvla` wrote when its settings match (by
    /// default such a stage reruns: the cache keys on settings, not on code). Use it only
    /// when the code change does not touch those stages; the report marks them.
    #[arg(long)]
    pub reuse_other_builds: bool,
}

pub fn run(args: Args) -> Result<()> {
    let cfg = config(&args)?;
    let build = stages::Build::current(args.reuse_other_builds)?;
    if args.seeds == 1 && !args.aggregate_only {
        return pipeline::run(&cfg, &args.out, !args.no_progress, &build);
    }
    let list: Vec<u64> = (0..args.seeds).map(|k| cfg.seed + k).collect();
    if !args.aggregate_only {
        for &s in &list {
            println!("== seed {s} ==");
            let c = cfg.clone().with_seed(s);
            let dir = seeds::seed_dir(&args.out, s);
            pipeline::run(&c, &dir, !args.no_progress, &build)?;
        }
    }
    println!("{}", seeds::aggregate(&args.out, &list)?);
    println!("across seeds: {}", args.out.join("seeds.md").display());
    Ok(())
}

/// The preset under the master seed (`--seed`, else the `--config` file's `seed`, else 1),
/// overlaid with the `--config` file: seeds the file sets for one stage explicitly win,
/// every other stage's seed derives from the master seed.
fn config(args: &Args) -> Result<DemoConfig> {
    let Some(preset) = DemoConfig::preset(&args.preset) else {
        bail!(
            "unknown preset `{}` (expected `full` or `quick`)",
            args.preset
        );
    };
    let Some(path) = &args.config else {
        return Ok(preset.with_seed(args.seed.unwrap_or(1)));
    };
    let text = std::fs::read_to_string(path)
        .map_err(|e| anyhow::anyhow!("reading {}: {e}", path.display()))?;
    let mut overlay: serde_json::Value =
        serde_json::from_str(&text).map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
    let file_seed = overlay.get("seed").and_then(serde_json::Value::as_u64);
    let seed = args.seed.or(file_seed).unwrap_or(1);
    if let Some(o) = overlay.as_object_mut() {
        o.insert("seed".into(), seed.into());
    }
    let mut merged = serde_json::to_value(preset.with_seed(seed))?;
    crate::overlay::merge(&mut merged, overlay);
    serde_json::from_value::<DemoConfig>(merged)
        .map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))
}
