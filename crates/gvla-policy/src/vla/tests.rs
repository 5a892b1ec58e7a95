//! Tests of the micro VLA: gradients reach every parameter, the KV-cache paths equal a
//! full forward, the shared-prefix slow decode equals a direct slow call, and training
//! learns, is seeded, saves/loads and resumes exactly.

use crate::api::{DecodeOptions, Mode, Policy, PolicyError};
use crate::model::net::{weighted_nll_sum, MicroVlaNet};
use crate::model::params::Params;
use crate::testutil::synthetic;
use crate::tokens::codebook::Codebook;
use crate::tokens::cot::label_cot;
use crate::tokens::tokenizer::{Tokenizer, FAST};
use crate::train::config::TrainConfig;
use crate::train::examples::{
    decision_context, fast_example, make_batch, prepare_decisions, slow_example,
};
use crate::train_base;
use crate::vla::decode::RowOut;
use crate::vla::micro_vla::{MicroVla, PolicyMeta};

use candle_core::{DType, Device, Tensor};
use gvla_core::{Context, Horizons};

pub(super) fn tiny_vla(seed: u64) -> (MicroVla, Vec<gvla_data::Decision>, Params) {
    let data = synthetic(24, 3, 16);
    let cfg0 = TrainConfig::tiny();
    let book = Codebook::fit(
        0.05,
        data.iter()
            .map(|d| (d.history.as_slice(), d.future.as_slice())),
    );
    let texts: Vec<String> = data.iter().map(label_cot).collect();
    let tok = Tokenizer::fit(book.len() as u32, texts.iter().map(String::as_str));
    let mut cfg = cfg0.model.clone();
    cfg.vocab_size = tok.vocab_size();
    let params = Params::init(&cfg.param_specs(), seed, &Device::Cpu).unwrap();
    let meta = PolicyMeta {
        trained_slow: true,
        ..PolicyMeta::default()
    };
    let vla = MicroVla::from_parts(cfg, &params, tok, book, meta).unwrap();
    (vla, data, params)
}

fn ctxs(data: &[gvla_data::Decision]) -> Vec<Context> {
    data.iter()
        .map(|d| decision_context(d, &Horizons::default()).unwrap())
        .collect()
}

#[test]
fn every_parameter_gets_a_gradient() {
    let (vla, data, params) = tiny_vla(1);
    let cfg = vla.config().clone();
    let items = prepare_decisions(&data[..4], &cfg, &Horizons::default()).unwrap();
    let exs = [
        fast_example(0, &data[0], vla.tokenizer(), vla.codebook()),
        slow_example(
            1,
            &data[1],
            &vla.tokenizer().encode_text(&label_cot(&data[1])),
            vla.tokenizer(),
            vla.codebook(),
            1.0,
        ),
    ];
    let refs: Vec<_> = exs.iter().collect();
    let b = make_batch(&refs, &items, &cfg, vla.tokenizer()).unwrap();
    let net = MicroVlaNet::new(&cfg, &params).unwrap();
    let logits = net
        .token_logits(&b.patches, &b.history, &b.tokens, &b.positions)
        .unwrap();
    let loss = weighted_nll_sum(&logits, &b.targets, &b.weights).unwrap();
    let grads = loss.backward().unwrap();
    for (name, var) in params.vars() {
        let g = grads
            .get(var.as_tensor())
            .unwrap_or_else(|| panic!("no gradient for {name}"));
        let norm = g
            .sqr()
            .unwrap()
            .sum_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        assert!(norm > 0.0, "zero gradient for {name}");
    }
}

