//! `gvla sim`: generate a decision dataset with the built-in scenario generator, or audit the
//! expert (collisions, throughput) over many scenes.

use anyhow::Context;
use gvla_data::{Region, SimConfig};
use std::path::PathBuf;

#[derive(clap::Args, Debug, Clone)]
pub struct Args {
    /// Region: `us` (training) or `de` (withheld transfer region).
    #[arg(long, default_value = "us", value_parser = ["us", "de"])]
    pub region: String,
    /// Number of 20 s scenes.
    #[arg(long, default_value_t = 200)]
    pub scenes: usize,
    /// Master seed; the same seed gives byte-identical output.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Index of the first scene: scenes FIRST..FIRST+SCENES of the seed's stream, so a later
    /// run draws more scenes of the same distribution with no scene or id repeated.
    #[arg(long, default_value_t = 0, conflicts_with = "audit")]
    pub first_scene: usize,
    /// Output dataset directory (required unless --audit).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Generator configuration (JSON, any subset of fields; defaults otherwise).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Simulate without writing a dataset: count expert collisions and measure throughput;
    /// fails when the expert collided.
    #[arg(long)]
    pub audit: bool,
    /// With --audit: also run the same scenes on one thread first (the baseline) and report
    /// the speed-up of the parallel run against it.
    #[arg(long)]
    pub bench: bool,
    /// Print the audit report as JSON.
    #[arg(long)]
    pub json: bool,
    /// Hide the progress bar.
    #[arg(long)]
    pub quiet: bool,
}

pub fn load_config(path: Option<&PathBuf>) -> anyhow::Result<SimConfig> {
    match path {
        None => Ok(SimConfig::default()),
        Some(p) => {
            let text =
                std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?;
            serde_json::from_str(&text)
                .with_context(|| format!("{}: invalid generator config", p.display()))
        }
    }
}

pub fn run(args: Args) -> anyhow::Result<()> {
    let region: Region = args.region.parse()?;
    let cfg = load_config(args.config.as_ref())?;
    let progress = crate::progress::progress(args.quiet);
    if args.audit {
        let baseline = if args.bench {
            Some(gvla_data::audit_on_threads(
                &cfg,
                region,
                args.scenes,
                args.seed,
                1,
                &*progress,
            )?)
        } else {
            None
        };
        let r = gvla_data::audit(&cfg, region, args.scenes, args.seed, &*progress)?;
        if let Some(b) = &baseline {
            anyhow::ensure!(
                b.collisions == r.collisions && b.decisions == r.decisions,
                "1-thread and parallel runs disagree"
            );
            println!(
                "baseline 1 thread: {:.0} sim-s/s ({:.2} s); {} threads: {:.0} sim-s/s ({:.2} s); speed-up {:.2}x",
                b.simulated_s_per_wall_s, b.wall_s, r.threads, r.simulated_s_per_wall_s, r.wall_s, b.wall_s / r.wall_s.max(1e-9)
            );
        }
        if args.json {
            println!("{}", serde_json::to_string_pretty(&r)?);
        } else {
            println!(
                "{}: {} scenes, {} decisions, {} expert collisions; {:.0} simulated s in {:.2} wall s = {:.0} sim-s/s on {} threads (images included)",
                r.region, r.scenes, r.decisions, r.collisions, r.simulated_s, r.wall_s, r.simulated_s_per_wall_s, r.threads
            );
            for (k, n) in &r.events_drawn {
                println!(
                    "  event {k}: drawn {n}, fired {}",
                    r.events_fired.get(k).copied().unwrap_or(0)
                );
            }
            for (scene, what) in &r.collision_scenes {
                println!("  collision in scene {scene}: {}", what.join(", "));
            }
        }
        anyhow::ensure!(
            r.collisions == 0,
            "the expert collided {} times",
            r.collisions
        );
        return Ok(());
    }
    let out = args.out.context("--out DIR is required (or use --audit)")?;
    let start = std::time::Instant::now();
    let scenes = args.first_scene..args.first_scene.saturating_add(args.scenes);
    let meta = gvla_data::simulate_range_to_dir(&cfg, region, scenes, args.seed, &out, &*progress)?;
    eprintln!(
        "wrote {} decisions from {} {} scenes to {} in {:.1} s",
        meta.decisions,
        meta.scenes,
        meta.region,
        out.display(),
        start.elapsed().as_secs_f64()
    );
    Ok(())
}
