//! What training a governor did, saved inside `governor.json`: each network's epochs and the
//! ensemble's validation AUROC, and the one phrase every report prints of it.

use serde::{Deserialize, Serialize};

/// One epoch of training.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpochLog {
    pub epoch: usize,
    pub train_loss: f64,
    pub val_auroc: f64,
}

/// How one network of the ensemble trained.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MemberReport {
    /// Its initialisation seed ([`crate::member_seed`]).
    pub seed: u64,
    /// The epoch whose weights it keeps (best validation AUROC) and that AUROC.
    pub best_epoch: usize,
    pub best_val_auroc: f64,
    pub epochs_run: usize,
    pub history: Vec<EpochLog>,
}

/// What training did (provenance, saved inside `governor.json`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrainReport {
    pub n_train: usize,
    pub n_val: usize,
    pub train_scenes: usize,
    pub val_scenes: usize,
    pub train_positives: usize,
    pub val_positives: usize,
    pub pos_weight: f64,
    pub epsilon_90: f64,
    /// Validation AUROC of the governor's score: the members' mean probability.
    pub best_val_auroc: f64,
    pub seconds: f64,
    /// One report per network, in member order (empty in files from before ensembles,
    /// whose one network's epochs were not kept apart).
    #[serde(default)]
    pub members: Vec<MemberReport>,
}

impl TrainReport {
    /// Epochs and validation AUROC in one phrase, the same in every report.
    pub fn summary(&self) -> String {
        match self.members.as_slice() {
            // A file from before ensembles: its one network's epochs were not kept.
            [] => format!("best validation AUROC {:.4}", self.best_val_auroc),
            [m] => format!(
                "best validation AUROC {:.4} at epoch {}/{}",
                m.best_val_auroc, m.best_epoch, m.epochs_run
            ),
            ms => {
                let epochs: Vec<String> = ms
                    .iter()
                    .map(|m| format!("{}/{}", m.best_epoch, m.epochs_run))
                    .collect();
                let (lo, hi) = ms
                    .iter()
                    .fold((f64::INFINITY, f64::NEG_INFINITY), |(l, h), m| {
                        (l.min(m.best_val_auroc), h.max(m.best_val_auroc))
                    });
                format!(
                    "{} networks, validation AUROC {:.4} (networks {lo:.4}–{hi:.4}; best epochs {})",
                    ms.len(),
                    self.best_val_auroc,
                    epochs.join(", ")
                )
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn member(best_epoch: usize, best_val_auroc: f64) -> MemberReport {
        MemberReport {
            seed: 0,
            best_epoch,
            best_val_auroc,
            epochs_run: best_epoch + 6,
            history: vec![],
        }
    }

    #[test]
    fn the_summary_names_every_network_or_the_one() {
        let mut r: TrainReport = serde_json::from_str(
            r#"{"n_train": 8, "n_val": 2, "train_scenes": 4, "val_scenes": 1,
                "train_positives": 1, "val_positives": 1, "pos_weight": 7.0,
                "epsilon_90": 5.1, "best_epoch": 3, "best_val_auroc": 0.81,
                "epochs_run": 9, "seconds": 1.0, "history": []}"#,
        )
        .unwrap();
        assert_eq!(
            r.summary(),
            "best validation AUROC 0.8100",
            "a file of before ensembles"
        );
        r.members = vec![member(3, 0.81)];
        assert_eq!(r.summary(), "best validation AUROC 0.8100 at epoch 3/9");
        r.members = vec![member(3, 0.81), member(5, 0.83)];
        r.best_val_auroc = 0.84;
        assert_eq!(
            r.summary(),
            "2 networks, validation AUROC 0.8400 (networks 0.8100–0.8300; best epochs 3/9, 5/11)"
        );
    }
}
