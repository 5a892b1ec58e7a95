//! `gvla demo`: the whole GovernorVLA loop on the embedded default, one stage after the
//! other, through the same library calls as the individual subcommands. Every stage caches
//! its artifacts under `--out` (see `stages.rs`), so a rerun resumes.

mod crossfit;
mod examples;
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
    #[arg(long, default_value = "full")]
    pub preset: String,
    /// Output directory (artifacts, caches, report).
    #[arg(long, default_value = "runs/demo")]
    pub out: PathBuf,
    /// Master seed of every random step.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// A JSON `DemoConfig` overriding the preset (missing fields take the preset's defaults).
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
}

pub fn run(args: Args) -> Result<()> {
    let cfg = match &args.config {
        Some(path) => {
            let text = std::fs::read_to_string(path)
                .map_err(|e| anyhow::anyhow!("reading {}: {e}", path.display()))?;
            serde_json::from_str::<DemoConfig>(&text)
                .map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?
        }
        None => match DemoConfig::preset(&args.preset) {
            Some(c) => c.with_seed(args.seed),
            None => bail!(
                "unknown preset `{}` (expected `full` or `quick`)",
                args.preset
            ),
        },
    };
    if args.seeds == 1 && !args.aggregate_only {
        return pipeline::run(&cfg, &args.out, !args.no_progress);
    }
    let list: Vec<u64> = (0..args.seeds).map(|k| cfg.seed + k).collect();
    if !args.aggregate_only {
        for &s in &list {
            println!("== seed {s} ==");
            let c = cfg.clone().with_seed(s);
            pipeline::run(&c, &seeds::seed_dir(&args.out, s), !args.no_progress)?;
        }
    }
    println!("{}", seeds::aggregate(&args.out, &list)?);
    println!("across seeds: {}", args.out.join("seeds.md").display());
    Ok(())
}
