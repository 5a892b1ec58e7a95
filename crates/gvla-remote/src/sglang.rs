//! SGLang's native `POST /generate` (server launched with `--enable-return-hidden-states`,
//! request `return_hidden_states: true`): one call gives the answer text and, in
//! `meta_info.hidden_states`, the prompt's final-layer states (first element, one row per
//! prompt token) then one row per generated token; h_last is the prompt's last row.

use crate::chat::Usage;
use crate::error::RemoteError;
use gvla_policy::{DecodeOptions, Message, Role, STOP_SEQUENCE};
use serde::Deserialize;
use serde_json::{json, Value};

/// What to do when the answer lacks the hidden state.
const HINT: &str = "launch SGLang with --enable-return-hidden-states";

/// The messages rendered with the ChatML template of Qwen models (`/generate` takes a
/// prompt, not messages), the image as `image_token`, ending with the assistant's turn.
pub(crate) fn chatml(messages: &[Message], image_token: &str) -> String {
    let mut out = String::new();
    for m in messages {
        let role = match m.role {
            Role::System => "system",
            Role::User => "user",
            Role::Assistant => "assistant",
        };
        out.push_str("<|im_start|>");
        out.push_str(role);
        out.push('\n');
        for p in &m.parts {
            match p {
                gvla_policy::Part::Image => out.push_str(image_token),
                gvla_policy::Part::Text(t) => out.push_str(t),
            }
        }
        out.push_str("<|im_end|>\n");
    }
    out.push_str("<|im_start|>assistant\n");
    out
}

/// A `/generate` body; `hidden` asks for the hidden states (fast mode).
pub(crate) fn generate_body(
    prompt: String,
    image_url: &str,
    max_new_tokens: usize,
    opts: &DecodeOptions,
    hidden: bool,
) -> Value {
    json!({
        "text": prompt,
        "image_data": image_url,
        "sampling_params": {
            "max_new_tokens": max_new_tokens,
            "temperature": opts.temperature.max(0.0),
            "stop": [STOP_SEQUENCE],
        },
        "return_hidden_states": hidden,
        "stream": false,
    })
}

#[derive(Deserialize)]
struct GenerateResponse {
    text: String,
    meta_info: MetaInfo,
}

#[derive(Deserialize)]
struct MetaInfo {
    #[serde(default)]
    prompt_tokens: usize,
    #[serde(default)]
    completion_tokens: usize,
    hidden_states: Option<Vec<Rows>>,
}

/// One element of `hidden_states`: the prompt's rows, or one generated token's row.
#[derive(Deserialize)]
#[serde(untagged)]
enum Rows {
    Matrix(Vec<Vec<f32>>),
    Vector(Vec<f32>),
}

/// The answer of `/generate`: text, usage and, where asked, h_last.
pub(crate) struct Generated {
    pub text: String,
    pub usage: Usage,
    pub h_last: Option<Vec<f32>>,
}

pub(crate) fn generated(url: &str, v: Value, hidden: bool) -> Result<Generated, RemoteError> {
    // A batch answer is a list; this client sends one prompt.
    let v = match v {
        Value::Array(mut xs) if xs.len() == 1 => xs.remove(0),
        other => other,
    };
    let r: GenerateResponse = serde_json::from_value(v).map_err(|e| RemoteError::Malformed {
        url: url.to_string(),
        reason: format!("not a /generate answer: {e}"),
    })?;
    let h_last = if hidden {
        let first = r.meta_info.hidden_states.and_then(|h| h.into_iter().next());
        let row = match first {
            Some(Rows::Matrix(rows)) => rows.into_iter().last(),
            Some(Rows::Vector(row)) => Some(row),
            None => None,
        };
        match row {
            Some(h) if !h.is_empty() => Some(h),
            _ => {
                return Err(RemoteError::MissingHiddenState {
                    url: url.to_string(),
                    hint: HINT,
                })
            }
        }
    } else {
        None
    };
    Ok(Generated {
        text: r.text,
        usage: Usage {
            prompt_tokens: r.meta_info.prompt_tokens,
            completion_tokens: r.meta_info.completion_tokens,
        },
        h_last,
    })
}
