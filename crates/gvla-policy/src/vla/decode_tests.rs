//! Twin rows (one prefill's cache, the same tokens fed since) are stepped once and copied:
//! at every step each row's cache and state are the bits of decoding every row on its own.

use super::{step, twins, Row, RowOut};
use crate::api::{DecodeOptions, Mode};
use crate::tokens::tokenizer::SLOW;
use crate::train::examples::decision_context;
use crate::vla::tests::tiny_vla;
use gvla_core::Horizons;
use std::collections::HashMap;

#[test]
fn twins_are_stepped_once_with_the_bits_of_stepping_each() {
    let (vla, data, _) = tiny_vla(7);
    let items: Vec<_> = data[..2]
        .iter()
        .map(|d| vla.prepare(&decision_context(d, &Horizons::default()).unwrap()))
        .collect();
    let (kvs, last, _, _) = vla
        .prefill_batch(&items.iter().collect::<Vec<_>>(), Mode::Slow)
        .unwrap();
    let states: Vec<Vec<f32>> = last.to_vec2().unwrap();
    // Per prefill: a greedy chain, two chains of one seed (twins to the end), two more
    // seeds; sampled thoughts diverge from one another after their first words.
    let opts: Vec<DecodeOptions> = [None, Some(3), Some(3), Some(4), Some(5)]
        .iter()
        .map(|s| DecodeOptions {
            max_reasoning_tokens: 10,
            temperature: if s.is_some() { 1.0 } else { 0.0 },
            seed: s.unwrap_or(0),
            ..DecodeOptions::default()
        })
        .collect();
    let rows = |shared: bool| -> Vec<(usize, Row)> {
        let mut out = Vec::new();
        for (kv, h) in kvs.iter().zip(&states) {
            for o in &opts {
                let mut kv = kv.clone();
                if !shared {
                    kv.unseal();
                }
                let row = Row::after_instruction(&vla.net, &vla.tok, kv, h.clone(), SLOW, o);
                out.push((out.len(), row));
            }
        }
        out
    };
    let (mut shared, mut alone) = (rows(true), rows(false));
    let found = |rows: &[(usize, Row)]| twins(rows, true, |_| true).iter().flatten().count();
    // One state per prefill, so every other row of it is a twin; none without a lineage.
    assert_eq!(found(&shared), 2 * (opts.len() - 1));
    assert_eq!(found(&alone), 0);
    let steps = vla.meta.horizons.future_steps;
    let (mut a, mut b): (HashMap<usize, RowOut>, HashMap<usize, RowOut>) = Default::default();
    let mut stepped_twins = 0;
    while !shared.is_empty() || !alone.is_empty() {
        for (k, r) in step(&vla.net, &vla.tok, steps, &mut shared).unwrap() {
            a.insert(k, r.unwrap());
        }
        for (k, r) in step(&vla.net, &vla.tok, steps, &mut alone).unwrap() {
            b.insert(k, r.unwrap());
        }
        stepped_twins += found(&shared);
        assert_eq!(shared.len(), alone.len());
        for ((i, x), (j, y)) in shared.iter().zip(&alone) {
            assert_eq!(i, j);
            assert!(x.kv.same_positions(&y.kv), "row {i}: caches differ");
            assert_eq!(x.hidden, y.hidden, "row {i}: states differ");
        }
    }
    // The seed-3 twins (one pair per prefill) stay twins for as long as they decode.
    let lived = a[&1].thought.len() + a[&1].codes.len();
    assert!(
        lived > 0 && stepped_twins >= 2 * lived,
        "{stepped_twins} twin steps of {lived}"
    );
    for k in 0..2 * opts.len() {
        assert_eq!(a[&k].thought, b[&k].thought, "row {k}: thought");
        assert_eq!(a[&k].codes, b[&k].codes, "row {k}: codes");
        assert_eq!(a[&k].error, b[&k].error, "row {k}: error");
    }
    assert_eq!(
        (&a[&1].thought, &a[&1].codes),
        (&a[&2].thought, &a[&2].codes)
    );
}
