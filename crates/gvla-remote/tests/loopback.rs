//! Each remote client against a loopback engine (`engine/`) that implements the
//! engine's documented request and answer shapes (OpenAI chat completions, SGLang
//! `/generate` with `meta_info.hidden_states`, vLLM `/pooling`) and their error bodies:
//! success, timeout, retry then success, retries exhausted, no retry on a 4xx, missing
//! hidden state, malformed body, unparseable answer, bounded concurrency, deadline.

#![allow(clippy::unwrap_used, clippy::expect_used)] // Test code: a panic is a failure.

mod engine;

use engine::{plan, serve, Behaviour, COT, DIM};
use gvla_core::{Context, Horizons, Waypoint};
use gvla_policy::{DecodeOptions, Mode, Policy, PolicyError};
use gvla_remote::{remote_error, Engine, RemoteConfig, RemoteError, RemotePolicy, RemoteSpec};
use std::sync::atomic::{AtomicUsize, Ordering::SeqCst};
use std::sync::Arc;
use std::time::Instant;

fn config() -> RemoteConfig {
    RemoteConfig {
        model: "qwen3-vl-4b-driving".into(),
        timeout_ms: 5_000,
        retries: 3,
        backoff_ms: 1,
        backoff_max_ms: 4,
        ..RemoteConfig::default()
    }
}

fn client(engine: Engine, e: Behaviour, cfg: RemoteConfig) -> (RemotePolicy, Arc<Behaviour>) {
    let e = Arc::new(e);
    let url = serve(e.clone());
    let spec = RemoteSpec {
        engine,
        url,
        config: cfg,
    };
    (RemotePolicy::new(spec, &Horizons::default()).unwrap(), e)
}

fn ctx() -> Context {
    let h = Horizons::default();
    Context::new(
        image::RgbImage::new(16, 8),
        vec![Waypoint::ZERO; h.past_steps()],
        &h,
    )
    .unwrap()
}

fn calls(e: &Behaviour) -> Vec<String> {
    e.calls.lock().unwrap().clone()
}

fn remote(r: Result<impl std::fmt::Debug, PolicyError>) -> RemoteError {
    match r {
        Err(PolicyError::Remote(source)) => *source.downcast::<RemoteError>().unwrap(),
        other => panic!("expected a remote error, got {other:?}"),
    }
}

fn assert_plan(p: &gvla_policy::PlanOutput) {
    assert_eq!(p.waypoints.len(), 24);
    for (got, want) in p.waypoints.iter().zip(plan()) {
        assert!((got.dx - want.dx).abs() < 0.006 && (got.dy - want.dy).abs() < 0.006);
    }
}

#[test]
fn openai_client_plans_both_modes_from_the_text_contract() {
    let (p, e) = client(Engine::Openai, Behaviour::default(), config());
    let o = DecodeOptions::default();
    let fast = p.plan(&ctx(), Mode::Fast, &o).unwrap();
    assert_plan(&fast);
    assert!(fast.reasoning.is_none() && fast.embedding.is_empty());
    assert_eq!((fast.tokens.prompt, fast.tokens.action), (812, 410));
    assert!(
        e.image_ok.load(SeqCst),
        "the image is not a PNG data URL of the context"
    );
    let slow = p.plan(&ctx(), Mode::Slow, &o).unwrap();
    assert_plan(&slow);
    assert_eq!(slow.reasoning.as_deref(), Some(COT));
    assert!(slow.tokens.reasoning > 0 && slow.tokens.reasoning < 410);
    assert_eq!(calls(&e), ["chat", "chat"]);
}

