//! The latent reasoning tier (Fast-ThinkAct, issue 11): the student π_z on the micro-VLA
//! backbone, distilled from the textual reasoner. It reasons in M continuous latent steps
//! (no token sampled) and reads the whole trajectory out of K learned spatial query tokens
//! in one parallel forward, so its cost is a prefill plus M + 1 small forwards, whatever
//! the length of the teacher's chain of thought.
//!
//! [`net`] is the forward pass, [`policy`] the [`crate::Policy`], [`teacher`] τ⁺ and the
//! distillation target, [`train`] the training loop, [`score`] the scored table's latent
//! columns, [`verbalizer`] V_ψ (latents back to text) and [`bench`] the same-run latency
//! and ADE comparison of the tiers.

pub(crate) mod bench;
pub(crate) mod config;
pub(crate) mod net;
pub(crate) mod optim;
pub(crate) mod policy;
pub(crate) mod score;
pub(crate) mod teacher;
pub(crate) mod train;
pub(crate) mod verbalizer;
