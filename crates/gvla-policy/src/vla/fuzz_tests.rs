//! Fuzz target (property-based): the micro VLA's output parser, `MicroVla::to_plan` with
//! `Tokenizer::decode_text` and `Codebook::decode` behind it, on generated rows of any
//! token ids, code values, lengths and grammar errors, and on any history. Property: a
//! plan of exactly H finite waypoints or `PolicyError::Unparseable`, never a panic; a row
//! made from a labelled decision (its chain of thought and its codes) round-trips.
//! Case counts: `gvla_fuzz` (crates/gvla-fuzz) (`GVLA_FUZZ_CASES` for a long run).

use gvla_fuzz as fuzz;

use super::tests::tiny_vla;
use crate::api::{Mode, PolicyError};
use crate::inputs::Prepared;
use crate::tokens::cot::label_cot;
use crate::vla::decode::RowOut;
use crate::vla::micro_vla::MicroVla;
use gvla_core::{Waypoint, MAX_HISTORY_ABS};
use proptest::prelude::*;
use std::sync::LazyLock;

static VLA: LazyLock<(MicroVla, Vec<gvla_data::Decision>)> = LazyLock::new(|| {
    let (vla, data, _) = tiny_vla(7);
    (vla, data)
});

fn item(history: Vec<Waypoint>) -> Prepared {
    Prepared {
        patches: vec![],
        history: vec![],
        raw_history: history,
    }
}

fn coordinate() -> impl Strategy<Value = f64> {
    prop_oneof![
        -MAX_HISTORY_ABS..MAX_HISTORY_ABS,
        -50.0f64..50.0,
        Just(0.0),
        Just(MAX_HISTORY_ABS)
    ]
}

fn history() -> impl Strategy<Value = Vec<Waypoint>> {
    proptest::collection::vec((coordinate(), coordinate(), coordinate()), 0..12).prop_map(|xs| {
        xs.into_iter()
            .map(|(x, y, t)| Waypoint::new(x, y, t))
            .collect()
    })
}

fn row() -> impl Strategy<Value = RowOut> {
    let ids = || prop_oneof![any::<u32>(), 0u32..400];
    (
        proptest::collection::vec(ids(), 0..40),
        proptest::collection::vec(ids(), 0..30),
        // The decoder's grammar errors are non-empty sentences.
        proptest::option::of((1usize..12).prop_map(|n| "no end ".repeat(n))),
    )
        .prop_map(|(thought, codes, error)| RowOut {
            thought,
            codes,
            error,
        })
}

proptest! {
    #![proptest_config(fuzz::config(2000))]

    #[test]
    fn any_generated_row_is_a_plan_or_unparseable(
        row in row(),
        history in history(),
        slow in any::<bool>(),
    ) {
        let (vla, _) = &*VLA;
        let mode = if slow { Mode::Slow } else { Mode::Fast };
        match vla.to_plan(&row, &item(history), mode, vec![], Default::default()) {
            Ok(plan) => {
                prop_assert!(row.error.is_none());
                prop_assert_eq!(plan.waypoints.len(), vla.meta().horizons.future_steps);
                prop_assert_eq!(plan.reasoning.is_some(), slow);
                let finite = |w: &Waypoint| w.dx.is_finite() && w.dy.is_finite() && w.dtheta.is_finite();
                prop_assert!(plan.waypoints.iter().all(finite));
            }
            Err(PolicyError::Unparseable { reason, .. }) => prop_assert!(!reason.is_empty()),
            Err(e) => prop_assert!(false, "not a parse error: {e}"),
        }
    }

    #[test]
    fn a_labelled_decision_round_trips(k in 0usize..24) {
        let (vla, data) = &*VLA;
        let d = &data[k % data.len()];
        let text = label_cot(d);
        let row = RowOut {
            thought: vla.tokenizer().encode_text(&text),
            codes: vla.codebook().encode(&d.history, &d.future),
            error: None,
        };
        let plan = vla
            .to_plan(&row, &item(d.history.clone()), Mode::Slow, vec![], Default::default())
            .map_err(|e| TestCaseError::fail(e.to_string()))?;
        let text_back = vla.tokenizer().decode_text(&row.thought);
        prop_assert_eq!(&plan.reasoning, &text_back);
        let again = vla.tokenizer().encode_text(plan.reasoning.as_deref().unwrap_or_default());
        prop_assert_eq!(again, row.thought);
        let want = vla.codebook().decode(&d.history, &row.codes);
        prop_assert_eq!(Some(plan.waypoints), want);
    }
}
