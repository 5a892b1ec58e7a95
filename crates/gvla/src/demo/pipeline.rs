//! The demo's stages, in the paper's order (§IV-D, §V).

use super::preset::DemoConfig;
use super::stages::Stages;
use super::{crossfit, examples, report, summary};
use anyhow::{Context as _, Result};
use gvla_data::write_atomic;
use gvla_data::{
    load_decisions, read_scored, simulate_to_dir, write_scored, Decision, Region, ScoredDecision,
};
use gvla_governor::{epsilon_90, train_governor, CalibrationTarget, Governor, GovernorConfig};
use gvla_policy::{
    is_val_scene, label_cot, score_decisions, split_by_scene, train_base, train_reasoner,
    ConstantVelocity, MeanTrajectory, MicroVla, Policy, ScoreMode, ScoreOptions, TemplateLabeller,
};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

const STAGES: usize = 13;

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

fn load(dir: &Path) -> Result<Vec<Decision>> {
    Ok(load_decisions(dir)?.1)
}

fn us_split(cfg: &DemoConfig, l: &Layout) -> Result<(Vec<Decision>, Vec<Decision>)> {
    Ok(split_by_scene(
        load(&l.data("us"))?,
        cfg.val_fraction,
        cfg.seed,
    ))
}

fn ids(ds: &[Decision]) -> std::collections::HashSet<String> {
    ds.iter().map(|d| d.id.clone()).collect()
}

/// Scores `ds` with `fast` (and `slow`, in `Both` mode) into `name.parquet`, resumable by shard.
fn score_into(
    l: &Layout,
    name: &str,
    fast: &dyn Policy,
    slow: Option<&dyn Policy>,
    ds: &[Decision],
    opts: &ScoreOptions,
    progress: bool,
) -> Result<gvla_policy::ScoreSummary> {
    std::fs::create_dir_all(l.root.join("scored"))?;
    let (rows, s) = score_decisions(fast, slow, ds, opts, Some(&l.shards(name)), progress)?;
    write_scored(&l.scored(name), &rows)?;
    Ok(s)
}

