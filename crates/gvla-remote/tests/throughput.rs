//! Sharded scoring throughput against loopback engines (`--ignored`, prints; no timed
//! assertion): n workers, each scoring part k/n against its own engine, against one
//! worker scoring everything against one engine. Each engine serves one request at a
//! time with a fixed service time (an engine at capacity), so the ratio shows whether the
//! client side (PNG and JSON encoding, parsing, scoring) keeps up with n engines.
//! `cargo test -p gvla-remote --release --test throughput -- --ignored --nocapture`

#![allow(clippy::unwrap_used, clippy::expect_used)] // Test code: a panic is a failure.

mod engine;

use engine::{serve, Behaviour, DIM};
use gvla_core::{Horizons, NoProgress};
use gvla_data::{synthetic_decisions, ScenePart};
use gvla_policy::{score_decisions, score_part, ScoreMode, ScoreOptions};
use gvla_remote::{Engine, RemoteConfig, RemotePolicy, RemoteSpec};
use std::sync::Arc;
use std::time::Instant;

const SERVICE_MS: u64 = 20;

fn engine() -> RemotePolicy {
    let e = Arc::new(Behaviour {
        serialize: true,
        delay_ms: SERVICE_MS,
        ..Behaviour::default()
    });
    let config = RemoteConfig {
        embedding_dim: DIM,
        max_concurrency: 2,
        ..RemoteConfig::default()
    };
    let spec = RemoteSpec {
        engine: Engine::Sglang,
        url: serve(e),
        config,
    };
    RemotePolicy::new(spec, &Horizons::default()).unwrap()
}

#[test]
#[ignore = "a benchmark: prints throughput, run on demand"]
fn sharded_scoring_throughput_n_workers_vs_one() {
    let data = synthetic_decisions(240, 1, 16).unwrap();
    let h = Horizons::default();
    let o = ScoreOptions {
        mode: ScoreMode::Fast,
        batch: 8,
        shard_size: 1_000,
        calibration_calls: 2,
        ..ScoreOptions::default()
    };
    let one = engine();
    let t = Instant::now();
    score_decisions(&one, None, &data, &h, &o, None, &NoProgress).unwrap();
    let single = data.len() as f64 / t.elapsed().as_secs_f64();
    println!(
        "1 worker: {single:.1} decisions/s ({} decisions, {SERVICE_MS} ms per request)",
        data.len()
    );
    for n in [2usize, 4] {
        let engines: Vec<_> = (0..n).map(|_| engine()).collect();
        let tmp = std::env::temp_dir().join(format!("gvla-remote-tp-{}-{n}", std::process::id()));
        std::fs::create_dir_all(&tmp).unwrap();
        let t = Instant::now();
        std::thread::scope(|s| {
            for (k, p) in engines.iter().enumerate() {
                let (data, h, o, tmp) = (&data, &h, &o, &tmp);
                s.spawn(move || {
                    let part = ScenePart::new(k, n).unwrap();
                    score_part(p, None, data, h, o, part, tmp, &NoProgress).unwrap();
                });
            }
        });
        let rate = data.len() as f64 / t.elapsed().as_secs_f64();
        println!(
            "{n} workers: {rate:.1} decisions/s, {:.2}x one worker",
            rate / single
        );
        std::fs::remove_dir_all(&tmp).unwrap();
    }
}
