//! The driving text contract for real (text-generating) VLAs, local or remote: the chat
//! messages of the fast instruction l_b and the slow instruction l_s ([`prompt`]), and the
//! answer's format, parser and stop rule ([`answer`]). One home for every backend that
//! talks to a model in text (a native Qwen3-VL, an OpenAI-compatible, SGLang or vLLM
//! engine); the format is documented in `docs/policy.md` ("Driving text contract").

pub mod answer;
pub mod prompt;

#[cfg(test)]
mod fuzz_tests;
#[cfg(test)]
mod tests;

pub use answer::{Answer, STOP_SEQUENCE};
pub use prompt::{Message, Part, Role};

use gvla_core::Horizons;

/// The contract on one set of horizons: H waypoints every t_s, H_past history poses.
/// Prompts state these numbers; the parser and the stop rule count H.
#[derive(Debug, Clone, PartialEq)]
pub struct DrivingText {
    horizons: Horizons,
}

impl DrivingText {
    /// The contract for data on `horizons` (a dataset's `meta.json`; the paper's are
    /// t_s = 0.25 s, H = 24, T_hist = 2 s so H_past = 9).
    pub fn new(horizons: Horizons) -> Self {
        Self { horizons }
    }

    pub fn horizons(&self) -> &Horizons {
        &self.horizons
    }

    /// H, the number of waypoints an answer holds.
    pub fn waypoints(&self) -> usize {
        self.horizons.future_steps
    }
}

impl Default for DrivingText {
    fn default() -> Self {
        Self::new(Horizons::default())
    }
}
