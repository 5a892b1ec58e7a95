//! The governor r_phi (3-layer MLP on the base policy terminal embedding), its labels, calibration and the anomaly-detector baselines.

mod aesop;
mod artifact;
mod calibrate;
mod error;
mod governor;
mod labels;
mod linalg;
mod mahalanobis;
mod mlp;
mod report;
mod roc;
mod router;
mod synthetic;
mod tiers;
mod train;
mod train_data;
mod train_stream;
mod vars;

pub use aesop::{Aesop, AesopConfig};
pub use calibrate::{
    calibrate_budget, calibrate_conformal, calibrate_fpr, calibrate_rate, BudgetRow, Calibration,
    CalibrationMethod,
};
pub use error::GovernorError;
pub use governor::{
    member_seed, CalibrationTarget, Governor, GovernorConfig, GovernorMeta, MAX_EMBEDDING_DIM,
    MAX_HIDDEN, MAX_MEMBERS,
};
pub use labels::{epsilon_90, labels};
pub use mahalanobis::{
    EmbeddingPasses, Mahalanobis, MahalanobisConfig, MahalanobisStats, GRAM_CHUNK,
};
pub use report::{EpochLog, MemberReport, TrainReport};
pub use roc::{auroc, average_precision, rates_at, roc_curve, RankedScores, Rates, Roc};
pub use router::{
    load_router, FitRouter, Router, RouterInput, RouterKind, GOVERNOR_META, ROUTER_META,
    ROUTER_WEIGHTS,
};
pub use synthetic::{synthetic_scored, SyntheticConfig, SyntheticStream};
pub use tiers::{
    calibrate_tier_budget, calibrate_tier_rates, Tier, TierCalibration, TierMethod, TierRow,
    TierShares, TierThresholds,
};
pub use train::{train_governor, untrained_governor};
pub use train_stream::{train_governor_streamed, StreamConfig, StreamSource};
