//! Tests of the row step on slices (`row_step.rs`) against the candle row path.

use crate::model::net::{MicroVlaNet, ModelConfig, RowKv};
use crate::model::ops::tests::bits;
use crate::model::params::Params;
use crate::train::config::TrainConfig;
use candle_core::{Device, Tensor};

/// The rows of `all` whose index is in `live`, in order.
fn live_rows<'a>(all: &'a mut [RowKv], live: &[usize]) -> Vec<&'a mut RowKv> {
    all.iter_mut()
        .enumerate()
        .filter(|(i, _)| live.contains(i))
        .map(|(_, r)| r)
        .collect()
}

/// The step on slices and the candle path give every row the same hidden state and
/// logits, bit for bit, over several steps of rows of different lengths, at the
/// presets' shapes and with either GELU. On this project's CPUs the products agree, so
/// the slice step is on (if a CPU's gemm summed in another order, `row_weights` would be
/// `None` there and decoding would keep the candle path: correct, only slower).
#[test]
fn the_step_on_slices_gives_the_candle_path_bit_for_bit() {
    let wide = ModelConfig {
        d_model: 128,
        n_layers: 4,
        ..TrainConfig::preset("full").unwrap().model
    };
    let exact_gelu = ModelConfig {
        fast_gelu: false,
        ..TrainConfig::tiny().model
    };
    let cfgs = [
        TrainConfig::preset("full").unwrap().model,
        TrainConfig::tiny().model,
        wide,
        exact_gelu,
    ];
    for cfg in cfgs {
        let params = Params::init(&cfg.param_specs(), 11, &Device::Cpu).unwrap();
        let net = MicroVlaNet::new(&cfg, &params).unwrap();
        assert!(
            net.row_weights().unwrap().is_some(),
            "{cfg:?}: products differ"
        );
        let b = 5;
        let mut fast: Vec<RowKv> = (0..b).map(|_| RowKv::default()).collect();
        let mut slow = fast.clone();
        for step in 0..7u32 {
            // Row i joins at step i % 3, so the rows' lengths differ.
            let live: Vec<usize> = (0..b).filter(|&i| step >= (i as u32 % 3)).collect();
            let tokens: Vec<u32> = live
                .iter()
                .map(|&i| (i as u32 * 31 + step * 7) % 60)
                .collect();
            let pos: Vec<u32> = live.iter().map(|&i| fast[i].len() as u32).collect();
            let mut f = live_rows(&mut fast, &live);
            let h_fast = net.step_rows(&tokens, &pos, &mut f).unwrap();
            let mut s = live_rows(&mut slow, &live);
            let x = net
                .embed_tokens(&Tensor::new(tokens.as_slice(), &Device::Cpu).unwrap())
                .unwrap();
            let h_slow = net.step_rows_candle(&x, &pos, &mut s).unwrap();
            assert_eq!(bits(&h_fast), bits(&h_slow), "{cfg:?} step {step}: states");
            let l_fast = net.row_logits(&h_fast).unwrap();
            let l_slow = net.row_logits_candle(&h_slow).unwrap();
            assert_eq!(bits(&l_fast), bits(&l_slow), "{cfg:?} step {step}: logits");
        }
    }
}

/// Several positions per row in one `extend_rows` give the bits of that many single
/// steps (on slices and through candle), and continue the rows as they would.
#[test]
fn extending_by_several_positions_equals_single_steps() {
    let cfg = TrainConfig::preset("full").unwrap().model;
    let params = Params::init(&cfg.param_specs(), 5, &Device::Cpu).unwrap();
    let net = MicroVlaNet::new(&cfg, &params).unwrap();
    let (b, t, d) = (3, 4, cfg.d_model);
    let prompt: Vec<u32> = (0..b as u32).map(|i| 3 + i).collect();
    let mut one: Vec<RowKv> = (0..b).map(|_| RowKv::default()).collect();
    let mut refs: Vec<&mut RowKv> = one.iter_mut().collect();
    net.step_rows(&prompt, &[0, 0, 0], &mut refs).unwrap();
    let (mut many, mut candle) = (one.clone(), one.clone());
    let x = Tensor::randn(0f32, 1.0, (b, t, d), &Device::Cpu).unwrap();
    let pos: Vec<u32> = (0..b * t).map(|i| 1 + (i % t) as u32).collect();
    let pos_t = Tensor::from_vec(pos.clone(), (b, t), &Device::Cpu).unwrap();
    let mut refs: Vec<&mut RowKv> = many.iter_mut().collect();
    let all = net.extend_rows(&x, &pos_t, &mut refs).unwrap();
    for j in 0..t {
        let xj = x
            .narrow(1, j, 1)
            .unwrap()
            .squeeze(1)
            .unwrap()
            .contiguous()
            .unwrap();
        let pj: Vec<u32> = (0..b).map(|i| pos[i * t + j]).collect();
        let mut r1: Vec<&mut RowKv> = one.iter_mut().collect();
        let mut r2: Vec<&mut RowKv> = candle.iter_mut().collect();
        let fast = net
            .extend_rows(
                &xj.unsqueeze(1).unwrap(),
                &Tensor::from_vec(pj.clone(), (b, 1), &Device::Cpu).unwrap(),
                &mut r1,
            )
            .unwrap();
        let slow = net.step_rows_candle(&xj, &pj, &mut r2).unwrap();
        let want = bits(&all.narrow(1, j, 1).unwrap().squeeze(1).unwrap());
        assert_eq!(
            bits(&fast.squeeze(1).unwrap()),
            want,
            "position {j}: one at a time"
        );
        assert_eq!(bits(&slow), want, "position {j}: candle");
    }
    assert!(many
        .iter()
        .zip(&one)
        .all(|(a, b)| a.len() == b.len() && a.len() == 1 + t));
    let mut r: Vec<&mut RowKv> = many.iter_mut().collect();
    let err = net
        .extend_rows(&x, &pos_t.narrow(0, 0, 2).unwrap(), &mut r)
        .unwrap_err();
    assert!(err.to_string().contains("positions"), "{err}");
}

/// A token outside the vocabulary is an error of the step, not a panic.
#[test]
fn a_token_outside_the_vocabulary_is_an_error() {
    let cfg = TrainConfig::tiny().model;
    let params = Params::init(&cfg.param_specs(), 1, &Device::Cpu).unwrap();
    let net = MicroVlaNet::new(&cfg, &params).unwrap();
    let mut kv = RowKv::default();
    let err = net
        .step_rows(&[cfg.vocab_size as u32], &[0], &mut [&mut kv])
        .unwrap_err();
    assert!(err.to_string().contains("vocabulary"), "{err}");
}
