//! The chat messages of l_b and l_s. Both modes share the same environmental context, a
//! system message and a user message holding the front image o_t and the ego history, and
//! differ only in the last text part, the instruction: an engine's prefix cache (SGLang's
//! radix cache, vLLM's automatic prefix caching) reuses the shared context across modes,
//! as the micro VLA's `Prefilled::decode_slow` reuses its KV cache.

use super::answer::{write_waypoints, CLOSE_THINK, CLOSE_WAYPOINTS, OPEN_THINK, OPEN_WAYPOINTS};
use super::DrivingText;
use crate::api::Mode;
use gvla_core::{Context, Waypoint};
use serde::Serialize;

/// Who speaks a message (the chat roles of every OpenAI-style template).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Role {
    System,
    User,
    Assistant,
}

/// One part of a message's content.
#[derive(Debug, Clone, PartialEq)]
pub enum Part {
    /// The context's front camera image o_t (the backend encodes it: a PNG data URL for a
    /// chat-completions engine, pixel patches for a native model).
    Image,
    Text(String),
}

/// One chat message.
#[derive(Debug, Clone, PartialEq)]
pub struct Message {
    pub role: Role,
    pub parts: Vec<Part>,
}

impl Message {
    /// The message's text parts joined (the image left out).
    pub fn text(&self) -> String {
        self.parts
            .iter()
            .filter_map(|p| match p {
                Part::Text(t) => Some(t.as_str()),
                Part::Image => None,
            })
            .collect()
    }
}

impl DrivingText {
    /// The system message: the frame conventions and the waypoint notation, shared by
    /// both modes.
    pub fn system(&self) -> String {
        format!(
            "You are the driving policy of the ego vehicle. Poses and waypoints are relative \
             to the current pose x_t, in its body frame: x forward and y left in metres, \
             heading counter-clockwise in radians. A waypoint is written (dx,dy,dtheta) with \
             two decimals for dx and dy and three for dtheta, waypoints one after another \
             without separators, between {OPEN_WAYPOINTS} and {CLOSE_WAYPOINTS}."
        )
    }

    /// The shared context text: the history u_{t−k|t}, oldest first (k = H_past − 1 down
    /// to 0, the last being the current pose, the identity).
    pub fn context_text(&self, history: &[Waypoint]) -> String {
        let h = &self.horizons;
        let mut poses = String::new();
        write_waypoints(&mut poses, history.iter().rev());
        format!(
            "The image is the front camera at time t. Ego history over the last {} s, one \
             pose every {} s, oldest first, the last one the current pose: \
             <history>{poses}</history>",
            h.history_s, h.dt_s
        )
    }

    /// The instruction: l_b (waypoints directly) or l_s (chain of thought, then waypoints).
    pub fn instruction(&self, mode: Mode) -> String {
        let h = &self.horizons;
        let answer = format!(
            "{OPEN_WAYPOINTS}(dx,dy,dtheta)…{CLOSE_WAYPOINTS} with exactly {} waypoints, one \
             every {} s over the next {} s",
            h.future_steps,
            h.dt_s,
            h.future_s()
        );
        match mode {
            Mode::Fast => format!("Predict the trajectory. Answer only with {answer}."),
            Mode::Slow => format!(
                "Reason first, between {OPEN_THINK} and {CLOSE_THINK}, in four sections: \
                 `scene:` what is observable now, `risk:` headway, time to collision, \
                 stopping distance and the deceleration needed, `move:` the manoeuvre and \
                 why, `plan:` the speed and lateral change over the horizon. Then answer \
                 with {answer}."
            ),
        }
    }

    /// The chat messages of one decision in `mode`: system, then user with the image, the
    /// shared context text and the instruction as its last part.
    pub fn messages(&self, ctx: &Context, mode: Mode) -> Vec<Message> {
        vec![
            Message {
                role: Role::System,
                parts: vec![Part::Text(self.system())],
            },
            Message {
                role: Role::User,
                parts: vec![
                    Part::Image,
                    Part::Text(self.context_text(ctx.history())),
                    Part::Text(format!("\n{}", self.instruction(mode))),
                ],
            },
        ]
    }

    /// The expected assistant message of a training example (what a checkpoint fine-tuned
    /// for this contract answers): [`DrivingText::format_answer`] as a message.
    pub fn assistant(&self, waypoints: &[Waypoint], reasoning: Option<&str>) -> Message {
        Message {
            role: Role::Assistant,
            parts: vec![Part::Text(self.format_answer(waypoints, reasoning))],
        }
    }
}
