//! Continuous batching equals single calls bit for bit: contexts prefilled together,
//! fast and slow decodes of different lengths stepped together, a second group joining
//! mid-decode, each result compared with the context's own `prefill` + `decode_*`.

use crate::api::{DecodeOptions, Mode, PlanOutput, Policy, PolicyError};
use crate::train::examples::decision_context;
use crate::vla::tests::tiny_vla;
use gvla_core::{Context, Horizons};
use std::collections::HashMap;

fn same(a: &Result<PlanOutput, PolicyError>, b: &Result<PlanOutput, PolicyError>, what: &str) {
    match (a, b) {
        (Ok(a), Ok(b)) => {
            assert_eq!(a.waypoints, b.waypoints, "{what}: waypoints");
            assert_eq!(a.reasoning, b.reasoning, "{what}: reasoning");
            assert_eq!(a.embedding, b.embedding, "{what}: embedding bits");
            assert_eq!(a.tokens, b.tokens, "{what}: tokens");
        }
        (
            Err(PolicyError::Unparseable { text: x, .. }),
            Err(PolicyError::Unparseable { text: y, .. }),
        ) => {
            assert_eq!(x, y, "{what}: unparseable text")
        }
        (a, b) => panic!("{what}: single {a:?} vs batched {b:?}"),
    }
}

#[test]
fn batched_fast_and_slow_decodes_equal_single_calls() {
    let (vla, data, _) = tiny_vla(6);
    let ctxs: Vec<Context> = data[..10]
        .iter()
        .map(|d| decision_context(d, &Horizons::default()).unwrap())
        .collect();
    let opts = DecodeOptions {
        max_reasoning_tokens: 12,
        ..DecodeOptions::default()
    };
    let mode = |i: usize| if i % 3 == 1 { Mode::Slow } else { Mode::Fast };
    let single: Vec<_> = ctxs
        .iter()
        .enumerate()
        .map(|(i, c)| {
            let mut p = vla.prefill(c).unwrap();
            match mode(i) {
                Mode::Fast => p.decode_fast(&opts),
                Mode::Slow => p.decode_slow(&opts),
            }
        })
        .collect();
    let mut batch = vla.decode_batch().unwrap();
    let mut of = HashMap::new();
    let mut got = HashMap::new();
    let mut sizes = Vec::new();
    for (lo, hi) in [(0, 4), (4, 5), (5, 10)] {
        let group: Vec<&Context> = ctxs[lo..hi].iter().collect();
        let parked = batch.prefill(&group).unwrap();
        for (i, p) in (lo..hi).zip(&parked) {
            let id = batch.start(p.id, mode(i), &opts).unwrap();
            of.insert(id, i);
            // The eager fast plan beside a slow decode: a second decode of one prefill.
            if mode(i) == Mode::Slow {
                let fast = batch.start(p.id, Mode::Fast, &opts).unwrap();
                of.insert(fast, 100 + i);
            }
        }
        for _ in 0..3 {
            sizes.push(batch.running());
            for (id, r) in batch.step().unwrap() {
                got.insert(of[&id], r);
            }
        }
    }
    while batch.running() > 0 {
        sizes.push(batch.running());
        for (id, r) in batch.step().unwrap() {
            got.insert(of[&id], r);
        }
    }
    assert!(
        sizes.iter().any(|&n| n >= 8),
        "the groups never shared a step: {sizes:?}"
    );
    for (i, want) in single.iter().enumerate() {
        same(want, &got[&i], &format!("context {i} ({:?})", mode(i)));
        if mode(i) == Mode::Slow {
            let fast = vla.prefill(&ctxs[i]).unwrap().decode_fast(&opts);
            same(&fast, &got[&(100 + i)], &format!("context {i} eager fast"));
        }
    }
}
