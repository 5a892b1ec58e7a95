//! The demo's stages as methods of one run context, in the paper's order (§IV-D, §V):
//! `pipeline::run` chains them; each records its fingerprint in `stages/` and resumes.

use super::crossfit::{self, CrossFit};
use super::latent;
use super::pipeline::{
    governor_train_rows, load, score_into, split_de, train_rows, us_split, Curation, Layout,
    GOVERNOR_SCENES,
};
use super::preset::DemoConfig;
use super::report;
use super::stages::{Done, Stages};
use anyhow::Result;
use gvla_data::{
    read_scored, simulate_range_to_dir, simulate_to_dir, write_scored, DatasetMeta, Region,
};
use gvla_governor::{
    train_governor, Calibration, CalibrationTarget, Governor, GovernorConfig,
    TrainReport as GovernorReport,
};
use gvla_policy::{
    train_base, train_reasoner, ConstantVelocity, LongTailReport, MeanTrajectory, MicroVla, Policy,
    ScoreOptions, ScoreSummary, TemplateLabeller, TrainReport,
};
use std::path::PathBuf;

/// The seed of the `de` scenes (open loop and closed loop drive the same scenes).
pub fn de_seed(cfg: &DemoConfig) -> u64 {
    cfg.seed.wrapping_add(1_000_003)
}

/// What every stage reads: the configuration, the artifact layout and the scoring options.
pub struct Ctx<'a> {
    pub cfg: &'a DemoConfig,
    pub l: &'a Layout,
    pub progress: bool,
    pub fast_opts: &'a ScoreOptions,
    pub both_opts: &'a ScoreOptions,
}

