//! The micro VLA as a [`crate::Policy`]: checkpoint loading, prefill and the batched,
//! grammar-constrained decoder.

pub(crate) mod batch;
pub(crate) mod card;
pub(crate) mod consensus;
pub(crate) mod decode;
pub(crate) mod micro_vla;
pub(crate) mod prefilled;

// `select` (owned elsewhere) names the policy by this path.
pub(crate) use micro_vla::MicroVla;

#[cfg(test)]
mod batch_tests;
#[cfg(test)]
mod consensus_tests;
#[cfg(test)]
mod fuzz_tests;
#[cfg(test)]
mod tests;