#[test]
fn scoring_embedding_equals_full_forward_last_input_state() {
    let (vla, data, _) = tiny_vla(2);
    let contexts = ctxs(&data[..5]);
    let batch = vla
        .plan_many(&contexts, Mode::Fast, &DecodeOptions::default(), 4)
        .unwrap();
    for (ctx, got) in contexts.iter().zip(&batch) {
        let got = got.as_ref().unwrap();
        let item = vla.prepare(ctx);
        let (p, h) = crate::inputs::batch_tensors(&[&item], vla.config(), &Device::Cpu).unwrap();
        let instr = Tensor::from_vec(vec![FAST], (1, 1), &Device::Cpu)
            .unwrap()
            .to_dtype(DType::U32)
            .unwrap();
        let pos = positions_of(&[FAST], &vla);
        let hid = vla.net().hidden(&p, &h, &instr, &pos).unwrap();
        let t = hid.dim(1).unwrap();
        let want: Vec<f32> = hid
            .narrow(1, t - 1, 1)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        assert_eq!(want.len(), got.plan.embedding.len());
        for (a, b) in want.iter().zip(&got.plan.embedding) {
            assert!((a - b).abs() < 1e-5, "{a} vs {b}");
        }
        // The single-call path and the Prefilled path give the same embedding.
        let pre = vla.prefill(ctx).unwrap();
        for (a, b) in want.iter().zip(pre.embedding()) {
            assert!((a - b).abs() < 1e-5);
        }
    }
}

#[test]
fn cached_decoding_matches_a_full_forward_over_the_generated_sequence() {
    let (vla, data, _) = tiny_vla(3);
    let ctx = &ctxs(&data[..1])[0];
    let plan = vla
        .plan(ctx, Mode::Fast, &DecodeOptions::default())
        .unwrap();
    assert_eq!(plan.waypoints.len(), 24);
    // Re-encode the generated waypoints' codes by greedy re-run through a full forward.
    let item = vla.prepare(ctx);
    let (p, h) = crate::inputs::batch_tensors(&[&item], vla.config(), &Device::Cpu).unwrap();
    let tok = vla.tokenizer();
    let mut seq = vec![FAST];
    for _ in 0..24 {
        let t = Tensor::from_vec(seq.clone(), (1, seq.len()), &Device::Cpu)
            .unwrap()
            .to_dtype(DType::U32)
            .unwrap();
        let pos = positions_of(&seq, &vla);
        let logits = vla.net().forward(&p, &h, &t, &pos).unwrap().logits;
        let n = logits.dim(1).unwrap();
        let row: Vec<f32> = logits
            .narrow(1, n - 1, 1)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        let best = tok
            .action_range()
            .max_by(|&a, &b| row[a as usize].total_cmp(&row[b as usize]))
            .unwrap();
        seq.push(best);
    }
    let codes: Vec<u32> = seq[1..].iter().map(|&t| tok.code_of(t).unwrap()).collect();
    let want = vla.codebook().decode(ctx.history(), &codes).unwrap();
    assert_eq!(want, plan.waypoints);
}

#[test]
fn shared_prefix_slow_decode_equals_a_direct_slow_call() {
    let (vla, data, _) = tiny_vla(4);
    let opts = DecodeOptions {
        max_reasoning_tokens: 12,
        ..DecodeOptions::default()
    };
    for ctx in ctxs(&data[..3]) {
        let direct = vla.plan(&ctx, Mode::Slow, &opts);
        let mut pre = vla.prefill(&ctx).unwrap();
        let fast = pre.decode_fast(&opts).unwrap();
        let via = pre.decode_slow(&opts);
        // Fast again after slow still works from the same cache.
        let fast2 = pre.decode_fast(&opts).unwrap();
        assert_eq!(fast.waypoints, fast2.waypoints);
        match (direct, via) {
            (Ok(a), Ok(b)) => {
                assert_eq!(a.waypoints, b.waypoints);
                assert_eq!(a.reasoning, b.reasoning);
            }
            (
                Err(PolicyError::Unparseable { text: a, .. }),
                Err(PolicyError::Unparseable { text: b, .. }),
            ) => {
                assert_eq!(a, b)
            }
            (a, b) => panic!("paths disagree: {a:?} vs {b:?}"),
        }
    }
}

#[test]
fn broken_grammar_is_unparseable() {
    let (vla, data, _) = tiny_vla(5);
    let item = vla.prepare(&ctxs(&data[..1])[0]);
    let row = RowOut {
        thought: vec![],
        codes: vec![],
        error: Some("no end".into()),
    };
    let r = vla.to_plan(&row, &item, Mode::Slow, vec![], Default::default());
    assert!(matches!(r, Err(PolicyError::Unparseable { .. })));
    let short = RowOut {
        thought: vec![],
        codes: vec![0; 5],
        error: None,
    };
    let r = vla.to_plan(&short, &item, Mode::Fast, vec![], Default::default());
    assert!(matches!(r, Err(PolicyError::Unparseable { .. })));
}

