//! Policies behind one interface: the micro VLA (candle), sanity baselines, chain-of-thought labeller, training and scoring.

mod api;
mod baselines;
mod bench;
mod inputs;
mod io;
mod latent;
mod model;
mod score;
mod select;
mod text;
mod tokens;
mod train;
mod vla;

pub use api::{
    BatchPlan, DecodeBatch, DecodeOptions, Decoded, Mode, Parked, PlanOutput, Policy, PolicyError,
    PolicyInfo, Prefilled, SeqId, StageTimings, TokenCounts,
};
pub use baselines::{
    constant_velocity, fast_fallback, ConstantVelocity, MeanTrajectory, MeanTrajectoryModel,
};
pub use bench::{bench_latency, bench_train, LatencyBench, ModeLatency, TrainBench};
pub use inputs::{batch_tensors, prepare, Prepared};
pub use latent::bench::{bench_tiers, eval_tiers, TierAde, TierAdeRow, TierLatency};
pub use latent::config::{LatentConfig, LatentTrainConfig, LATENT_FILE};
pub use latent::policy::LatentVla;
pub use latent::score::{score_latent, LatentScoreSummary};
pub use latent::teacher::TeacherStats;
pub use latent::train::{train_latent, LatentEpoch, LatentTrainReport};
pub use latent::verbalizer::{VerbalizerConfig, VERBALIZER_FILE};
pub use model::net::{causal_mask, ForwardOut, KvCache, MicroVlaNet, ModelConfig};
pub use model::ops::{layer_norm, softmax_last_dim};
pub use model::params::Params;
pub use score::latency::{calibrate, LatencyModel};
pub use score::parts::{part_decisions, run_provenance, score_part, PartOutcome};
pub use score::provenance::Provenance;
pub use score::run::{score_decisions, ScoreMode, ScoreOptions};
pub use score::summary::{merge_slow, write_summary, ScoreSummary};
pub use select::load_policy;
pub use text::{Answer, DrivingText, Message, Part, Role, STOP_SEQUENCE};
pub use tokens::codebook::{CodeDecoder, Codebook};
pub use tokens::cot::{label_cot, CotLabeller, TemplateLabeller};
pub use tokens::tokenizer::Tokenizer;
pub use train::base::{codebook_ade, cv_ade, train_base};
pub use train::config::{EpochReport, TrainConfig, TrainReport};
pub use train::examples::decision_context;
pub use train::reasoner::{base_ades, train_reasoner, LongTailReport, ReasonerConfig};
pub use train::self_train::{SelfTrainConfig, SelfTrainReport, SelfTrainRound};
pub use vla::card::{CardData, ModelCard, MODEL_CARD_FILE};
pub use vla::consensus::{Combine, Consensus};
pub use vla::micro_vla::{MicroVla, PolicyMeta};

#[cfg(test)]
mod testutil;
