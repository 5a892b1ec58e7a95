//! The demo's stages, in the paper's order (§IV-D, §V).

use super::flow::Ctx;
use super::preset::DemoConfig;
use super::stages::{Build, Stages};
use super::{closed_loop, examples, latent, report, summary};
use anyhow::{Context as _, Result};
use gvla_core::{Horizons, LongTail};
use gvla_data::write_atomic;
use gvla_data::{
    is_val_scene, load_decisions, read_scored, split_by_scene, write_scored, Dataset, Decision,
    ScoredDecision,
};
use gvla_governor::{epsilon_90, Governor};
use gvla_policy::{label_cot, score_decisions, Policy, ScoreMode, ScoreOptions};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// Stages `run` walks through (the progress lines count `[k/STAGES]`).
const STAGES: usize = 16;

/// Where every artifact of a demo run lives.
pub struct Layout {
    pub root: PathBuf,
}

impl Layout {
    pub fn data(&self, region: &str) -> PathBuf {
        self.root.join("data").join(region)
    }
    pub fn model(&self, name: &str) -> PathBuf {
        self.root.join("models").join(name)
    }
    pub fn scored(&self, name: &str) -> PathBuf {
        self.root.join("scored").join(format!("{name}.parquet"))
    }
    pub fn shards(&self, name: &str) -> PathBuf {
        self.root.join("scored").join(format!("{name}.shards"))
    }
}

#[derive(Serialize, Deserialize)]
pub struct Curation {
    pub epsilon_90: f64,
    pub long_tail: usize,
    pub population: usize,
}

pub(super) fn load(dir: &Path) -> Result<Dataset> {
    Ok(load_decisions(dir)?)
}

pub(super) fn us_split(cfg: &DemoConfig, l: &Layout) -> Result<(Vec<Decision>, Vec<Decision>)> {
    Ok(split_by_scene(
        load(&l.data("us"))?.decisions,
        cfg.val_fraction,
        cfg.seed,
    ))
}

fn ids(ds: &[Decision]) -> std::collections::HashSet<String> {
    ds.iter().map(|d| d.id.clone()).collect()
}

/// Scores `ds` (of a dataset with horizons `h`) with `fast` (and `slow`, in `Both` mode) into
/// `name.parquet`, resumable by shard; the summary's long-tail figures on `long_tail` (the
/// `us` training scenes' ε_90) where it is known.
#[allow(clippy::too_many_arguments)]
pub(super) fn score_into(
    l: &Layout,
    name: &str,
    fast: &dyn Policy,
    slow: Option<&dyn Policy>,
    ds: &[Decision],
    h: &Horizons,
    opts: &ScoreOptions,
    (progress, long_tail): (bool, Option<LongTail>),
) -> Result<gvla_policy::ScoreSummary> {
    std::fs::create_dir_all(l.root.join("scored"))?;
    let bars = crate::progress::progress(!progress);
    let (rows, mut s) = score_decisions(fast, slow, ds, h, opts, Some(&l.shards(name)), &*bars)?;
    if let Some(lt) = long_tail {
        s.set_long_tail(&rows, lt);
    }
    write_scored(&l.scored(name), &rows)?;
    Ok(s)
}

pub fn run(cfg: &DemoConfig, out: &Path, progress: bool, build: &Build) -> Result<()> {
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    // A killed earlier run may have left temp files anywhere in the tree.
    gvla_data::remove_stale_temps_below(out)?;
    write_atomic(
        &out.join("demo_config.json"),
        &serde_json::to_vec_pretty(cfg)?,
    )?;
    let l = Layout {
        root: out.to_path_buf(),
    };
    let mut st = Stages::new(out, STAGES, build.clone())?;
    let fast_opts = ScoreOptions {
        mode: ScoreMode::Fast,
        ..cfg.score.clone()
    };
    let both_opts = ScoreOptions {
        mode: ScoreMode::Both,
        ..cfg.score.clone()
    };
    let cx = Ctx {
        cfg,
        l: &l,
        progress,
        fast_opts: &fast_opts,
        both_opts: &both_opts,
    };
    let (us, de) = cx.simulate(&mut st)?;
    let base = cx.train_base(&mut st, &us)?;
    let score_us = cx.score_us(&mut st, &base)?;
    let curate = st.run("curate-long-tail", &score_us.fingerprint, || {
        curate(&l, cfg)
    })?;
    let reasoner = cx.train_reasoner(&mut st, &curate)?;
    let latent = cx.train_latent(&mut st, &reasoner)?;
    let long_tail = LongTail::new(curate.summary.epsilon_90);
    let score_eval = cx.score_eval(&mut st, (&us, &de), &reasoner, long_tail)?;
    let score_z = cx.score_latent(&mut st, &us, &latent, (&score_eval, long_tail))?;
    let crossfit = cx.crossfit(&mut st, &us, &score_us)?;
    let gov_scenes = cx.governor_scenes(&mut st, &base)?;
    let gov = cx.train_governor(&mut st, &crossfit, &curate, &gov_scenes)?;
    let cal = cx.calibrate(&mut st, &gov, &score_eval)?;
    let eval = cx.evaluate(&mut st, &cal, &score_z)?;

    let stage_log = st.log().to_vec();
    let rep = st.run("report", &(&eval.fingerprint, cfg.examples), || {
        let g = Governor::load(&l.root.join("governor"))?;
        let regions = region_summaries(&l, eval.summary.epsilon_90)?;
        let z = match latent.summary {
            Some(_) => Some(gvla_policy::LatentVla::load(&l.model("latent"))?),
            None => None,
        };
        let de = latent::table_name(&cx, "de");
        let ex = examples::draw(&l, &g, (&de, z.as_ref()), cfg.examples)?;
        let doc = report::Report {
            config: cfg,
            eval: &eval.summary.report,
            eval_summary: &eval.summary,
            regions: &regions,
            base: &base.summary,
            reasoner: &reasoner.summary,
            latent: latent.summary.as_ref(),
            latent_scores: &score_z.summary,
            governor: &gov.summary,
            calibration: &cal.summary,
            examples: &ex,
            curation: &curate.summary,
            stages: &stage_log,
        };
        doc.write(&l.root)?;
        Ok(doc.terminal())
    })?;
    println!("{}", rep.summary);
    // Last: nothing above depends on it, so it never changes Table I or an earlier stage.
    let deps = (cal.fingerprint.as_str(), reasoner.fingerprint.as_str());
    closed_loop::last_stage(&cx, &mut st, deps)?;
    println!("report: {}", l.root.join("report.md").display());
    Ok(())
}

