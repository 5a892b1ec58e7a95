//! Training: the settings, the shared loop with its checkpoints and validation, the
//! examples it learns from, and the two stages built on it (base policy, reasoner).

pub(crate) mod adam;
pub(crate) mod base;
pub(crate) mod checkpoint;
pub(crate) mod config;
pub(crate) mod examples;
pub(crate) mod reasoner;
pub(crate) mod rollouts;
pub(crate) mod run;
pub(crate) mod self_train;
pub(crate) mod shards;
pub(crate) mod validate;