#[test]
fn sglang_client_takes_waypoints_and_h_last_from_one_call() {
    let (p, e) = client(Engine::Sglang, Behaviour::default(), config());
    assert_eq!(p.info().embedding_dim, 0);
    let fast = p
        .plan(&ctx(), Mode::Fast, &DecodeOptions::default())
        .unwrap();
    assert_plan(&fast);
    // The last prompt row, not a generated token's.
    assert_eq!(fast.embedding, vec![4.0f32; DIM]);
    assert_eq!(p.info().embedding_dim, DIM);
    assert_eq!(calls(&e), ["generate"]);
    assert!(e.image_ok.load(SeqCst));
    let mut pre = p.prefill(&ctx()).unwrap();
    assert_eq!(pre.embedding(), &[4.0f32; DIM]);
    assert_plan(&pre.decode_fast(&DecodeOptions::default()).unwrap());
    assert_eq!(
        pre.decode_slow(&DecodeOptions::default())
            .unwrap()
            .reasoning
            .as_deref(),
        Some(COT)
    );
    assert_eq!(calls(&e).len(), 3);
}

#[test]
fn vllm_client_pools_h_last_then_generates_two_calls_both_timed() {
    let (p, e) = client(Engine::Vllm, Behaviour::default(), config());
    let fast = p
        .plan(&ctx(), Mode::Fast, &DecodeOptions::default())
        .unwrap();
    assert_plan(&fast);
    assert_eq!(fast.embedding, vec![0.25f32; DIM]);
    assert_eq!(calls(&e), ["pooling", "chat"]);
    let t = fast.timings;
    assert!(t.prefill_ms > 0.0 && t.decode_ms > 0.0);
    assert_eq!(t.total_ms, t.prefill_ms + t.decode_ms);
    // Prefill is the pooling call alone; the answer comes on decode.
    let mut pre = p.prefill(&ctx()).unwrap();
    assert_eq!(calls(&e).len(), 3);
    assert_eq!(pre.embedding(), &[0.25f32; DIM]);
    assert_plan(&pre.decode_fast(&DecodeOptions::default()).unwrap());
    assert_eq!(calls(&e)[3], "chat");
}

#[test]
fn overloaded_engine_is_retried_until_it_answers() {
    let e = Behaviour {
        fail_first: AtomicUsize::new(2),
        ..Behaviour::default()
    };
    let (p, e) = client(Engine::Sglang, e, config());
    assert_plan(
        &p.plan(&ctx(), Mode::Fast, &DecodeOptions::default())
            .unwrap(),
    );
    assert_eq!(calls(&e).len(), 3);
}

#[test]
fn exhausted_retries_and_client_errors_report_the_error_body() {
    let e = Behaviour {
        status: Some(503),
        ..Behaviour::default()
    };
    let (p, e) = client(
        Engine::Openai,
        e,
        RemoteConfig {
            retries: 2,
            ..config()
        },
    );
    match remote(p.plan(&ctx(), Mode::Fast, &DecodeOptions::default())) {
        RemoteError::Http {
            status, message, ..
        } => {
            assert_eq!(status, 503);
            assert!(
                message.contains("engine says 503") && message.contains("3 attempts"),
                "{message}"
            );
        }
        other => panic!("{other:?}"),
    }
    assert_eq!(calls(&e).len(), 3);
    // A 4xx is not retried.
    let (p, e) = client(
        Engine::Vllm,
        Behaviour {
            status: Some(400),
            ..Behaviour::default()
        },
        config(),
    );
    let err = remote(p.plan(&ctx(), Mode::Fast, &DecodeOptions::default()));
    assert!(
        matches!(&err, RemoteError::Http { status: 400, message, .. } if message == "engine says 400"),
        "{err}"
    );
    assert_eq!(calls(&e).len(), 1);
}

#[test]
fn a_slow_engine_times_out_after_every_attempt() {
    let e = Behaviour {
        delay_ms: 3_000,
        ..Behaviour::default()
    };
    let cfg = RemoteConfig {
        timeout_ms: 100,
        retries: 1,
        ..config()
    };
    let (p, e) = client(Engine::Sglang, e, cfg);
    match remote(p.plan(&ctx(), Mode::Fast, &DecodeOptions::default())) {
        RemoteError::Timeout {
            attempts,
            timeout_ms,
            ..
        } => assert_eq!((attempts, timeout_ms), (2, 100)),
        other => panic!("{other:?}"),
    }
    assert_eq!(calls(&e).len(), 2);
}

