//! One HTTP transport per remote policy: JSON POSTs with a per-attempt timeout (bounded by
//! the caller's deadline), retries with exponential backoff and seeded jitter, a cap on
//! requests in flight over all threads, and error bodies turned into typed errors.

use crate::config::RemoteConfig;
use crate::error::RemoteError;
use gvla_policy::PolicyError;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde_json::Value;
use std::sync::{Condvar, Mutex};
use std::time::{Duration, Instant};

/// Longest error text kept from a body that is not a known error shape.
const MAX_ERROR_TEXT: usize = 500;

/// Counting semaphore: at most `n` holders of a [`Slot`].
struct Slots {
    free: Mutex<usize>,
    ready: Condvar,
}

struct Slot<'a>(&'a Slots);

impl Slots {
    fn acquire(&self) -> Slot<'_> {
        let mut free = self.free.lock().unwrap_or_else(|p| p.into_inner());
        while *free == 0 {
            free = self.ready.wait(free).unwrap_or_else(|p| p.into_inner());
        }
        *free -= 1;
        Slot(self)
    }
}

impl Drop for Slot<'_> {
    fn drop(&mut self) {
        *self.0.free.lock().unwrap_or_else(|p| p.into_inner()) += 1;
        self.0.ready.notify_one();
    }
}

/// Why one attempt failed, and whether another may succeed.
enum Attempt {
    Retry(RemoteError),
    Fatal(RemoteError),
}

pub(crate) struct Transport {
    client: reqwest::blocking::Client,
    timeout: Duration,
    retries: u32,
    backoff: (Duration, Duration),
    api_key: Option<String>,
    slots: Slots,
    jitter: Mutex<ChaCha8Rng>,
}

impl Transport {
    pub(crate) fn new(cfg: &RemoteConfig) -> Result<Self, RemoteError> {
        let client =
            reqwest::blocking::Client::builder()
                .build()
                .map_err(|e| RemoteError::Config {
                    path: "(http client)".into(),
                    reason: e.to_string(),
                })?;
        Ok(Self {
            client,
            timeout: Duration::from_millis(cfg.timeout_ms.max(1)),
            retries: cfg.retries,
            backoff: (
                Duration::from_millis(cfg.backoff_ms),
                Duration::from_millis(cfg.backoff_max_ms),
            ),
            api_key: cfg.api_key_env.as_ref().and_then(|k| std::env::var(k).ok()),
            slots: Slots {
                free: Mutex::new(cfg.max_concurrency.max(1)),
                ready: Condvar::new(),
            },
            jitter: Mutex::new(ChaCha8Rng::seed_from_u64(cfg.jitter_seed)),
        })
    }

    /// POSTs `body` to `url` and returns the JSON answer, retrying what may pass on a
    /// second try; stops with `DeadlineExceeded` when `deadline` leaves no time.
    pub(crate) fn post(
        &self,
        url: &str,
        body: &Value,
        deadline: Option<Instant>,
    ) -> Result<Value, PolicyError> {
        let mut attempt = 0;
        loop {
            let timeout = self.attempt_timeout(deadline)?;
            let outcome = {
                let _slot = self.slots.acquire();
                self.once(url, body, timeout)
            };
            let error = match outcome {
                Ok(v) => return Ok(v),
                Err(Attempt::Fatal(e)) => return Err(e.into()),
                Err(Attempt::Retry(e)) => e,
            };
            attempt += 1;
            tracing::debug!(url, attempt, %error, "remote attempt failed");
            if attempt > self.retries {
                return Err(with_attempts(error, attempt).into());
            }
            let wait = self.backoff_delay(attempt - 1);
            if deadline.is_some_and(|d| Instant::now() + wait >= d) {
                return Err(PolicyError::DeadlineExceeded {
                    stage: "remote retry backoff",
                });
            }
            std::thread::sleep(wait);
        }
    }

    /// The configured timeout, cut to what the deadline leaves.
    fn attempt_timeout(&self, deadline: Option<Instant>) -> Result<Duration, PolicyError> {
        match deadline {
            None => Ok(self.timeout),
            Some(d) => {
                let left = d.saturating_duration_since(Instant::now());
                if left.is_zero() {
                    return Err(PolicyError::DeadlineExceeded {
                        stage: "remote request",
                    });
                }
                Ok(left.min(self.timeout))
            }
        }
    }

