//! The driving text contract: prompts carry the context and differ only in the
//! instruction, answers round-trip, bad answers are `Unparseable` with their text.

use super::*;
use crate::api::{Mode, PolicyError};
use gvla_core::{Context, Waypoint};

fn ctx(h: &Horizons) -> Context {
    let history = (0..h.past_steps())
        .map(|k| Waypoint::new(-1.5 * k as f64, 0.1 * k as f64, -0.01 * k as f64))
        .collect();
    Context::new(image::RgbImage::new(8, 8), history, h).unwrap()
}

fn plan(h: usize) -> Vec<Waypoint> {
    (1..=h)
        .map(|k| Waypoint::new(1.25 * k as f64, -0.05 * k as f64, 0.002 * k as f64))
        .collect()
}

#[test]
fn both_modes_share_the_context_and_differ_only_in_the_last_part() {
    let t = DrivingText::default();
    let c = ctx(t.horizons());
    let (fast, slow) = (t.messages(&c, Mode::Fast), t.messages(&c, Mode::Slow));
    assert_eq!(fast.len(), 2);
    assert_eq!(fast[0], slow[0]);
    let (f, s) = (&fast[1].parts, &slow[1].parts);
    assert_eq!(f[..f.len() - 1], s[..s.len() - 1]);
    assert_ne!(f.last(), s.last());
    assert_eq!(f[0], Part::Image);
    let text = fast[1].text();
    // H_past = 9 poses, oldest first, ending at the identity.
    assert!(text.contains("<history>(-12.00,0.80,-0.080)"), "{text}");
    assert!(text.contains("(0.00,0.00,0.000)</history>"), "{text}");
    assert_eq!(text.matches('(').count() - 1, 9);
    assert!(text.contains("exactly 24 waypoints, one every 0.25 s over the next 6 s"));
    assert!(slow[1].text().contains("<think>") && !text.contains("<think>"));
}

#[test]
fn answers_round_trip_in_both_modes_within_the_printed_precision() {
    let t = DrivingText::default();
    let p = plan(24);
    let fast = t.parse(&t.format_answer(&p, None), Mode::Fast).unwrap();
    assert_eq!(fast.reasoning, None);
    let z = "scene: urban. risk: headway 2 s. move: keep lane. plan: keep speed.";
    let slow = t.parse(&t.format_answer(&p, Some(z)), Mode::Slow).unwrap();
    assert_eq!(slow.reasoning.as_deref(), Some(z));
    for a in [fast, slow] {
        assert_eq!(a.waypoints.len(), 24);
        for (got, want) in a.waypoints.iter().zip(&p) {
            assert!((got.dx - want.dx).abs() <= 0.005 && (got.dtheta - want.dtheta).abs() <= 5e-4);
        }
    }
}

#[test]
fn engine_variants_parse_stop_sequence_stripped_spaces_and_template_think_tags() {
    let t = DrivingText::new(Horizons {
        future_steps: 2,
        ..Horizons::default()
    });
    let ok = |s: &str, m| t.parse(s, m).map(|a| a.waypoints.len());
    // The engine strips the stop sequence; spaces and newlines inside.
    assert_eq!(
        ok("<waypoints>( 1.0, 0 ,0.1 )\n(2,0.5e-1,-0)", Mode::Fast).unwrap(),
        2
    );
    // Qwen3's empty thinking block in fast mode; the chat template's <think> in the prompt.
    assert_eq!(
        ok("<think>\n\n</think>\n<waypoints>(1,0,0)(2,0,0)", Mode::Fast).unwrap(),
        2
    );
    let slow = t.parse(
        "lead brakes</think><waypoints>(1,0,0)(2,0,0)(9,9,9)junk",
        Mode::Slow,
    );
    assert_eq!(slow.unwrap().reasoning.as_deref(), Some("lead brakes"));
}

#[test]
fn bad_answers_are_unparseable_with_the_reason_and_the_text() {
    let t = DrivingText::default();
    let full = t.format_answer(&plan(24), None);
    let cases = [
        ("no block".to_string(), Mode::Fast, "no <waypoints>"),
        (
            full.replacen("(2.50", "(2.50,7", 1),
            Mode::Fast,
            "waypoint 2: more than three",
        ),
        (
            full.replacen("(3.75", "(NaN", 1),
            Mode::Fast,
            "waypoint 3: dx NaN is not finite",
        ),
        (
            full.replacen("(5.00", "(1e9", 1),
            Mode::Fast,
            "waypoint 4: dx 1000000000",
        ),
        (
            full.replacen("(6.25,", "(x,", 1),
            Mode::Fast,
            "waypoint 5: dx \"x\"",
        ),
        (
            full[..full.len() - 40].to_string(),
            Mode::Fast,
            "waypoint 23: no closing",
        ),
        (full.clone(), Mode::Slow, "without </think>"),
        (format!("<think> </think>{full}"), Mode::Slow, "empty chain"),
        (
            "<waypoints>(1,2,3)".to_string(),
            Mode::Fast,
            "1 of 24 waypoints",
        ),
        (
            "<waypoints>(1,2)".to_string(),
            Mode::Fast,
            "waypoint 1: missing dtheta",
        ),
        (
            "<waypoints>[1,2,3]".to_string(),
            Mode::Fast,
            "waypoint 1: expected '('",
        ),
    ];
    for (text, mode, want) in cases {
        match t.parse(&text, mode) {
            Err(PolicyError::Unparseable { reason, text: got }) => {
                assert!(reason.contains(want), "{reason:?} lacks {want:?}");
                assert_eq!(got, text);
            }
            other => panic!("{text:?}: expected Unparseable, got {other:?}"),
        }
    }
}

#[test]
fn stop_rule_ends_after_the_h_th_waypoint_or_at_the_end_tag() {
    let t = DrivingText::default();
    let full = t.format_answer(&plan(24), Some("scene: x. plan: keep."));
    let end = full.find(STOP_SEQUENCE).unwrap();
    // Streaming: incomplete prefixes do not stop; the 24th ')' does.
    for n in 0..end {
        assert_eq!(t.stop_at(&full[..n]), None, "stopped early at {n}");
    }
    assert_eq!(t.stop_at(&full), Some(end));
    // Parentheses of the chain of thought do not count; an early end tag stops.
    assert_eq!(t.stop_at("<think>(a)(b)</think><waypoints>(1,0,0)"), None);
    let short = "<waypoints>(1,0,0)</waypoints>more";
    assert_eq!(t.stop_at(short), Some(short.len() - 4));
    assert!(t.max_new_tokens(Mode::Slow, 96) > t.max_new_tokens(Mode::Fast, 96));
}
