//! The backend behind `Policy` on the tiny random checkpoint: the governor's embedding is
//! h_last of the l_b prefill, slow decoding reusing the shared prefix equals a fresh prefill of
//! l_s, a random model's answer is `Unparseable` (never a panic), deadlines are honoured.
#![allow(clippy::unwrap_used)] // Test helpers: a panic is a test failure.

use gvla_core::{Context, Horizons, Waypoint};
use gvla_policy::{DecodeOptions, DrivingText, Mode, Policy, PolicyError};
use gvla_qwen3vl::{Qwen3Vl, Qwen3VlPolicy};
use std::time::Instant;

mod common;
use common::{fixture, image};

fn horizons() -> Horizons {
    // Few waypoints and history poses keep the prompts and answers short.
    Horizons {
        future_steps: 4,
        history_s: 1.0,
        ..Horizons::default()
    }
}

fn ctx() -> Context {
    let h = horizons();
    let history = (0..h.past_steps())
        .map(|k| Waypoint::new(-(k as f64), 0.0, 0.0))
        .collect();
    Context::new(image("image.png"), history, &h).unwrap()
}

#[test]
fn embedding_is_h_last_of_the_fast_prefill_and_slow_reuses_the_prefix() {
    let dir = fixture().join("checkpoint");
    let policy = Qwen3VlPolicy::load(&dir, &horizons()).unwrap();
    let info = policy.info();
    assert_eq!(info.embedding_dim, 64);
    assert!(info.supports_slow && info.name.starts_with("qwen3vl:"));
    assert_eq!(
        policy.fingerprint(),
        Qwen3VlPolicy::load(&dir, &horizons())
            .unwrap()
            .fingerprint()
    );

    let model = Qwen3Vl::load(&dir).unwrap();
    let text = DrivingText::new(horizons());
    let c = ctx();
    let fast = model
        .encode_chat(&text.messages(&c, Mode::Fast), Some(c.image()))
        .unwrap();
    let slow = model
        .encode_chat(&text.messages(&c, Mode::Slow), Some(c.image()))
        .unwrap();
    let fresh_fast = model.prefill(&fast).unwrap();
    let pre = policy.prefill(&c).unwrap();
    assert_eq!(pre.embedding(), fresh_fast.h_last().unwrap().as_slice());

    // The l_s prompt continued from the l_b cache equals its own prefill.
    let shared = fast
        .ids
        .iter()
        .zip(&slow.ids)
        .take_while(|(a, b)| a == b)
        .count();
    assert!(shared > fast.ids.len() / 2 && shared < slow.ids.len());
    let mut s = fresh_fast.clone();
    model.rewind(&mut s, shared).unwrap();
    model.extend(&mut s, &slow.ids[shared..]).unwrap();
    let fresh_slow = model.prefill(&slow).unwrap();
    let err = s
        .last_logits
        .iter()
        .zip(&fresh_slow.last_logits)
        .map(|(a, b)| (a - b).abs())
        .fold(0f32, f32::max);
    assert!(err <= 1e-4, "reused-prefix logits differ by {err}");
    assert_eq!(s.len(), slow.ids.len());
}

#[test]
fn a_random_model_answers_unparseable_and_deadlines_are_honoured() {
    let policy = Qwen3VlPolicy::load(&fixture().join("checkpoint"), &horizons()).unwrap();
    let c = ctx();
    let opts = DecodeOptions::default();
    for mode in [Mode::Fast, Mode::Slow] {
        match policy.plan(&c, mode, &opts) {
            Err(PolicyError::Unparseable { reason, .. }) => assert!(!reason.is_empty()),
            other => panic!("{mode:?}: expected Unparseable, got {other:?}"),
        }
    }
    let late = DecodeOptions {
        deadline: Some(Instant::now()),
        ..DecodeOptions::default()
    };
    let mut pre = policy.prefill(&c).unwrap();
    assert!(matches!(
        pre.decode_fast(&late),
        Err(PolicyError::DeadlineExceeded { .. })
    ));
}
