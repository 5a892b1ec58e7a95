//! Remote policies behind the `Policy` interface: an OpenAI-compatible chat-completions
//! client, SGLang's `/generate` with the hidden state h_last in the same call, and vLLM's
//! chat completions plus its pooling API for h_last (two calls). All speak the driving
//! text contract of `gvla_policy::DrivingText`; the transport has timeouts, retries with
//! exponential backoff and seeded jitter, and a cap on requests in flight. Engine launch
//! flags and versions targeted: `docs/engines.md`.

mod chat;
mod config;
mod error;
mod policy;
mod sglang;
mod transport;
mod vllm;

pub use config::{Engine, RemoteConfig, RemoteSpec, QWEN_VL_IMAGE_TOKEN};
pub use error::{remote_error, RemoteError};
pub use policy::RemotePolicy;

use gvla_core::Horizons;
use gvla_policy::{Policy, PolicyError};

/// Opens a policy by spec: `openai:URL`, `sglang:URL` or `vllm:URL` (each optionally
/// `#CONFIG.json`, a [`RemoteConfig`]) for a remote engine, anything else as
/// `gvla_policy::load_policy` opens it (a checkpoint directory, a baseline).
pub fn load_policy(spec: &str, horizons: &Horizons) -> Result<Box<dyn Policy>, PolicyError> {
    match RemoteSpec::parse(spec)? {
        Some(s) => Ok(Box::new(RemotePolicy::new(s, horizons)?)),
        None => gvla_policy::load_policy(spec, horizons),
    }
}
