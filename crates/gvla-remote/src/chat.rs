//! The OpenAI chat-completions wire format (OpenAI, and vLLM's and SGLang's compatible
//! servers): the driving text contract's messages with the image as a base64 PNG data
//! URL, and the answer's text and token usage.

use crate::error::RemoteError;
use gvla_policy::{DecodeOptions, Message, Mode, Part, STOP_SEQUENCE};
use serde::Deserialize;
use serde_json::{json, Value};

/// `messages` of a request: a message with text only is sent as a string (what every
/// server accepts for `system`), one with the image as content parts.
pub(crate) fn messages_json(messages: &[Message], image_url: &str) -> Value {
    let one = |m: &Message| {
        let content = if m.parts.iter().all(|p| matches!(p, Part::Text(_))) {
            Value::String(m.text())
        } else {
            Value::Array(
                m.parts
                    .iter()
                    .map(|p| match p {
                        Part::Image => {
                            json!({"type": "image_url", "image_url": {"url": image_url}})
                        }
                        Part::Text(t) => json!({"type": "text", "text": t}),
                    })
                    .collect(),
            )
        };
        json!({"role": m.role, "content": content})
    };
    Value::Array(messages.iter().map(one).collect())
}

/// A `POST /v1/chat/completions` body: greedy unless `temperature > 0` (then seeded), the
/// contract's stop sequence and token budget.
pub(crate) fn chat_body(
    model: &str,
    messages: Value,
    max_tokens: usize,
    opts: &DecodeOptions,
) -> Value {
    let mut body = json!({
        "messages": messages,
        "max_tokens": max_tokens,
        "temperature": opts.temperature.max(0.0),
        "stop": [STOP_SEQUENCE],
        "n": 1,
        "stream": false,
    });
    if opts.temperature > 0.0 {
        body["seed"] = json!(opts.seed);
    }
    with_model(body, model)
}

/// `body` with its `model` key, left out when `model` is empty.
pub(crate) fn with_model(mut body: Value, model: &str) -> Value {
    if !model.is_empty() {
        body["model"] = json!(model);
    }
    body
}

#[derive(Deserialize)]
struct ChatResponse {
    choices: Vec<Choice>,
    usage: Option<Usage>,
}

#[derive(Deserialize)]
struct Choice {
    message: ChoiceMessage,
}

#[derive(Deserialize)]
struct ChoiceMessage {
    content: Option<String>,
    /// Split out by a server-side reasoning parser (vLLM, SGLang `--reasoning-parser`).
    reasoning_content: Option<String>,
    reasoning: Option<String>,
}

#[derive(Deserialize, Default)]
pub(crate) struct Usage {
    #[serde(default)]
    pub prompt_tokens: usize,
    #[serde(default)]
    pub completion_tokens: usize,
}

/// The answer text of a chat completion (a reasoning field put back in its `<think>`
/// block, so the contract's parser sees one text) and its usage.
pub(crate) fn chat_answer(url: &str, v: Value, mode: Mode) -> Result<(String, Usage), RemoteError> {
    let r: ChatResponse = serde_json::from_value(v).map_err(|e| RemoteError::Malformed {
        url: url.to_string(),
        reason: format!("not a chat completion: {e}"),
    })?;
    let Some(choice) = r.choices.into_iter().next() else {
        return Err(RemoteError::Malformed {
            url: url.to_string(),
            reason: "no choices".into(),
        });
    };
    let m = choice.message;
    let content = m.content.unwrap_or_default();
    let text = match m.reasoning_content.or(m.reasoning) {
        Some(z) if mode == Mode::Slow && !z.trim().is_empty() => {
            format!("<think>{z}</think>{content}")
        }
        _ => content,
    };
    Ok((text, r.usage.unwrap_or_default()))
}
