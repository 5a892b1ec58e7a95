//! The governor r_phi (3-layer MLP on the base policy terminal embedding), its labels, calibration and the anomaly-detector baselines.

mod aesop;
mod calibrate;
mod error;
mod governor;
mod labels;
mod linalg;
mod mahalanobis;
mod mlp;
mod progress;
mod roc;
mod synthetic;
mod train;

pub use aesop::Aesop;
pub use calibrate::{
    calibrate_budget, calibrate_conformal, calibrate_fpr, calibrate_rate, BudgetRow, Calibration,
    CalibrationMethod,
};
pub use error::GovernorError;
pub use governor::{
    CalibrationTarget, EpochLog, Governor, GovernorConfig, GovernorMeta, TrainReport,
};
pub use labels::{epsilon_90, labels};
pub use mahalanobis::{Mahalanobis, MahalanobisStats};
pub use roc::{auroc, average_precision, rates_at, roc_curve, RankedScores, Rates, Roc};
pub use synthetic::{synthetic_scored, SyntheticConfig};
pub use train::{train_governor, untrained_governor};
