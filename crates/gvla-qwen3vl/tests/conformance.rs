//! Conformance with Hugging Face transformers on the tiny random Qwen3-VL of
//! `scripts/qwen3vl/make_fixture.py`: pixels and grid, token ids, M-RoPE position ids, logits and
//! final hidden states (max abs error ≤ 1e-4), and a 32-token greedy continuation.
#![allow(clippy::unwrap_used)] // Test helpers: a panic is a test failure.

use candle_core::{Device, Tensor};
use gvla_qwen3vl::{preprocess, user, Qwen3Vl, Sampler};
mod common;
use common::{fixture, image, max_abs};

const TOL: f32 = 1e-4;

struct Expected {
    meta: serde_json::Value,
    tensors: std::collections::HashMap<String, Tensor>,
}

fn expected() -> Expected {
    let dir = fixture();
    let meta =
        serde_json::from_str(&std::fs::read_to_string(dir.join("expected.json")).unwrap()).unwrap();
    let tensors =
        candle_core::safetensors::load(dir.join("expected.safetensors"), &Device::Cpu).unwrap();
    Expected { meta, tensors }
}

fn ints(v: &serde_json::Value) -> Vec<i64> {
    v.as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_i64().unwrap())
        .collect()
}

fn messages(prompt: &str) -> Vec<gvla_policy::Message> {
    vec![user(true, prompt)]
}

#[test]
fn matches_transformers_on_the_tiny_checkpoint() {
    let e = expected();
    let model = Qwen3Vl::load(&fixture().join("checkpoint")).unwrap();
    let prompt = e.meta["prompt"].as_str().unwrap();
    let p = model
        .encode_chat(&messages(prompt), Some(&image("image.png")))
        .unwrap();

    // Preprocessing: grid and pixel values.
    let px = p.pixels.as_ref().unwrap();
    assert_eq!(
        px.grid_thw.map(|v| v as i64).to_vec(),
        ints(&e.meta["image_grid_thw"])
    );
    let got = Tensor::from_slice(&px.values, (px.rows(), px.patch_dim), &Device::Cpu).unwrap();
    let pix_err = max_abs(&got, &e.tensors["pixel_values"]);
    assert!(pix_err <= 1e-6, "pixel values differ by {pix_err}");

    // Token ids, position ids.
    let ids: Vec<i64> = p.ids.iter().map(|&i| i64::from(i)).collect();
    assert_eq!(ids, ints(&e.meta["input_ids"]));
    let s = model.prefill(&p).unwrap();
    let want_pos: Vec<Vec<i64>> = e.meta["position_ids"]
        .as_array()
        .unwrap()
        .iter()
        .map(ints)
        .collect();
    assert_eq!(s.positions.ids.to_vec(), want_pos);
    assert_eq!(s.positions.delta, e.meta["rope_delta"].as_i64().unwrap());

    // Hidden states and logits of every prompt position.
    let h_err = max_abs(&s.hidden, &e.tensors["hidden"]);
    let l_err = max_abs(&model.all_logits(&s).unwrap(), &e.tensors["logits"]);
    eprintln!("max abs error: pixels {pix_err:.2e}, hidden {h_err:.2e}, logits {l_err:.2e}");
    assert!(h_err <= TOL, "hidden states differ by {h_err}");
    assert!(l_err <= TOL, "logits differ by {l_err}");
    let h_last = s.h_last().unwrap();
    assert_eq!(h_last.len(), model.hidden_size());

    // Greedy continuation through the KV cache (the reference ran a full forward per token).
    let want: Vec<u32> = ints(&e.meta["greedy_tokens"])
        .iter()
        .map(|&v| v as u32)
        .collect();
    let mut s = s;
    let mut greedy = Sampler::new(0.0, 0);
    let mut got = Vec::new();
    for _ in 0..want.len() {
        let t = greedy.pick(&s.last_logits);
        got.push(t);
        model.step(&mut s, t).unwrap();
    }
    assert_eq!(got, want);
}

#[test]
fn resize_matches_the_reference_processor() {
    let e = expected();
    let model = Qwen3Vl::load(&fixture().join("checkpoint")).unwrap();
    let px = preprocess(&image("resize.png"), &model.image_cfg).unwrap();
    assert_eq!(
        px.grid_thw.map(|v| v as i64).to_vec(),
        ints(&e.meta["resize_image_grid_thw"])
    );
    let got = Tensor::from_slice(&px.values, (px.rows(), px.patch_dim), &Device::Cpu).unwrap();
    let err = max_abs(&got, &e.tensors["resize_pixel_values"]);
    assert!(err <= 1e-6, "resized pixel values differ by {err}");
}

#[test]
fn seeded_sampling_is_reproducible_and_differs_from_greedy_somewhere() {
    let model = Qwen3Vl::load(&fixture().join("checkpoint")).unwrap();
    let p = model
        .encode_chat(&messages("Plan."), Some(&image("image.png")))
        .unwrap();
    let run = |temp: f64, seed: u64| {
        let mut s = model.prefill(&p).unwrap();
        let mut sampler = Sampler::new(temp, seed);
        model
            .generate(&mut s, 12, &mut sampler, &mut |_| false)
            .unwrap()
    };
    assert_eq!(run(1.5, 3), run(1.5, 3));
    let greedy = run(0.0, 0);
    assert!((0..8).any(|seed| run(1.5, seed) != greedy));
}
