//! `gvla data`: import logs recorded elsewhere, summarise a dataset, draw decisions.

use anyhow::Context;
use std::path::PathBuf;

#[derive(clap::Args, Debug, Clone)]
pub struct Args {
    #[command(subcommand)]
    pub cmd: DataCmd,
}

#[derive(clap::Subcommand, Debug, Clone)]
pub enum DataCmd {
    /// Counts, event and manoeuvre frequencies, speed/curvature/motion distributions.
    Stats(StatsArgs),
    /// Draw decisions: image enlarged with history and future, facts beside.
    Show(ShowArgs),
    /// Import logs in the interchange layout (docs/data.md) into a decision dataset.
    Import(ImportArgs),
}

#[derive(clap::Args, Debug, Clone)]
pub struct StatsArgs {
    /// Dataset directory.
    pub dir: PathBuf,
    /// Print JSON instead of a table.
    #[arg(long)]
    pub json: bool,
}

#[derive(clap::Args, Debug, Clone)]
pub struct ShowArgs {
    /// Dataset directory.
    pub dir: PathBuf,
    /// Decision ids (repeatable); without any, the first decision.
    #[arg(long = "decision")]
    pub decisions: Vec<String>,
    /// Or pick decisions tagged with these events (comma-separated: `none,cut_in,...`).
    #[arg(long)]
    pub event: Option<String>,
    /// How many decisions to pick with --event (or from the start).
    #[arg(long, default_value_t = 1)]
    pub count: usize,
    /// Output PNG.
    #[arg(long)]
    pub out: PathBuf,
}

#[derive(clap::Args, Debug, Clone)]
pub struct ImportArgs {
    /// Interchange directory: one folder per scene with poses.csv, frames.csv, optional meta.json.
    #[arg(long)]
    pub from: PathBuf,
    /// Output dataset directory.
    #[arg(long)]
    pub out: PathBuf,
    /// Region for scenes whose meta.json declares none.
    #[arg(long, default_value = "imported")]
    pub region: String,
    /// Image width and height of the dataset (frames are resized).
    #[arg(long, default_value_t = 96)]
    pub image_size: u32,
}

pub fn run(args: Args) -> anyhow::Result<()> {
    match args.cmd {
        DataCmd::Stats(a) => {
            let gvla_data::Dataset { meta, decisions } = gvla_data::load_decisions(&a.dir)?;
            let stats = gvla_data::dataset_stats(&meta, &decisions);
            if a.json {
                println!("{}", serde_json::to_string_pretty(&stats)?);
            } else {
                print!("{}", stats.to_text());
            }
            Ok(())
        }
        DataCmd::Show(a) => {
            let gvla_data::Dataset { meta, decisions } = gvla_data::load_decisions(&a.dir)?;
            let picked: Vec<&gvla_data::Decision> = if let Some(evs) = &a.event {
                // Comma-separated kinds: `count` decisions of each, in the order given.
                let mut out = Vec::new();
                for ev in evs.split(',').map(str::trim) {
                    let found: Vec<_> = decisions
                        .iter()
                        .filter(|d| d.facts.event.as_str() == ev)
                        .take(a.count)
                        .collect();
                    anyhow::ensure!(
                        !found.is_empty(),
                        "no decision with event `{ev}` in {}",
                        a.dir.display()
                    );
                    out.extend(found);
                }
                out
            } else if a.decisions.is_empty() {
                decisions.iter().take(a.count).collect()
            } else {
                a.decisions
                    .iter()
                    .map(|id| {
                        decisions
                            .iter()
                            .find(|d| &d.id == id)
                            .with_context(|| format!("no decision `{id}` in {}", a.dir.display()))
                    })
                    .collect::<anyhow::Result<_>>()?
            };
            gvla_data::show_decisions(&meta, &picked, &a.out)?;
            eprintln!("wrote {}", a.out.display());
            Ok(())
        }
        DataCmd::Import(a) => {
            let cfg = gvla_data::ImportConfig {
                image_width: a.image_size,
                image_height: a.image_size,
                default_region: a.region.clone(),
                ..gvla_data::ImportConfig::default()
            };
            let meta = gvla_data::import_logs(&a.from, &a.out, &cfg)?;
            eprintln!(
                "imported {} decisions from {} scenes ({}) into {}",
                meta.decisions,
                meta.scenes,
                meta.region,
                a.out.display()
            );
            Ok(())
        }
    }
}