    /// Exponential backoff (`backoff_ms · 2^retry`, capped) with equal jitter: a delay
    /// drawn uniformly in [delay/2, delay] from the seeded generator.
    fn backoff_delay(&self, retry: u32) -> Duration {
        let (base, cap) = self.backoff;
        let full = base.saturating_mul(1u32 << retry.min(16)).min(cap);
        let half = full / 2;
        let mut rng = self.jitter.lock().unwrap_or_else(|p| p.into_inner());
        half + full.saturating_sub(half).mul_f64(rng.random::<f64>())
    }

    fn once(&self, url: &str, body: &Value, timeout: Duration) -> Result<Value, Attempt> {
        let mut req = self.client.post(url).timeout(timeout).json(body);
        if let Some(k) = &self.api_key {
            req = req.bearer_auth(k);
        }
        let transport = |e: reqwest::Error| {
            if e.is_timeout() {
                Attempt::Retry(RemoteError::Timeout {
                    url: url.to_string(),
                    timeout_ms: timeout.as_millis() as u64,
                    attempts: 1,
                })
            } else {
                Attempt::Retry(RemoteError::Transport {
                    url: url.to_string(),
                    reason: error_chain(&e),
                    attempts: 1,
                })
            }
        };
        let resp = req.send().map_err(transport)?;
        let status = resp.status();
        let text = resp.text().map_err(transport)?;
        if status.is_success() {
            return serde_json::from_str(&text).map_err(|e| {
                Attempt::Fatal(RemoteError::Malformed {
                    url: url.to_string(),
                    reason: format!("not JSON ({e}): {}", clip(&text)),
                })
            });
        }
        let e = RemoteError::Http {
            url: url.to_string(),
            status: status.as_u16(),
            message: error_message(&text),
        };
        let code = status.as_u16();
        if code == 408 || code == 429 || status.is_server_error() {
            Err(Attempt::Retry(e))
        } else {
            Err(Attempt::Fatal(e))
        }
    }
}

/// The error with the number of attempts made.
fn with_attempts(e: RemoteError, n: u32) -> RemoteError {
    match e {
        RemoteError::Timeout {
            url, timeout_ms, ..
        } => RemoteError::Timeout {
            url,
            timeout_ms,
            attempts: n,
        },
        RemoteError::Transport { url, reason, .. } => RemoteError::Transport {
            url,
            reason,
            attempts: n,
        },
        RemoteError::Http {
            url,
            status,
            message,
        } => RemoteError::Http {
            url,
            status,
            message: format!("{message} ({n} attempts)"),
        },
        other => other,
    }
}

/// A reqwest error with its sources (the connect error behind "error sending request").
fn error_chain(e: &reqwest::Error) -> String {
    let mut s = e.to_string();
    let mut cur = std::error::Error::source(e);
    while let Some(c) = cur {
        s.push_str(": ");
        s.push_str(&c.to_string());
        cur = c.source();
    }
    s
}

fn clip(text: &str) -> String {
    match text.char_indices().nth(MAX_ERROR_TEXT) {
        Some((i, _)) => format!("{}…", &text[..i]),
        None => text.to_string(),
    }
}

/// The message of an engine's error body: OpenAI and vLLM `{"error": {"message"}}`,
/// older vLLM and SGLang `{"object": "error", "message"}`, `{"error": "…"}`, FastAPI's
/// `{"detail"}`; else the body's text, clipped.
pub(crate) fn error_message(text: &str) -> String {
    let Ok(v) = serde_json::from_str::<Value>(text) else {
        return clip(text);
    };
    let found = [
        v.pointer("/error/message"),
        v.get("error"),
        v.get("message"),
        v.get("detail"),
    ]
    .into_iter()
    .flatten()
    .find_map(|m| match m {
        Value::String(s) => Some(s.clone()),
        Value::Null | Value::Object(_) => None,
        other => Some(other.to_string()),
    });
    found.unwrap_or_else(|| clip(text))
}