pub fn run(cfg: &DemoConfig, out: &Path, progress: bool) -> Result<()> {
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    write_atomic(
        &out.join("demo_config.json"),
        &serde_json::to_vec_pretty(cfg)?,
    )?;
    let l = Layout {
        root: out.to_path_buf(),
    };
    let mut st = Stages::new(out, STAGES)?;
    let fast_opts = ScoreOptions {
        mode: ScoreMode::Fast,
        ..cfg.score.clone()
    };
    let both_opts = ScoreOptions {
        mode: ScoreMode::Both,
        ..cfg.score.clone()
    };

    let sim = |region: Region, scenes: usize, seed: u64| {
        let dir = l.data(region.as_str());
        move || {
            Ok(simulate_to_dir(
                &cfg.sim, region, scenes, seed, &dir, progress,
            )?)
        }
    };
    let us = st.run(
        "simulate-us",
        &(&cfg.sim, cfg.us_scenes, cfg.seed),
        sim(Region::Us, cfg.us_scenes, cfg.seed),
    )?;
    let de_seed = cfg.seed.wrapping_add(1_000_003);
    let de = st.run(
        "simulate-de",
        &(&cfg.sim, cfg.de_scenes, de_seed),
        sim(Region::De, cfg.de_scenes, de_seed),
    )?;

    let base_out = [l.model("base"), l.model("mean_trajectory.json")];
    let base = st.run_with_outputs(
        "train-base",
        &(&us.fingerprint, &cfg.base, cfg.val_fraction),
        &base_out,
        || {
            let (train, val) = us_split(cfg, &l)?;
            let mt = MeanTrajectory::fit(us.summary.horizons.clone(), &train)?;
            std::fs::create_dir_all(l.root.join("models"))?;
            mt.save(&l.model("mean_trajectory.json"))?;
            Ok(train_base(
                &cfg.base,
                &train,
                &val,
                &l.model("base"),
                progress,
            )?)
        },
    )?;

    // Score shards resume an interrupted run; from other models they are stale.
    let us_shards = [l.shards("us_fast")];
    let score_us = st.run_with_outputs(
        "score-us-fast",
        &(&base.fingerprint, &fast_opts),
        &us_shards,
        || {
            let policy = MicroVla::load(&l.model("base"))?;
            score_into(
                &l,
                "us_fast",
                &policy,
                None,
                &load(&l.data("us"))?,
                &fast_opts,
                progress,
            )
        },
    )?;

    let curate = st.run("curate-long-tail", &score_us.fingerprint, || {
        curate(&l, cfg)
    })?;

    let reasoner_out = [l.model("reasoner")];
    let reasoner = st.run_with_outputs(
        "train-reasoner",
        &(&curate.fingerprint, &cfg.reasoner),
        &reasoner_out,
        || {
            let (train, val) = us_split(cfg, &l)?;
            let scored = read_scored(&l.scored("us_fast"))?;
            let (rep, tail) = train_reasoner(
                &cfg.reasoner,
                &l.model("base"),
                &train,
                Some(&scored),
                &val,
                &TemplateLabeller,
                &l.model("reasoner"),
                progress,
            )?;
            Ok((rep, tail))
        },
    )?;

    let eval_shards: Vec<PathBuf> = ["us_val", "de"]
        .iter()
        .flat_map(|r| [r.to_string(), format!("{r}_cv"), format!("{r}_mean_traj")])
        .map(|n| l.shards(&n))
        .collect();
    let score_eval = st.run_with_outputs(
        "score-us-val-and-de",
        &(&reasoner.fingerprint, &de.fingerprint, &both_opts),
        &eval_shards,
        || {
            let fast = MicroVla::load(&l.model("base"))?;
            let slow = MicroVla::load(&l.model("reasoner"))?;
            let cv = ConstantVelocity::new(us.summary.horizons.clone());
            let mt = MeanTrajectory::load(&l.model("mean_trajectory.json"))?;
            let (_, val) = us_split(cfg, &l)?;
            let de_ds = load(&l.data("de"))?;
            let mut summaries = Vec::new();
            for (name, ds) in [("us_val", &val), ("de", &de_ds)] {
                summaries.push(score_into(
                    &l,
                    name,
                    &fast,
                    Some(&slow),
                    ds,
                    &both_opts,
                    progress,
                )?);
                score_into(
                    &l,
                    &format!("{name}_cv"),
                    &cv,
                    None,
                    ds,
                    &fast_opts,
                    progress,
                )?;
                score_into(
                    &l,
                    &format!("{name}_mean_traj"),
                    &mt,
                    None,
                    ds,
                    &fast_opts,
                    progress,
                )?;
            }
            Ok(summaries)
        },
    )?;

    let folds = cfg.governor_label_folds;
    let crossfit_out: Vec<PathBuf> = (0..folds)
        .flat_map(|k| {
            [
                l.model(&format!("fold{k}")),
                l.shards(&format!("us_oof_fold{k}")),
            ]
        })
        .collect();
    let crossfit = st.run_with_outputs(
        "cross-fit-base",
        &(&score_us.fingerprint, &cfg.base, folds, &fast_opts),
        &crossfit_out,
        || {
            if folds < 2 {
                return Ok(None);
            }
            let (train, val) = us_split(cfg, &l)?;
            let in_sample = train_rows(&l, &train)?;
            let seed = cfg.seed.wrapping_add(77);
            Ok(Some(crossfit::run(
                &l, &cfg.base, folds, seed, &train, &val, &in_sample, &fast_opts, progress,
            )?))
        },
    )?;

    let gov = st.run(
        "train-governor",
        &(&crossfit.fingerprint, &curate.fingerprint, &cfg.governor),
        || {
            let mut rows = governor_train_rows(cfg, &l)?;
            if crossfit.summary.is_some() {
                rows = crossfit::with_oof_errors(rows, &read_scored(&l.scored("us_oof"))?)?;
            }
            // Labels against the deployed base's in-sample ε_90 (one long-tail definition).
            let gcfg = GovernorConfig {
                epsilon_90: Some(curate.summary.epsilon_90),
                ..cfg.governor.clone()
            };
            let (g, rep) = train_governor(&rows, &gcfg, progress)?;
            g.save(&l.root.join("governor"))?;
            Ok(rep)
        },
    )?;

    let cal = st.run(
        "calibrate-governor",
        &(&gov.fingerprint, &score_eval.fingerprint, cfg.target_fpr),
        || {
            let dir = l.root.join("governor");
            let mut g = Governor::load(&dir)?;
            let val = read_scored(&l.scored("us_val"))?;
            let conformal = g.calibrate(
                &val,
                CalibrationTarget::Conformal(cfg.target_fpr),
                "us validation scenes",
            )?;
            let c = g.calibrate(
                &val,
                CalibrationTarget::Fpr(cfg.target_fpr),
                "us validation scenes",
            )?;
            g.set_calibration(c.clone());
            g.save(&dir)?;
            Ok((c, conformal))
        },
    )?;

    let eval_deps = (
        &cal.fingerprint,
        &cfg.eval,
        cfg.de_calibration_fraction,
        cfg.seed,
    );
    let eval = st.run("evaluate-de", &eval_deps, || {
        let g = Governor::load(&l.root.join("governor"))?;
        let train = governor_train_rows(cfg, &l)?;
        let (de_cal, test) = split_de(cfg, read_scored(&l.scored("de"))?);
        write_scored(&l.scored("de_cal"), &de_cal)?;
        write_scored(&l.scored("de_test"), &test)?;
        let us_val = read_scored(&l.scored("us_val"))?;
        let data = gvla_eval::CalibrationData {
            us_val: Some(&us_val),
            de_cal: (!de_cal.is_empty()).then_some(de_cal.as_slice()),
        };
        let rep = gvla_eval::evaluate(&train, &test, &g, &data, &cfg.eval)?;
        rep.write(&l.root.join("eval"))?;
        for w in rep.warnings() {
            eprintln!("{w}");
        }
        report::EvalSummary::of(&rep)
    })?;

    let stage_log = st.log().to_vec();
    let rep = st.run("report", &(&eval.fingerprint, cfg.examples), || {
        let g = Governor::load(&l.root.join("governor"))?;
        // The one long-tail definition: base ADE ≥ ε_90 of the `us` training scenes, as in Table I.
        let eps = eval.summary.epsilon_90;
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
        let ex = examples::draw(&l, &g, cfg.examples)?;
        let doc = report::Report {
            config: cfg,
            eval: &eval.summary.report,
            eval_summary: &eval.summary,
            regions: &regions,
            base: &base.summary,
            reasoner: &reasoner.summary,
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
    println!("report: {}", l.root.join("report.md").display());
    Ok(())
}

/// (de calibration split, de test split): `de_calibration_fraction` of the `de` scenes, by a
/// seeded scene hash, calibrate the governor's rows b–d; Table I is evaluated on the rest.
fn split_de(
    cfg: &DemoConfig,
    rows: Vec<ScoredDecision>,
) -> (Vec<ScoredDecision>, Vec<ScoredDecision>) {
    let seed = cfg.seed.wrapping_add(0xde_ca1);
    rows.into_iter()
        .partition(|r| is_val_scene(&r.scene_id, cfg.de_calibration_fraction, seed))
}

/// The governor trains on the `us` scenes the base policy trained on; the held-out `us`
/// scenes stay unseen by every model and are used to calibrate α.
fn governor_train_rows(cfg: &DemoConfig, l: &Layout) -> Result<Vec<ScoredDecision>> {
    train_rows(l, &us_split(cfg, l)?.0)
}

/// The fast scores of `train` (the `us` training split), in table order.
fn train_rows(l: &Layout, train: &[Decision]) -> Result<Vec<ScoredDecision>> {
    let keep = ids(train);
    Ok(read_scored(&l.scored("us_fast"))?
        .into_iter()
        .filter(|r| keep.contains(&r.decision_id))
        .collect())
}

/// ε_90 of the base policy on the `us` training scenes and the chain-of-thought labels of the
/// top 10% (§IV-D), written to `curated/long_tail.jsonl` for people to read.
fn curate(l: &Layout, cfg: &DemoConfig) -> Result<Curation> {
    let (train, _) = us_split(cfg, l)?;
    let rows = train_rows(l, &train)?;
    let eps = epsilon_90(&rows)?;
    let hard: std::collections::HashMap<&str, f64> = rows
        .iter()
        .filter(|r| r.base_ade >= eps)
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
        epsilon_90: eps,
        long_tail: hard.len(),
        population: rows.len(),
    })
}
