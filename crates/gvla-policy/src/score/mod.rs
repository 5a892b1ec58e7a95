//! Scoring (GovernorVLA eq. 9): run a policy over decisions and fill the scored-decisions
//! table — ADE, waypoints, embeddings, reasoning and latencies — batched, with progress
//! and resumable shards.
//!
//! Latency: a batch has no per-decision wall time, so each row's latency comes from a
//! calibration of *single* calls measured in the same run (median prefill, median decode
//! time per generated token) applied to the row's own token counts. With `batch = 1`
//! every row carries its own measured wall times instead.

pub(crate) mod latency;
pub(crate) mod parts;
pub(crate) mod provenance;
pub(crate) mod rows;
pub(crate) mod run;
pub(crate) mod summary;

#[cfg(test)]
mod parts_tests;
#[cfg(test)]
mod resume_tests;
#[cfg(test)]
mod tests;
