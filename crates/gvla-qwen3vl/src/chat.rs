//! The Qwen3-VL chat format for image and text content, rendered natively (no template
//! engine): `<|im_start|>{role}\n{content}<|im_end|>\n` per message, an image as
//! `<|vision_start|><|image_pad|><|vision_end|>`, and `<|im_start|>assistant\n` as the
//! generation prompt. It is the string Qwen3-VL's `chat_template.jinja` renders for such
//! messages (no tools, no thinking block); the conformance fixture checks it token for token.

use crate::model::{IMAGE_PAD, VISION_END, VISION_START};

/// One part of a message's content.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Part {
    Image,
    Text(String),
}

/// One chat message.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Message {
    pub role: String,
    pub parts: Vec<Part>,
}

impl Message {
    pub fn system(text: impl Into<String>) -> Self {
        Self {
            role: "system".into(),
            parts: vec![Part::Text(text.into())],
        }
    }
    pub fn user(parts: Vec<Part>) -> Self {
        Self {
            role: "user".into(),
            parts,
        }
    }
}

/// The prompt string of `messages`.
pub fn render(messages: &[Message], add_generation_prompt: bool) -> String {
    let mut s = String::new();
    for m in messages {
        s.push_str("<|im_start|>");
        s.push_str(&m.role);
        s.push('\n');
        for p in &m.parts {
            match p {
                Part::Image => {
                    s.push_str(VISION_START);
                    s.push_str(IMAGE_PAD);
                    s.push_str(VISION_END);
                }
                Part::Text(t) => s.push_str(t),
            }
        }
        s.push_str("<|im_end|>\n");
    }
    if add_generation_prompt {
        s.push_str("<|im_start|>assistant\n");
    }
    s
}
