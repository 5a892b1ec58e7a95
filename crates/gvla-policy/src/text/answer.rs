//! The answer's text format, its parser and its stop rule.
//!
//! Fast (l_b): `<waypoints>(dx,dy,dtheta)(dx,dy,dtheta)…</waypoints>` with exactly H
//! waypoints. Slow (l_s): the chain of thought first, `<think>scene: … risk: … move: …
//! plan: …</think>`, then the same waypoint block. Whitespace between the parts, inside
//! a waypoint and between waypoints is allowed; numbers are any finite decimal within
//! ±[`MAX_HISTORY_ABS`]. The parser never panics: anything else is
//! [`PolicyError::Unparseable`] carrying the text. Generation stops after the H-th
//! waypoint ([`DrivingText::stop_at`]) or at [`STOP_SEQUENCE`]; text after the H-th
//! waypoint is ignored.

use super::DrivingText;
use crate::api::{Mode, PolicyError};
use gvla_core::{Waypoint, MAX_HISTORY_ABS};
use std::fmt::Write as _;

pub(crate) const OPEN_THINK: &str = "<think>";
pub(crate) const CLOSE_THINK: &str = "</think>";
pub(crate) const OPEN_WAYPOINTS: &str = "<waypoints>";
pub(crate) const CLOSE_WAYPOINTS: &str = "</waypoints>";

/// The stop sequence an engine is given: the end of the waypoint block (engines leave
/// it out of the returned text, which the parser accepts).
pub const STOP_SEQUENCE: &str = CLOSE_WAYPOINTS;

/// Tokens budgeted per waypoint: `(-12.34,-0.05,-0.012)` is ~20 tokens where digits are
/// single tokens (Qwen), with margin.
const TOKENS_PER_WAYPOINT: usize = 24;
/// Tokens budgeted for the tags around the waypoints and the chain of thought.
const TOKENS_FOR_TAGS: usize = 16;

/// A parsed answer.
#[derive(Debug, Clone, PartialEq)]
pub struct Answer {
    /// The chain of thought (slow mode), trimmed, without its tags.
    pub reasoning: Option<String>,
    /// Exactly H waypoints.
    pub waypoints: Vec<Waypoint>,
}

/// Appends `(dx,dy,dtheta)` per waypoint: two decimals for positions, three for heading.
pub(crate) fn write_waypoints<'a>(out: &mut String, ws: impl Iterator<Item = &'a Waypoint>) {
    for w in ws {
        // Writing into a String cannot fail.
        let _ = write!(
            out,
            "({},{},{})",
            fixed(w.dx, 2),
            fixed(w.dy, 2),
            fixed(w.dtheta, 3)
        );
    }
}

/// `x` with `decimals` decimals, a value that rounds to zero without its sign (`0.00`,
/// never `-0.00`).
fn fixed(x: f64, decimals: usize) -> String {
    let s = format!("{x:.decimals$}");
    match s.strip_prefix('-') {
        Some(rest) if rest.bytes().all(|b| b == b'0' || b == b'.') => rest.to_string(),
        _ => s,
    }
}

impl DrivingText {
    /// The answer text for `waypoints` (and a chain of thought in slow mode): the target
    /// of fine-tuning, and what the loopback engines of the tests answer.
    pub fn format_answer(&self, waypoints: &[Waypoint], reasoning: Option<&str>) -> String {
        let mut out = String::new();
        if let Some(z) = reasoning {
            out.push_str(&format!("{OPEN_THINK}\n{}\n{CLOSE_THINK}\n", z.trim()));
        }
        out.push_str(OPEN_WAYPOINTS);
        write_waypoints(&mut out, waypoints.iter());
        out.push_str(CLOSE_WAYPOINTS);
        out
    }

    /// A budget of new tokens for one answer in `mode` (`max_reasoning_tokens` for the
    /// chain of thought in slow mode); the stop rule normally ends generation sooner.
    pub fn max_new_tokens(&self, mode: Mode, max_reasoning_tokens: usize) -> usize {
        let action = self.waypoints() * TOKENS_PER_WAYPOINT + TOKENS_FOR_TAGS;
        match mode {
            Mode::Fast => action,
            Mode::Slow => action + max_reasoning_tokens + TOKENS_FOR_TAGS,
        }
    }

    /// The stop rule for a decoder that streams text: `Some(n)` once the first `n` bytes
    /// of `text` hold a complete answer (H waypoints closed, or the end tag), where
    /// generation should stop; `None` while it is incomplete.
    pub fn stop_at(&self, text: &str) -> Option<usize> {
        let start = waypoint_block_start(text)?;
        let mut closed = 0;
        for (i, c) in text[start..].char_indices() {
            match c {
                ')' => {
                    closed += 1;
                    if closed == self.waypoints() {
                        return Some(start + i + 1);
                    }
                }
                '<' if text[start + i..].starts_with(CLOSE_WAYPOINTS) => {
                    return Some(start + i + CLOSE_WAYPOINTS.len());
                }
                _ => {}
            }
        }
        None
    }

