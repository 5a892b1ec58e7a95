//! Fuzz target (property-based): the driving text parser `DrivingText::parse` and the
//! stop rule `DrivingText::stop_at` on any text, on damaged valid answers and on valid
//! answers of any waypoints and chain of thought. Property: H finite waypoints within
//! bounds or `PolicyError::Unparseable` with a reason and the unchanged text, never a
//! panic; the stop rule cuts at a char boundary; a valid answer round-trips within the
//! printed precision, and so does its prefix cut by the stop rule.
//! Case counts: `gvla_fuzz` (crates/gvla-fuzz) (`GVLA_FUZZ_CASES` for a long run); the CI
//! default is [`CASES`] per property.

use super::*;
use crate::api::{Mode, PolicyError};
use gvla_core::{Waypoint, MAX_HISTORY_ABS};
use gvla_fuzz as fuzz;
use proptest::prelude::*;

/// CI cases per property (each case parses a few kB at most: ~1 s in release).
const CASES: u32 = 2000;

fn mode() -> impl Strategy<Value = Mode> {
    prop_oneof![Just(Mode::Fast), Just(Mode::Slow)]
}

fn waypoints(h: usize) -> impl Strategy<Value = Vec<Waypoint>> {
    let c = || prop_oneof![-500.0f64..500.0, -9999.0f64..9999.0, Just(0.0)];
    proptest::collection::vec((c(), c(), -7.0f64..7.0), h).prop_map(|v| {
        v.into_iter()
            .map(|(x, y, t)| Waypoint::new(x, y, t))
            .collect()
    })
}

/// A chain of thought without the tags it is wrapped in.
fn reasoning() -> impl Strategy<Value = String> {
    "[a-z0-9 .:,()]{1,80}".prop_filter("not blank", |s| !s.trim().is_empty())
}

fn check(t: &DrivingText, text: &str, mode: Mode) -> Result<(), TestCaseError> {
    if let Some(n) = t.stop_at(text) {
        prop_assert!(n <= text.len() && text.is_char_boundary(n));
    }
    match t.parse(text, mode) {
        Ok(a) => {
            prop_assert_eq!(a.waypoints.len(), t.waypoints());
            for w in &a.waypoints {
                for v in [w.dx, w.dy, w.dtheta] {
                    prop_assert!(v.is_finite() && v.abs() <= MAX_HISTORY_ABS);
                }
            }
            prop_assert_eq!(a.reasoning.is_some(), mode == Mode::Slow);
        }
        Err(PolicyError::Unparseable { reason, text: got }) => {
            prop_assert!(!reason.is_empty());
            prop_assert_eq!(got, text);
        }
        Err(other) => prop_assert!(false, "unexpected error {other:?}"),
    }
    Ok(())
}

proptest! {
    #![proptest_config(fuzz::config(CASES))]

    #[test]
    fn any_text_parses_or_is_unparseable(text in "\\PC{0,200}", m in mode(), h in 1usize..30) {
        let t = DrivingText::new(Horizons { future_steps: h, ..Horizons::default() });
        check(&t, &text, m)?;
        check(&t, &format!("<think>{text}</think><waypoints>{text}"), m)?;
    }

    #[test]
    fn damaged_answers_parse_or_are_unparseable(
        wps in waypoints(24),
        z in proptest::option::of(reasoning()),
        damage in fuzz::mutations(6),
        m in mode(),
    ) {
        let t = DrivingText::default();
        let bytes = fuzz::apply(t.format_answer(&wps, z.as_deref()).as_bytes(), &damage);
        check(&t, &String::from_utf8_lossy(&bytes), m)?;
    }

    #[test]
    fn valid_answers_round_trip(wps in waypoints(24), z in proptest::option::of(reasoning())) {
        let t = DrivingText::default();
        let mode = if z.is_some() { Mode::Slow } else { Mode::Fast };
        let text = t.format_answer(&wps, z.as_deref());
        let cut = t.stop_at(&text);
        prop_assert_eq!(cut, text.find(STOP_SEQUENCE));
        for s in [text.as_str(), &text[..cut.unwrap_or(0)]] {
            let a = t.parse(s, mode).map_err(|e| TestCaseError::fail(e.to_string()))?;
            prop_assert_eq!(a.reasoning.as_deref(), z.as_deref().map(str::trim));
            for (got, want) in a.waypoints.iter().zip(&wps) {
                prop_assert!((got.dx - want.dx).abs() <= 0.0051);
                prop_assert!((got.dy - want.dy).abs() <= 0.0051);
                prop_assert!((got.dtheta - want.dtheta).abs() <= 0.00051);
            }
        }
    }
}
