//! The model card (`README.md`) of a micro-VLA checkpoint directory, written at save time
//! by every trainer (base, reasoner, latent): the Hugging Face model-card YAML header
//! (`license`, `library_name`, `tags`), the training data (dataset fingerprint, regions,
//! scene and decision counts of the training and validation sets), the preset and the
//! metrics of the run's train report. One home: trainers build a [`ModelCard`] and call
//! [`ModelCard::write`].

use crate::score::provenance::data_digest;
use crate::{LatentTrainReport, PolicyError, TrainReport};
use gvla_core::Horizons;
use gvla_data::Decision;
use std::collections::BTreeSet;
use std::fmt::Write as _;
use std::path::Path;

/// The model card's file name in a checkpoint directory.
pub const MODEL_CARD_FILE: &str = "README.md";

/// What a training set was: fingerprint, regions and counts.
#[derive(Debug, Clone, PartialEq)]
pub struct CardData {
    /// FNV-1a 64 digest (hex) of every field of the decisions and the horizons, the one
    /// `gvla score` records as its data provenance.
    pub fingerprint: String,
    pub regions: Vec<String>,
    pub scenes: usize,
    pub decisions: usize,
}

impl CardData {
    pub fn of(decisions: &[Decision], horizons: &Horizons) -> Result<Self, PolicyError> {
        let regions: BTreeSet<&str> = decisions.iter().map(|d| d.region.as_str()).collect();
        let scenes: BTreeSet<&str> = decisions.iter().map(|d| d.scene_id.as_str()).collect();
        Ok(Self {
            fingerprint: format!("{:016x}", data_digest(decisions, horizons)?),
            regions: regions.into_iter().map(String::from).collect(),
            scenes: scenes.len(),
            decisions: decisions.len(),
        })
    }

    /// The training and validation sets of a run.
    pub fn pair(
        train: &[Decision],
        val: &[Decision],
        horizons: &Horizons,
    ) -> Result<(Self, Self), PolicyError> {
        Ok((Self::of(train, horizons)?, Self::of(val, horizons)?))
    }

    fn row(&self, set: &str) -> String {
        format!(
            "| {set} | `{}` | {} | {} | {} |\n",
            self.fingerprint,
            self.regions.join(", "),
            self.scenes,
            self.decisions
        )
    }
}

/// A checkpoint's model card.
#[derive(Debug, Clone, PartialEq)]
pub struct ModelCard {
    /// `base`, `reasoner` or `latent`.
    pub stage: String,
    /// The training preset (`quick`, `full`, …).
    pub preset: String,
    pub params: usize,
    pub train: CardData,
    pub val: CardData,
    /// (name, value) rows from the train report, in the order given.
    pub metrics: Vec<(String, String)>,
}

impl ModelCard {
    /// The card as Markdown with its YAML header.
    pub fn render(&self) -> String {
        let mut s = String::new();
        let tags = [
            "robotics",
            "autonomous-driving",
            "vision-language-action",
            "gvla",
        ];
        let _ = writeln!(
            s,
            "---\nlicense: {}",
            env!("CARGO_PKG_LICENSE").to_lowercase()
        );
        let _ = writeln!(s, "library_name: gvla\ntags:");
        for t in tags {
            let _ = writeln!(s, "- {t}");
        }
        let _ = writeln!(s, "---\n\n# micro-VLA ({})\n", self.stage);
        let _ = writeln!(
            s,
            "A governor-vla micro vision-language-action policy (stage `{}`, preset `{}`, \
             {} parameters), trained from scratch with candle. Load it with \
             `gvla_policy::MicroVla::load(DIR)` or `--policy DIR` on the `gvla` command line; \
             `config.json` and `tokenizer.json` follow the Hugging Face layout.\n",
            self.stage, self.preset, self.params
        );
        s.push_str("## Training data\n\n| set | fingerprint | regions | scenes | decisions |\n|---|---|---|---|---|\n");
        s.push_str(&self.train.row("train"));
        s.push_str(&self.val.row("validation"));
        s.push_str("\n## Metrics (from `train_report.json`)\n\n| metric | value |\n|---|---|\n");
        for (k, v) in &self.metrics {
            let _ = writeln!(s, "| {k} | {v} |");
        }
        s
    }