    /// Parses a model's answer in `mode`; never panics. Errors are
    /// [`PolicyError::Unparseable`] with the reason and the whole text.
    pub fn parse(&self, text: &str, mode: Mode) -> Result<Answer, PolicyError> {
        let bad = |reason: String| PolicyError::Unparseable {
            reason,
            text: text.to_string(),
        };
        let (reasoning, rest) = split_reasoning(text, mode).map_err(|r| bad(r.into()))?;
        let Some(open) = rest.find(OPEN_WAYPOINTS) else {
            return Err(bad(format!("no {OPEN_WAYPOINTS} block")));
        };
        let body = &rest[open + OPEN_WAYPOINTS.len()..];
        let body = body.find(CLOSE_WAYPOINTS).map_or(body, |end| &body[..end]);
        let waypoints = parse_waypoints(body, self.waypoints()).map_err(bad)?;
        Ok(Answer {
            reasoning,
            waypoints,
        })
    }
}

/// Where the waypoint block's body starts: after `<waypoints>`, looked for after the
/// chain of thought's end where there is one.
fn waypoint_block_start(text: &str) -> Option<usize> {
    let after_think = text.find(CLOSE_THINK).map_or(0, |i| i + CLOSE_THINK.len());
    let open = text[after_think..].find(OPEN_WAYPOINTS)?;
    Some(after_think + open + OPEN_WAYPOINTS.len())
}

/// The chain of thought and the text after it. Slow mode needs a non-empty
/// `…</think>` (the opening tag may sit in the prompt, as some chat templates put it);
/// fast mode ignores an empty or present thinking block (Qwen3's non-thinking answers
/// open with `<think>\n\n</think>`).
fn split_reasoning(text: &str, mode: Mode) -> Result<(Option<String>, &str), &'static str> {
    let end = text.find(CLOSE_THINK);
    match (mode, end) {
        (Mode::Fast, None) => Ok((None, text)),
        (Mode::Fast, Some(i)) => Ok((None, &text[i + CLOSE_THINK.len()..])),
        (Mode::Slow, None) => Err("slow answer without </think> (no end of reasoning)"),
        (Mode::Slow, Some(i)) => {
            let z = text[..i].trim();
            let z = z.strip_prefix(OPEN_THINK).unwrap_or(z).trim();
            if z.is_empty() {
                return Err("slow answer with an empty chain of thought");
            }
            Ok((Some(z.to_string()), &text[i + CLOSE_THINK.len()..]))
        }
    }
}

/// Exactly `h` waypoints `(dx,dy,dtheta)` from the start of `body`; text after the h-th
/// is ignored (the stop rule ends generation there).
fn parse_waypoints(body: &str, h: usize) -> Result<Vec<Waypoint>, String> {
    let mut out = Vec::with_capacity(h);
    let mut rest = body;
    while out.len() < h {
        let k = out.len() + 1;
        rest = rest.trim_start();
        if rest.is_empty() {
            return Err(format!("{} of {h} waypoints", out.len()));
        }
        let Some(inner) = rest.strip_prefix('(') else {
            return Err(format!("waypoint {k}: expected '('"));
        };
        let Some(close) = inner.find(')') else {
            return Err(format!("waypoint {k}: no closing ')'"));
        };
        out.push(parse_triple(&inner[..close]).map_err(|e| format!("waypoint {k}: {e}"))?);
        rest = &inner[close + 1..];
    }
    Ok(out)
}

/// `dx,dy,dtheta`: three finite numbers within ±MAX_HISTORY_ABS.
fn parse_triple(s: &str) -> Result<Waypoint, String> {
    let mut v = [0.0; 3];
    let mut parts = s.split(',');
    for (slot, name) in v.iter_mut().zip(["dx", "dy", "dtheta"]) {
        let Some(p) = parts.next() else {
            return Err(format!("missing {name}"));
        };
        let x: f64 = p
            .trim()
            .parse()
            .map_err(|_| format!("{name} {:?} is not a number", p.trim()))?;
        if !x.is_finite() || x.abs() > MAX_HISTORY_ABS {
            return Err(format!(
                "{name} {x} is not finite within ±{MAX_HISTORY_ABS}"
            ));
        }
        *slot = x;
    }
    if parts.next().is_some() {
        return Err("more than three numbers".into());
    }
    Ok(Waypoint::new(v[0], v[1], v[2]))
}
