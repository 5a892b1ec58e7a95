//! The latent tier in the demo (Fast-ThinkAct, issue 11): the student π_z distilled from the
//! demo's textual reasoner π_s on the `us` training scenes, then its columns scored into the
//! `us` validation and `de` tables, so Table I gains the rows "π_z only" and "three-tier
//! governor" (`gvla_eval::tiers`). Skipped where the config has no `latent` section.

use super::flow::Ctx;
use super::pipeline::{load, us_split};
use super::stages::{Done, Stages};
use anyhow::Result;
use gvla_data::{read_scored, write_scored, DatasetMeta};
use gvla_policy::{
    score_latent, train_latent, LatentScoreSummary, LatentTrainReport, LatentVla, LongTailReport,
    ScoreOptions, TemplateLabeller, TrainReport,
};

/// The scored tables the latent columns are merged into (`NAME` → `NAME_z`).
pub const LATENT_TABLES: [&str; 2] = ["us_val", "de"];

/// The table evaluation reads for `name`: the latent-merged one where the demo has a
/// latent tier, else the table itself.
pub fn table_name(ctx: &Ctx<'_>, name: &str) -> String {
    match ctx.cfg.latent {
        Some(_) => format!("{name}_z"),
        None => name.to_string(),
    }
}

impl Ctx<'_> {
    /// π_z from π_s (teacher rollouts, L_ans + L_distill + L_verb), or `None` without a
    /// `latent` section.
    pub fn train_latent(
        &self,
        st: &mut Stages,
        reasoner: &Done<(TrainReport, LongTailReport)>,
    ) -> Result<Done<Option<LatentTrainReport>>> {
        let l = self.l;
        st.run_with_outputs(
            "train-latent",
            &(
                &reasoner.fingerprint,
                &self.cfg.latent,
                self.cfg.val_fraction,
            ),
            &[l.model("latent")],
            || {
                let Some(cfg) = &self.cfg.latent else {
                    return Ok(None);
                };
                let (train, val) = us_split(self.cfg, l)?;
                let rep = train_latent(
                    cfg,
                    &l.model("reasoner"),
                    &train,
                    &val,
                    &TemplateLabeller,
                    &l.model("latent"),
                    &*crate::progress::progress(!self.progress),
                )?;
                Ok(Some(rep))
            },
        )
    }

    /// π_z's ADE and measured latency merged into `us_val_z` and `de_z` (`de` at
    /// `de_score_batch`, as its other tiers, so Table I compares single calls).
    pub fn score_latent(
        &self,
        st: &mut Stages,
        us: &Done<DatasetMeta>,
        latent: &Done<Option<LatentTrainReport>>,
        (score_eval, long_tail): (&Done<Vec<gvla_policy::ScoreSummary>>, gvla_core::LongTail),
    ) -> Result<Done<Vec<LatentScoreSummary>>> {
        let l = self.l;
        let deps = (
            &latent.fingerprint,
            &score_eval.fingerprint,
            // In the key so a run cached before the summary used the `us` training scenes'
            // long tail (it fitted each table's own) rescores the latent tier.
            long_tail.epsilon_90,
            self.cfg.de_score_batch,
            self.both_opts,
            self.cfg.latent_explain_max,
        );
        st.run("score-latent", &deps, || {
            if latent.summary.is_none() {
                return Ok(Vec::new());
            }
            let student = LatentVla::load(&l.model("latent"))?;
            let (_, val) = us_split(self.cfg, l)?;
            let de = load(&l.data("de"))?;
            let mut out = Vec::new();
            for name in LATENT_TABLES {
                let (decisions, h, batch) = match name {
                    "de" => (&de.decisions, de.horizons(), self.cfg.de_score_batch),
                    _ => (&val, &us.summary.horizons, self.both_opts.batch),
                };
                let opts = ScoreOptions {
                    batch,
                    ..self.both_opts.clone()
                };
                let mut rows = read_scored(&l.scored(name))?;
                let bars = crate::progress::progress(!self.progress);
                let mut s = score_latent(
                    &student,
                    &mut rows,
                    decisions,
                    h,
                    &opts,
                    self.cfg.latent_explain_max,
                    &*bars,
                )?;
                s.set_long_tail(&rows, long_tail);
                out.push(s);
                write_scored(&l.scored(&format!("{name}_z")), &rows)?;
            }
            Ok(out)
        })
    }
}