    /// Writes `dir/README.md` atomically.
    pub fn write(&self, dir: &Path) -> Result<(), PolicyError> {
        gvla_data::write_atomic(&dir.join(MODEL_CARD_FILE), self.render().as_bytes()).map_err(|e| {
            PolicyError::Checkpoint {
                path: dir.join(MODEL_CARD_FILE).display().to_string(),
                reason: e.to_string(),
            }
        })
    }
}

impl ModelCard {
    /// The card of a base or reasoner run, from its train report.
    pub(crate) fn of_train(
        r: &TrainReport,
        preset: &str,
        (train, val): (CardData, CardData),
    ) -> Self {
        let mut metrics = vec![
            (
                "validation ADE, fast mode".to_string(),
                metres(Some(r.final_val_ade)),
            ),
            (
                "validation ADE, slow mode (as deployed, the consensus of its chains)".into(),
                metres(r.final_val_slow_ade),
            ),
            (
                "validation ADE, constant velocity".into(),
                metres(Some(r.val_cv_ade)),
            ),
            (
                "codebook ADE (quantisation only, train)".into(),
                metres(Some(r.codebook_ade)),
            ),
            ("epochs run".into(), r.epochs.len().to_string()),
            (
                "epoch kept".into(),
                r.selected_epoch.map_or("last".into(), |e| e.to_string()),
            ),
            ("training examples".into(), r.train_examples.to_string()),
        ];
        if let Some(mix) = &r.mix {
            metrics.push(("data mix".into(), mix.clone()));
        }
        Self {
            stage: r.stage.clone(),
            preset: preset.into(),
            params: r.params,
            train,
            val,
            metrics,
        }
    }

    /// The card of a latent-student run, from its train report.
    pub(crate) fn of_latent(
        r: &LatentTrainReport,
        preset: &str,
        (train, val): (CardData, CardData),
    ) -> Self {
        let rate = r
            .val_verbalizer_parse_rate
            .map_or("–".into(), |p| format!("{:.1} %", 100.0 * p));
        Self {
            stage: "latent".into(),
            preset: preset.into(),
            params: r.params,
            train,
            val,
            metrics: vec![
                (
                    "validation ADE, latent readout".into(),
                    metres(Some(r.final_val_ade)),
                ),
                (
                    "latents M, queries K".into(),
                    format!("{}, {}", r.latents, r.queries),
                ),
                ("epochs run".into(), r.epochs.len().to_string()),
                ("verbaliser parse rate (validation)".into(), rate),
            ],
        }
    }
}

/// A metric value as the card prints it: metres to 4 decimals, `–` where absent.
pub(crate) fn metres(v: Option<f64>) -> String {
    v.map_or("–".into(), |v| format!("{v:.4} m"))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_card_has_the_hub_header_data_and_metrics() {
        let ds = gvla_data::synthetic_decisions(20, 1, 8).unwrap();
        let h = Horizons::default();
        let card = ModelCard {
            stage: "base".into(),
            preset: "quick".into(),
            params: 1234,
            train: CardData::of(&ds[..10], &h).unwrap(),
            val: CardData::of(&ds[10..], &h).unwrap(),
            metrics: vec![("final val ADE".into(), metres(Some(1.23456)))],
        };
        let text = card.render();
        assert!(
            text.starts_with("---\nlicense: apache-2.0\nlibrary_name: gvla\ntags:\n"),
            "{text}"
        );
        assert!(
            text.contains("| train | `") && text.contains("| us | 1 | 10 |"),
            "{text}"
        );
        assert!(text.contains("| final val ADE | 1.2346 m |"), "{text}");
        assert_ne!(card.train.fingerprint, card.val.fingerprint);
        let dir = tempfile::tempdir().unwrap();
        card.write(dir.path()).unwrap();
        assert_eq!(
            std::fs::read_to_string(dir.path().join(MODEL_CARD_FILE)).unwrap(),
            text
        );
    }
}
