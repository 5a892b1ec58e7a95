//! vLLM's pooling API for h_last: `POST /pooling` with the same chat messages and the
//! generation prompt appended, on a server launched with `--runner pooling` and pooling
//! type LAST without normalisation, so the answer is the final-layer state of the last
//! prompt token, where generation under l_b begins. (The answer itself comes from the
//! chat-completions API, a second call.)

use crate::error::RemoteError;
use serde::Deserialize;
use serde_json::{json, Value};

const HINT: &str = "serve the pooling model with --runner pooling and \
                    --pooler-config '{\"pooling_type\": \"LAST\", \"normalize\": false}'";

pub(crate) fn pooling_body(model: &str, messages: Value) -> Value {
    let body = json!({
        "messages": messages,
        "add_generation_prompt": true,
    });
    crate::chat::with_model(body, model)
}

#[derive(Deserialize)]
struct PoolingResponse {
    data: Vec<PoolingItem>,
}

#[derive(Deserialize)]
struct PoolingItem {
    data: Option<Pooled>,
}

/// LAST pooling gives one vector; ALL (a misconfigured server) one row per token.
#[derive(Deserialize)]
#[serde(untagged)]
enum Pooled {
    Vector(Vec<f32>),
    Matrix(Vec<Vec<f32>>),
}

/// h_last from a pooling answer.
pub(crate) fn pooled(url: &str, v: Value) -> Result<Vec<f32>, RemoteError> {
    let r: PoolingResponse = serde_json::from_value(v).map_err(|e| RemoteError::Malformed {
        url: url.to_string(),
        reason: format!("not a pooling answer: {e}"),
    })?;
    let h = r
        .data
        .into_iter()
        .next()
        .and_then(|item| item.data)
        .and_then(|p| match p {
            Pooled::Vector(h) => Some(h),
            Pooled::Matrix(rows) => rows.into_iter().last(),
        });
    match h {
        Some(h) if !h.is_empty() => Ok(h),
        _ => Err(RemoteError::MissingHiddenState {
            url: url.to_string(),
            hint: HINT,
        }),
    }
}
