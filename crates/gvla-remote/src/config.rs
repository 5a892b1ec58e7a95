//! A remote policy's spec (`openai:URL`, `sglang:URL`, `vllm:URL`, each optionally
//! `#CONFIG.json`) and its config: the model name and the transport's limits.

use crate::error::RemoteError;
use serde::{Deserialize, Serialize};
use std::path::Path;

/// Which engine API a remote policy speaks.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Engine {
    /// OpenAI-compatible `POST /v1/chat/completions` (no hidden state).
    Openai,
    /// SGLang native `POST /generate` with `return_hidden_states` (one call).
    Sglang,
    /// vLLM: `POST /v1/chat/completions` plus `POST /pooling` for h_last (two calls).
    Vllm,
}

impl Engine {
    pub fn as_str(self) -> &'static str {
        match self {
            Engine::Openai => "openai",
            Engine::Sglang => "sglang",
            Engine::Vllm => "vllm",
        }
    }
}

/// Tokens of Qwen2/2.5/3-VL's chat template around one image.
pub const QWEN_VL_IMAGE_TOKEN: &str = "<|vision_start|><|image_pad|><|vision_end|>";

/// The remote policy's config file (every field optional).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RemoteConfig {
    /// `model` sent with each request; left out when empty (SGLang and vLLM then use
    /// the model they serve).
    pub model: String,
    /// Dimension d of h_last; 0 learns it from the first answer (`gvla serve` needs it
    /// up front to check the governor).
    pub embedding_dim: usize,
    /// Limit of one attempt (connect, send, answer), milliseconds.
    pub timeout_ms: u64,
    /// Retries after the first attempt, on timeouts, connection errors and HTTP
    /// 408/429/5xx (never on other 4xx or a malformed body).
    pub retries: u32,
    /// First backoff delay, doubled per retry up to `backoff_max_ms`; each delay is
    /// drawn in [delay/2, delay] (seeded jitter).
    pub backoff_ms: u64,
    pub backoff_max_ms: u64,
    /// Seed of the backoff jitter.
    pub jitter_seed: u64,
    /// Requests in flight at once from this policy, over all threads (`plan_batch`
    /// runs this many in parallel).
    pub max_concurrency: usize,
    /// Name of an environment variable holding a bearer token, where the engine wants
    /// one (`--api-key`).
    pub api_key_env: Option<String>,
    /// vLLM: base URL of the pooling server (a second `vllm serve --runner pooling`);
    /// default the generate URL.
    pub pooling_url: Option<String>,
    /// SGLang `/generate` takes a rendered prompt: the image placeholder of the model's
    /// chat template (default Qwen-VL's).
    pub image_token: String,
    /// Whether the engine's model answers the slow instruction l_s (θ_b = θ_s).
    pub supports_slow: bool,
}

impl Default for RemoteConfig {
    fn default() -> Self {
        Self {
            model: String::new(),
            embedding_dim: 0,
            timeout_ms: 60_000,
            retries: 3,
            backoff_ms: 200,
            backoff_max_ms: 5_000,
            jitter_seed: 0,
            max_concurrency: 8,
            api_key_env: None,
            pooling_url: None,
            image_token: QWEN_VL_IMAGE_TOKEN.to_string(),
            supports_slow: true,
        }
    }
}

impl RemoteConfig {
    /// Reads a config file; errors name the file and serde's field and position.
    pub fn read(path: &Path) -> Result<Self, RemoteError> {
        let bad = |reason: String| RemoteError::Config {
            path: path.display().to_string(),
            reason,
        };
        let bytes = std::fs::read(path).map_err(|e| bad(e.to_string()))?;
        let c: Self = serde_json::from_slice(&bytes).map_err(|e| bad(e.to_string()))?;
        if c.max_concurrency == 0 {
            return Err(bad("max_concurrency must be >= 1".into()));
        }
        if c.timeout_ms == 0 {
            return Err(bad("timeout_ms must be >= 1".into()));
        }
        Ok(c)
    }
}

/// A parsed remote policy spec.
#[derive(Debug, Clone, PartialEq)]
pub struct RemoteSpec {
    pub engine: Engine,
    /// Base URL, without a trailing slash.
    pub url: String,
    pub config: RemoteConfig,
}

impl RemoteSpec {
    /// `Ok(None)` when `spec` names no remote engine (a local policy); otherwise the
    /// engine, the `http://` base URL and the config read from the `#CONFIG.json` suffix
    /// (defaults without one).
    pub fn parse(spec: &str) -> Result<Option<Self>, RemoteError> {
        let Some((kind, rest)) = spec.split_once(':') else {
            return Ok(None);
        };
        let engine = match kind {
            "openai" => Engine::Openai,
            "sglang" => Engine::Sglang,
            "vllm" => Engine::Vllm,
            _ => return Ok(None),
        };
        let bad = |reason: &str| RemoteError::Spec {
            spec: spec.to_string(),
            reason: reason.to_string(),
        };
        let (url, config) = match rest.split_once('#') {
            Some((u, path)) => (u, RemoteConfig::read(Path::new(path))?),
            None => (rest, RemoteConfig::default()),
        };
        if url.starts_with("https://") {
            return Err(bad("https is not built in (reqwest without TLS): use http:// on a private network or a TLS-terminating proxy"));
        }
        if !url.starts_with("http://") || url.len() <= "http://".len() {
            return Err(bad("expected KIND:http://HOST:PORT[#CONFIG.json]"));
        }
        Ok(Some(Self {
            engine,
            url: url.trim_end_matches('/').to_string(),
            config,
        }))
    }
}