#[test]
fn training_learns_is_seeded_saves_and_resumes() {
    let train = synthetic(480, 11, 16);
    let val = synthetic(40, 12, 16);
    let cfg = TrainConfig {
        epochs: 8,
        batch_size: 16,
        lr: 3e-3,
        ..TrainConfig::tiny()
    };
    let dir = tempfile::tempdir().unwrap();
    let a = dir.path().join("a");
    let rep = train_base(
        &cfg,
        &gvla_core::Horizons::default(),
        &train,
        &val,
        &a,
        &gvla_core::NoProgress,
    )
    .unwrap();
    assert_eq!(rep.epochs.len(), 8);
    assert!(rep.codebook_ade < 0.05, "codebook ADE {}", rep.codebook_ade);
    assert!(
        rep.final_val_ade < 0.7 * rep.val_cv_ade,
        "{} vs cv {}",
        rep.final_val_ade,
        rep.val_cv_ade
    );
    // Load and plan: the loaded policy reproduces the training-time validation ADE.
    let vla = MicroVla::load(&a).unwrap();
    let contexts = ctxs(&val[..8]);
    let p1 = vla
        .plan_many(&contexts, Mode::Fast, &DecodeOptions::default(), 8)
        .unwrap();
    // Same seed → same weights; interrupted after 2 epochs then resumed → same weights.
    let b = dir.path().join("b");
    assert!(crate::train::base::train_base_until(
        &cfg,
        &gvla_core::Horizons::default(),
        &train,
        &val,
        &b,
        &gvla_core::NoProgress,
        Some(3)
    )
    .is_err());
    assert!(
        !b.join("model.safetensors").exists(),
        "an interrupted run must not look finished"
    );
    let rep_b = train_base(
        &cfg,
        &gvla_core::Horizons::default(),
        &train,
        &val,
        &b,
        &gvla_core::NoProgress,
    )
    .unwrap();
    assert_eq!(rep_b.resumed_from_epoch, Some(3));
    let wa = std::fs::read(a.join("model.safetensors")).unwrap();
    let wb = std::fs::read(b.join("model.safetensors")).unwrap();
    assert!(wa == wb, "resumed weights differ from an uninterrupted run");
    let vlb = MicroVla::load(&b).unwrap();
    let p2 = vlb
        .plan_many(&contexts, Mode::Fast, &DecodeOptions::default(), 3)
        .unwrap();
    for (x, y) in p1.iter().zip(&p2) {
        assert_eq!(
            x.as_ref().unwrap().plan.waypoints,
            y.as_ref().unwrap().plan.waypoints
        );
    }
}

/// Position ids `[1, T]` of a token sequence fed after the prefix.
fn positions_of(tokens: &[u32], vla: &MicroVla) -> Tensor {
    let pos = crate::model::positions::token_positions(tokens, vla.config(), vla.tokenizer());
    Tensor::from_vec(pos, (1, tokens.len()), &Device::Cpu).unwrap()
}

#[test]
fn greedy_actions_sample_the_thought_only() {
    let (vla, data, _) = tiny_vla(4);
    let sampled = |greedy_actions| DecodeOptions {
        temperature: 1.5,
        seed: 3,
        greedy_actions,
        max_reasoning_tokens: 12,
        ..DecodeOptions::default()
    };
    let cs = ctxs(&data[..4]);
    let mut plans_differ = false;
    for ctx in &cs {
        // Fast mode has no thought: with greedy actions a sampled call is the greedy call.
        let greedy = vla
            .plan(ctx, Mode::Fast, &DecodeOptions::default())
            .unwrap();
        let g = vla.plan(ctx, Mode::Fast, &sampled(true)).unwrap();
        assert_eq!(greedy.waypoints, g.waypoints);
        let s = vla.plan(ctx, Mode::Fast, &sampled(false)).unwrap();
        plans_differ |= s.waypoints != greedy.waypoints;
    }
    // At temperature 1.5 sampling moves some plan (else the check above proves nothing).
    assert!(plans_differ);
}