#[test]
fn a_missing_hidden_state_names_the_launch_flag() {
    for engine in [Engine::Sglang, Engine::Vllm] {
        let (p, _) = client(
            engine,
            Behaviour {
                no_hidden: true,
                ..Behaviour::default()
            },
            config(),
        );
        match remote(p.plan(&ctx(), Mode::Fast, &DecodeOptions::default())) {
            RemoteError::MissingHiddenState { hint, .. } => {
                let flag = if engine == Engine::Sglang {
                    "--enable-return-hidden-states"
                } else {
                    "LAST"
                };
                assert!(hint.contains(flag), "{hint}");
            }
            other => panic!("{other:?}"),
        }
    }
}

#[test]
fn malformed_bodies_and_unparseable_answers_are_typed_errors_not_retried() {
    for engine in [Engine::Openai, Engine::Sglang, Engine::Vllm] {
        let (p, e) = client(
            engine,
            Behaviour {
                malformed: true,
                ..Behaviour::default()
            },
            config(),
        );
        let err = remote(p.plan(&ctx(), Mode::Fast, &DecodeOptions::default()));
        assert!(
            matches!(&err, RemoteError::Malformed { reason, .. } if reason.contains("proxy error")),
            "{err}"
        );
        assert_eq!(calls(&e).len(), 1);
        let (p, _) = client(
            engine,
            Behaviour {
                bad_answer: true,
                ..Behaviour::default()
            },
            config(),
        );
        match p.plan(&ctx(), Mode::Slow, &DecodeOptions::default()) {
            Err(PolicyError::Unparseable { text, .. }) => {
                assert_eq!(text, "I would rather not drive.")
            }
            other => panic!("{other:?}"),
        }
    }
}

#[test]
fn batches_run_in_parallel_within_the_concurrency_cap() {
    let e = Behaviour {
        delay_ms: 40,
        ..Behaviour::default()
    };
    let (p, e) = client(
        Engine::Openai,
        e,
        RemoteConfig {
            max_concurrency: 3,
            ..config()
        },
    );
    let ctxs = vec![ctx(); 7];
    let out = p
        .plan_batch(&ctxs, Mode::Fast, &DecodeOptions::default())
        .unwrap();
    assert_eq!(out.len(), 7);
    assert!(out.iter().all(|r| r.is_ok()));
    let peak = e.max_in_flight.load(SeqCst);
    assert!((1..=3).contains(&peak), "{peak} requests in flight");
}

#[test]
fn a_passed_deadline_sends_nothing_and_specs_are_checked() {
    let (p, e) = client(Engine::Openai, Behaviour::default(), config());
    let o = DecodeOptions {
        deadline: Some(Instant::now()),
        ..DecodeOptions::default()
    };
    assert!(matches!(
        p.plan(&ctx(), Mode::Fast, &o),
        Err(PolicyError::DeadlineExceeded { .. })
    ));
    assert!(calls(&e).is_empty());
    let h = Horizons::default();
    assert!(gvla_remote::load_policy("cv", &h).is_ok());
    let e = gvla_remote::load_policy("vllm:https://gpu:8000", &h)
        .err()
        .unwrap();
    assert!(
        matches!(remote_error(&e), Some(RemoteError::Spec { .. })),
        "{e}"
    );
    let dir = std::env::temp_dir().join(format!("gvla-remote-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let cfg = dir.join("remote.json");
    std::fs::write(&cfg, r#"{"model": "m", "temprature": 0.5}"#).unwrap();
    let e = gvla_remote::load_policy(&format!("sglang:http://127.0.0.1:9#{}", cfg.display()), &h)
        .err()
        .unwrap();
    assert!(
        e.to_string().contains("temprature") && e.to_string().contains("remote.json"),
        "{e}"
    );
    std::fs::write(&cfg, r#"{"model": "m", "embedding_dim": 2560}"#).unwrap();
    let p = gvla_remote::load_policy(&format!("sglang:http://127.0.0.1:9/#{}", cfg.display()), &h)
        .unwrap();
    assert_eq!(
        (p.info().name.as_str(), p.info().embedding_dim),
        ("sglang:http://127.0.0.1:9", 2560)
    );
    std::fs::remove_dir_all(&dir).unwrap();
}
