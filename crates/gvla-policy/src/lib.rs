//! Policies behind one interface: the micro VLA (candle), sanity baselines, chain-of-thought labeller, training and scoring.

mod adam;
mod api;
mod base;
mod baselines;
mod bench;
mod codebook;
mod cot;
mod decode;
mod examples;
mod inputs;
mod io;
mod model;
mod ops;
mod params;
mod positions;
mod reasoner;
mod score;
mod select;
mod tokenizer;
mod train;
mod vla;

pub use api::{
    BatchPlan, DecodeOptions, Mode, PlanOutput, Policy, PolicyError, PolicyInfo, Prefilled,
    StageTimings, TokenCounts,
};
pub use base::{codebook_ade, cv_ade, train_base};
pub use baselines::{constant_velocity, ConstantVelocity, MeanTrajectory, MeanTrajectoryModel};
pub use bench::{bench_latency, bench_train, LatencyBench, ModeLatency, TrainBench};
pub use codebook::{CodeDecoder, Codebook};
pub use cot::{label_cot, CotLabeller, TemplateLabeller};
pub use examples::decision_context;
pub use inputs::{batch_tensors, prepare, Prepared};
pub use model::{ForwardOut, KvCache, MicroVlaNet, ModelConfig};
pub use ops::{layer_norm, softmax_last_dim};
pub use params::Params;
pub use reasoner::{train_reasoner, LongTailReport, ReasonerConfig};
pub use score::{
    calibrate, merge_slow, score_decisions, write_summary, LatencyModel, ScoreMode, ScoreOptions,
    ScoreSummary,
};
pub use select::{is_val_scene, load_policy, scene_fold, split_by_scene};
pub use tokenizer::Tokenizer;
pub use train::{EpochReport, TrainConfig, TrainReport};
pub use vla::{MicroVla, PolicyMeta};

#[cfg(test)]
mod score_tests;
#[cfg(test)]
mod testutil;
#[cfg(test)]
mod vla_tests;
