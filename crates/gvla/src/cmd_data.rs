//! `gvla data`: import logs recorded elsewhere or a LeRobot v3 dataset, export to LeRobot
//! v3, summarise a dataset, draw decisions.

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
    /// Import logs in the interchange layout (docs/data.md), or a LeRobot v3 dataset
    /// (`--format lerobot`), into a decision dataset.
    Import(ImportArgs),
    /// Export a decision dataset to another format (`--format lerobot`: LeRobot v3.0).
    Export(ExportArgs),
}

/// Dataset formats outside gvla.
#[derive(clap::ValueEnum, Debug, Clone, Copy, PartialEq, Eq)]
pub enum Format {
    /// The interchange layout of logs (one folder per scene, poses.csv + frames.csv).
    Logs,
    /// LeRobot v3.0 (meta/info.json, meta/episodes/, data/chunk-*/file-*.parquet).
    Lerobot,
}

#[derive(clap::Args, Debug, Clone)]
pub struct ExportArgs {
    /// The format written.
    #[arg(long, value_enum)]
    pub format: Format,
    /// Decision dataset directory.
    #[arg(long)]
    pub data: PathBuf,
    /// Output directory (must not hold a dataset already).
    #[arg(long)]
    pub out: PathBuf,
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
    /// Interchange directory: one folder per scene with poses.csv, frames.csv, optional
    /// meta.json; or a LeRobot v3 dataset with `--format lerobot`.
    #[arg(long)]
    pub from: PathBuf,
    /// The format read.
    #[arg(long, value_enum, default_value = "logs")]
    pub format: Format,
    /// LeRobot: the camera feature used as the front view (default
    /// `observation.images.front`, else the only camera).
    #[arg(long)]
    pub camera: Option<String>,
    /// Output dataset directory.
    #[arg(long)]
    pub out: PathBuf,
    /// Region for scenes whose meta.json declares none.
    #[arg(long, default_value = "imported")]
    pub region: String,
    /// Image width and height of the dataset (frames are resized).
    #[arg(long, default_value_t = 96)]
    pub image_size: u32,
    /// Waypoint period t_s, s (the log's own period for a 2 Hz log: 0.5).
    #[arg(long, default_value_t = 0.25)]
    pub dt: f64,
    /// History waypoints H_past (T_hist = (H_past − 1) · t_s); default: T_hist = 2 s.
    #[arg(long)]
    pub past_steps: Option<usize>,
    /// Future waypoints H.
    #[arg(long, default_value_t = 24)]
    pub future_steps: usize,
    /// Time between two decisions of one scene, s.
    #[arg(long, default_value_t = 1.0)]
    pub stride: f64,
    /// Largest gap between two pose samples, s (default max(0.3, 1.2 · t_s)).
    #[arg(long)]
    pub max_pose_gap: Option<f64>,
}

impl ImportArgs {
    /// The import settings these flags give.
    fn config(&self) -> gvla_data::ImportConfig {
        let horizons = gvla_core::Horizons {
            dt_s: self.dt,
            future_steps: self.future_steps,
            history_s: self
                .past_steps
                .map_or(2.0, |n| n.saturating_sub(1) as f64 * self.dt),
            stride_s: self.stride,
        };
        gvla_data::ImportConfig {
            horizons,
            image_width: self.image_size,
            image_height: self.image_size,
            default_region: self.region.clone(),
            max_pose_gap_s: self.max_pose_gap,
        }
    }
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
            let cfg = a.config();
            let meta = match a.format {
                Format::Logs => gvla_data::import_logs(&a.from, &a.out, &cfg)?,
                Format::Lerobot => {
                    gvla_data::import_lerobot(&a.from, &a.out, &cfg, a.camera.as_deref())?
                }
            };
            eprintln!(
                "imported {} decisions from {} scenes ({}) into {}",
                meta.decisions,
                meta.scenes,
                meta.region,
                a.out.display()
            );
            Ok(())
        }
        DataCmd::Export(a) => export(a),
    }
}

/// `gvla data export`: a decision dataset → LeRobot v3.0.
fn export(a: ExportArgs) -> anyhow::Result<()> {
    anyhow::ensure!(
        a.format == Format::Lerobot,
        "--format logs is an import format; export writes `lerobot`"
    );
    let ds = gvla_data::load_decisions(&a.data)?;
    let info = gvla_data::export_lerobot(&ds, &a.out)?;
    eprintln!(
        "exported {} frames in {} episodes (LeRobot {}, {} fps) to {}",
        info.total_frames,
        info.total_episodes,
        info.codebase_version,
        info.fps,
        a.out.display()
    );
    Ok(())
}