impl Ctx<'_> {
    /// Both regions' scenes and decision datasets.
    pub fn simulate(&self, st: &mut Stages) -> Result<(Done<DatasetMeta>, Done<DatasetMeta>)> {
        let l = self.l;
        let progress = self.progress;
        let cfg = self.cfg;
        let sim = |region: Region, scenes: usize, seed: u64| {
            let dir = l.data(region.as_str());
            move || {
                let bars = crate::progress::progress(!progress);
                Ok(simulate_to_dir(
                    &cfg.sim, region, scenes, seed, &dir, &*bars,
                )?)
            }
        };
        // `us` scenes do not depend on how far `de` is shifted: a run that only moves `de`
        // keeps π_b, π_s and the governor.
        let us = st.run(
            "simulate-us",
            &(&cfg.sim.for_training_region(), cfg.us_scenes, cfg.seed),
            sim(Region::Us, cfg.us_scenes, cfg.seed),
        )?;
        let de_seed = de_seed(cfg);
        let de = st.run(
            "simulate-de",
            &(&cfg.sim, cfg.de_scenes, de_seed),
            sim(Region::De, cfg.de_scenes, de_seed),
        )?;
        Ok((us, de))
    }

    /// π_b and the mean-trajectory baseline on the `us` training scenes.
    pub fn train_base(&self, st: &mut Stages, us: &Done<DatasetMeta>) -> Result<Done<TrainReport>> {
        let l = self.l;
        let base_out = [l.model("base"), l.model("mean_trajectory.json")];
        st.run_with_outputs(
            "train-base",
            &(&us.fingerprint, &self.cfg.base, self.cfg.val_fraction),
            &base_out,
            || {
                let (train, val) = us_split(self.cfg, l)?;
                let mt = MeanTrajectory::fit(us.summary.horizons.clone(), &train)?;
                std::fs::create_dir_all(l.root.join("models"))?;
                mt.save(&l.model("mean_trajectory.json"))?;
                Ok(train_base(
                    &self.cfg.base,
                    &us.summary.horizons,
                    &train,
                    &val,
                    &l.model("base"),
                    &*crate::progress::progress(!self.progress),
                )?)
            },
        )
    }

    /// π_b's scores of every `us` decision (ε_90, curation, governor rows).
    pub fn score_us(
        &self,
        st: &mut Stages,
        base: &Done<TrainReport>,
    ) -> Result<Done<ScoreSummary>> {
        let l = self.l;
        // Score shards resume an interrupted run; from other models they are stale.
        let us_shards = [l.shards("us_fast")];
        st.run_with_outputs(
            "score-us-fast",
            &(&base.fingerprint, self.fast_opts),
            &us_shards,
            || {
                let policy = MicroVla::load(&l.model("base"))?;
                let us_ds = load(&l.data("us"))?;
                score_into(
                    l,
                    "us_fast",
                    &policy,
                    None,
                    &us_ds.decisions,
                    us_ds.horizons(),
                    self.fast_opts,
                    (self.progress, None),
                )
            },
        )
    }

    /// π_s post-trained from π_b on the curated mix.
    pub fn train_reasoner(
        &self,
        st: &mut Stages,
        curate: &Done<Curation>,
    ) -> Result<Done<(TrainReport, LongTailReport)>> {
        let l = self.l;
        let reasoner_out = [l.model("reasoner")];
        st.run_with_outputs(
            "train-reasoner",
            &(&curate.fingerprint, &self.cfg.reasoner),
            &reasoner_out,
            || {
                let (train, val) = us_split(self.cfg, l)?;
                let scored = read_scored(&l.scored("us_fast"))?;
                let (rep, tail) = train_reasoner(
                    &self.cfg.reasoner,
                    &l.model("base"),
                    &train,
                    Some(&scored),
                    &val,
                    &TemplateLabeller,
                    &l.model("reasoner"),
                    &*crate::progress::progress(!self.progress),
                )?;
                Ok((rep, tail))
            },
        )
    }

    /// Both modes and the baselines on `us` validation and `de`.
    pub fn score_eval(
        &self,
        st: &mut Stages,
        (us, de): (&Done<DatasetMeta>, &Done<DatasetMeta>),
        reasoner: &Done<(TrainReport, LongTailReport)>,
        long_tail: gvla_core::LongTail,
    ) -> Result<Done<Vec<ScoreSummary>>> {
        let l = self.l;
        let eval_shards: Vec<PathBuf> = ["us_val", "de"]
            .iter()
            .flat_map(|r| [r.to_string(), format!("{r}_cv"), format!("{r}_mean_traj")])
            .map(|n| l.shards(&n))
            .collect();
        st.run_with_outputs(
            "score-us-val-and-de",
            &(
                &reasoner.fingerprint,
                &de.fingerprint,
                self.both_opts,
                self.cfg.de_score_batch,
            ),
            &eval_shards,
            || {
                let fast = MicroVla::load(&l.model("base"))?;
                let slow = MicroVla::load(&l.model("reasoner"))?;
                let cv = ConstantVelocity::new(us.summary.horizons.clone());
                let mt = MeanTrajectory::load(&l.model("mean_trajectory.json"))?;
                let (_, val) = us_split(self.cfg, l)?;
                let de_ds = load(&l.data("de"))?;
                let mut summaries = Vec::new();
                let batch = |b: usize, o: &ScoreOptions| ScoreOptions {
                    batch: b,
                    ..o.clone()
                };
                let de_b = self.cfg.de_score_batch;
                let (de_both, de_fast) = (batch(de_b, self.both_opts), batch(de_b, self.fast_opts));
                for (name, ds, h, both, fast_o) in [
                    (
                        "us_val",
                        &val,
                        &us.summary.horizons,
                        self.both_opts,
                        self.fast_opts,
                    ),
                    ("de", &de_ds.decisions, de_ds.horizons(), &de_both, &de_fast),
                ] {
                    summaries.push(score_into(
                        l,
                        name,
                        &fast,
                        Some(&slow),
                        ds,
                        h,
                        both,
                        (self.progress, Some(long_tail)),
                    )?);
                    let baselines: [(&str, &dyn Policy); 2] = [("cv", &cv), ("mean_traj", &mt)];
                    for (suffix, p) in baselines {
                        let out = format!("{name}_{suffix}");
                        let lt = (self.progress, Some(long_tail));
                        score_into(l, &out, p, None, ds, h, fast_o, lt)?;
                    }
                }
                Ok(summaries)
            },
        )
    }

    /// Out-of-fold base errors for the governor's labels.
    pub fn crossfit(
        &self,
        st: &mut Stages,
        us: &Done<DatasetMeta>,
        score_us: &Done<ScoreSummary>,
    ) -> Result<Done<Option<CrossFit>>> {
        let l = self.l;
        let folds = self.cfg.governor_label_folds;
        let crossfit_out: Vec<PathBuf> = (0..folds)
            .flat_map(|k| {
                [
                    l.model(&format!("fold{k}")),
                    l.shards(&format!("us_oof_fold{k}")),
                ]
            })
            .collect();
        st.run_with_outputs(
            "cross-fit-base",
            &(&score_us.fingerprint, &self.cfg.base, folds, self.fast_opts),
            &crossfit_out,
            || {
                if !self.cfg.cross_fits() {
                    return Ok(None);
                }
                let (train, val) = us_split(self.cfg, l)?;
                let in_sample = train_rows(l, &train)?;
                let seed = self.cfg.seed.wrapping_add(77);
                Ok(Some(crossfit::run(
                    l,
                    &self.cfg.base,
                    &us.summary.horizons,
                    folds,
                    seed,
                    &train,
                    &val,
                    &in_sample,
                    self.fast_opts,
                    self.progress,
                )?))
            },
        )
    }

    /// `governor_scenes` fresh `us` scenes (the indices after the training region's, same
    /// seed), scored by the deployed π_b: errors on scenes no policy trained on.
    pub fn governor_scenes(
        &self,
        st: &mut Stages,
        base: &Done<TrainReport>,
    ) -> Result<Done<Option<ScoreSummary>>> {
        let (l, cfg) = (self.l, self.cfg);
        let n = cfg.governor_scenes;
        let deps = (
            &cfg.sim.for_training_region(),
            (cfg.us_scenes, n, cfg.seed),
            &base.fingerprint,
            self.fast_opts,
        );
        let outputs = [l.data(GOVERNOR_SCENES), l.shards(GOVERNOR_SCENES)];
        st.run_with_outputs("score-governor-scenes", &deps, &outputs, || {
            if n == 0 {
                return Ok(None);
            }
            let dir = l.data(GOVERNOR_SCENES);
            let scenes = cfg.us_scenes..cfg.us_scenes + n;
            let bars = crate::progress::progress(!self.progress);
            simulate_range_to_dir(&cfg.sim, Region::Us, scenes, cfg.seed, &dir, &*bars)?;
            let policy = MicroVla::load(&l.model("base"))?;
            let ds = load(&dir)?;
            let h = ds.horizons();
            let p = (self.progress, None);
            let s = score_into(
                l,
                GOVERNOR_SCENES,
                &policy,
                None,
                &ds.decisions,
                h,
                self.fast_opts,
                p,
            )?;
            Ok(Some(s))
        })
    }

    /// The governor r_φ on the `us` training rows (with their out-of-fold errors) and the
    /// governor's own fresh scenes.
    pub fn train_governor(
        &self,
        st: &mut Stages,
        crossfit: &Done<Option<CrossFit>>,
        curate: &Done<Curation>,
        extra: &Done<Option<ScoreSummary>>,
    ) -> Result<Done<GovernorReport>> {
        let l = self.l;
        st.run(
            "train-governor",
            &(
                &crossfit.fingerprint,
                &curate.fingerprint,
                &self.cfg.governor,
                &extra.fingerprint,
            ),
            || {
                let mut rows = governor_train_rows(self.cfg, l)?;
                if crossfit.summary.is_some() {
                    rows = crossfit::with_oof_errors(rows, &read_scored(&l.scored("us_oof"))?)?;
                }
                if extra.summary.is_some() {
                    rows.extend(read_scored(&l.scored(GOVERNOR_SCENES))?);
                }
                // Labels against the deployed base's in-sample ε_90 (one long-tail definition).
                let gcfg = GovernorConfig {
                    epsilon_90: Some(curate.summary.epsilon_90),
                    ..self.cfg.governor.clone()
                };
                let (g, rep) =
                    train_governor(&rows, &gcfg, &*crate::progress::progress(!self.progress))?;
                g.save(&l.root.join("governor"))?;
                Ok(rep)
            },
        )
    }

    /// α at the target FPR on `us` validation (stored in the governor).
    pub fn calibrate(
        &self,
        st: &mut Stages,
        gov: &Done<GovernorReport>,
        score_eval: &Done<Vec<ScoreSummary>>,
    ) -> Result<Done<(Calibration, Calibration)>> {
        let l = self.l;
        st.run(
            "calibrate-governor",
            &(
                &gov.fingerprint,
                &score_eval.fingerprint,
                self.cfg.target_fpr,
            ),
            || {
                let dir = l.root.join("governor");
                let mut g = Governor::load(&dir)?;
                let val = read_scored(&l.scored("us_val"))?;
                let conformal = g.calibrate(
                    &val,
                    CalibrationTarget::Conformal(self.cfg.target_fpr),
                    "us validation scenes",
                )?;
                let c = g.calibrate(
                    &val,
                    CalibrationTarget::Fpr(self.cfg.target_fpr),
                    "us validation scenes",
                )?;
                g.set_calibration(c.clone());
                g.save(&dir)?;
                Ok((c, conformal))
            },
        )
    }

    /// Table I on the `de` test split.
    pub fn evaluate(
        &self,
        st: &mut Stages,
        cal: &Done<(Calibration, Calibration)>,
        score_z: &Done<Vec<gvla_policy::LatentScoreSummary>>,
    ) -> Result<Done<report::EvalSummary>> {
        let l = self.l;
        let eval_deps = (
            &cal.fingerprint,
            &score_z.fingerprint,
            &self.cfg.eval,
            self.cfg.de_calibration_fraction,
            self.cfg.seed,
        );
        st.run("evaluate-de", &eval_deps, || {
            let g = Governor::load(&l.root.join("governor"))?;
            // The training scenes: ε_90 (one long-tail definition) and the anomaly
            // detectors' rows and thresholds (§V-A), as in the paper.
            let train = governor_train_rows(self.cfg, l)?;
            // With a latent tier the tables carry its columns (π_z and three-tier rows).
            let de = read_scored(&l.scored(&latent::table_name(self, "de")))?;
            let (de_cal, test) = split_de(self.cfg, de);
            write_scored(&l.scored("de_cal"), &de_cal)?;
            write_scored(&l.scored("de_test"), &test)?;
            let us_val = read_scored(&l.scored(&latent::table_name(self, "us_val")))?;
            let data = gvla_eval::CalibrationData {
                us_val: Some(&us_val),
                de_cal: (!de_cal.is_empty()).then_some(de_cal.as_slice()),
            };
            let rep = gvla_eval::evaluate(&train, &test, &g, &data, &self.cfg.eval)?;
            rep.write(&l.root.join("eval"))?;
            for w in rep.warnings() {
                eprintln!("{w}");
            }
            report::EvalSummary::of(&rep)
        })
    }
}
