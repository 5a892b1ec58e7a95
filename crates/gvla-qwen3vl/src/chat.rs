//! The Qwen3-VL chat format of the contract's messages (`gvla_policy::Message`), rendered
//! natively (no template engine): `<|im_start|>{role}\n{content}<|im_end|>\n` per message, the
//! image as `<|vision_start|><|image_pad|><|vision_end|>`, and `<|im_start|>assistant\n` as the
//! generation prompt. It is the string Qwen3-VL's `chat_template.jinja` renders for such
//! messages (no tools, no thinking block); the conformance fixture checks it token for token.

use crate::model::{IMAGE_PAD, VISION_END, VISION_START};
use gvla_policy::{Message, Part, Role};

/// One user message: the image (where there is one), then `text`.
pub fn user(image: bool, text: &str) -> Message {
    let mut parts = Vec::new();
    if image {
        parts.push(Part::Image);
    }
    parts.push(Part::Text(text.to_string()));
    Message {
        role: Role::User,
        parts,
    }
}

/// The prompt string of `messages`.
pub fn render(messages: &[Message], add_generation_prompt: bool) -> String {
    let mut s = String::new();
    for m in messages {
        s.push_str("<|im_start|>");
        s.push_str(match m.role {
            Role::System => "system",
            Role::User => "user",
            Role::Assistant => "assistant",
        });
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