/// The per-region policy summary of the report, under the one long-tail definition: base
/// ADE ≥ ε_90 of the `us` training scenes (`eps`), as in Table I.
fn region_summaries(l: &Layout, eps: f64) -> Result<Vec<summary::RegionSummary>> {
    let mut regions = Vec::new();
    for (name, scored, baselines) in [
        ("us_val", "us_val", "us_val"),
        ("de", "de", "de"),
        ("de_test", "de_test", "de"),
    ] {
        let rows = read_scored(&l.scored(scored))?;
        let cv = read_scored(&l.scored(&format!("{baselines}_cv")))?;
        let mt = read_scored(&l.scored(&format!("{baselines}_mean_traj")))?;
        regions.push(summary::summarise(name, eps, &rows, &cv, &mt)?);
    }
    Ok(regions)
}

/// (de calibration split, de test split): `de_calibration_fraction` of the `de` scenes, by a
/// seeded scene hash, calibrate the governor's rows b–d; Table I is evaluated on the rest.
pub(super) fn split_de(
    cfg: &DemoConfig,
    rows: Vec<ScoredDecision>,
) -> (Vec<ScoredDecision>, Vec<ScoredDecision>) {
    let seed = cfg.seed.wrapping_add(0xde_ca1);
    rows.into_iter()
        .partition(|r| is_val_scene(&r.scene_id, cfg.de_calibration_fraction, seed))
}

/// The `us` scenes the base policy trained on: ε_90's rows, the anomaly detectors' rows, and
/// the governor's first rows (its own fresh scenes follow, `Ctx::train_governor`); the
/// held-out `us` scenes stay unseen by every model and are used to calibrate α.
pub(super) fn governor_train_rows(cfg: &DemoConfig, l: &Layout) -> Result<Vec<ScoredDecision>> {
    train_rows(l, &us_split(cfg, l)?.0)
}

/// Dataset and scored-table name of the governor's fresh `us` scenes (`governor_scenes`).
pub(super) const GOVERNOR_SCENES: &str = "us_governor";

/// The fast scores of `train` (the `us` training split), in table order.
pub(super) fn train_rows(l: &Layout, train: &[Decision]) -> Result<Vec<ScoredDecision>> {
    let keep = ids(train);
    Ok(read_scored(&l.scored("us_fast"))?
        .into_iter()
        .filter(|r| keep.contains(&r.decision_id))
        .collect())
}

/// ε_90 of the base policy on the `us` training scenes and the chain-of-thought labels of the
/// top 10% (§IV-D), written to `curated/long_tail.jsonl` for people to read.
pub(super) fn curate(l: &Layout, cfg: &DemoConfig) -> Result<Curation> {
    let (train, _) = us_split(cfg, l)?;
    let rows = train_rows(l, &train)?;
    let long_tail = LongTail::new(epsilon_90(&rows)?);
    let hard: std::collections::HashMap<&str, f64> = rows
        .iter()
        .filter(|r| long_tail.contains(r.base_ade))
        .map(|r| (r.decision_id.as_str(), r.base_ade))
        .collect();
    let mut lines = Vec::new();
    for d in &train {
        let Some(ade) = hard.get(d.id.as_str()) else {
            continue;
        };
        let line = serde_json::json!({
            "decision_id": d.id, "event": d.facts.event.as_str(),
            "maneuver": d.facts.maneuver.as_str(), "base_ade": ade, "cot": label_cot(d),
        });
        lines.push(line.to_string());
    }
    let dir = l.root.join("curated");
    std::fs::create_dir_all(&dir)?;
    write_atomic(
        &dir.join("long_tail.jsonl"),
        (lines.join("\n") + "\n").as_bytes(),
    )?;
    Ok(Curation {
        epsilon_90: long_tail.epsilon_90,
        long_tail: hard.len(),
        population: rows.len(),
    })
}
