//! A loopback engine on 127.0.0.1 for the tests: the OpenAI chat-completions, SGLang
//! `/generate` (with `meta_info.hidden_states`) and vLLM `/pooling` request and answer
//! shapes and their error bodies, with injectable faults. It drives like a
//! constant-velocity policy: the plan extrapolates the last step of the prompt's history.

#![allow(dead_code)]

use axum::extract::State;
use axum::http::{header, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::routing::post;
use axum::{Json, Router};
use base64::Engine as _;
use gvla_core::{Horizons, Waypoint};
use gvla_policy::{DrivingText, Mode};
use serde_json::{json, Value};
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering::SeqCst};
use std::sync::{Arc, Mutex};
use std::time::Duration;

pub const DIM: usize = 6;
pub const COT: &str =
    "scene: urban, 2 lanes. risk: headway 2 s. move: keep lane. plan: keep speed.";

/// How the loopback engine behaves.
#[derive(Default)]
pub struct Behaviour {
    /// Answer this many requests with 503 and an error body first.
    pub fail_first: AtomicUsize,
    /// Always answer with this status and an error body.
    pub status: Option<u16>,
    pub delay_ms: u64,
    pub malformed: bool,
    pub no_hidden: bool,
    pub bad_answer: bool,
    pub calls: Mutex<Vec<String>>,
    pub in_flight: AtomicUsize,
    pub max_in_flight: AtomicUsize,
    pub image_ok: AtomicBool,
    /// Serve one request at a time (an engine at capacity), for the throughput bench.
    pub serialize: bool,
    pub busy: tokio::sync::Mutex<()>,
}

pub fn plan() -> Vec<Waypoint> {
    (1..=24)
        .map(|k| Waypoint::new(1.5 * k as f64, 0.02 * k as f64, 0.001 * k as f64))
        .collect()
}

/// The last step of the request's history, u_{t−1|t} (the history is printed oldest
/// first, ending at the identity).
fn last_step(request: &str) -> Waypoint {
    let h = Horizons::default();
    let body = request
        .split_once("<history>")
        .and_then(|(_, rest)| rest.split_once("</history>"))
        .map_or("", |(b, _)| b);
    let past = DrivingText::new(Horizons {
        future_steps: h.past_steps(),
        ..h
    });
    past.parse(&format!("<waypoints>{body}"), Mode::Fast)
        .ok()
        .and_then(|a| {
            a.waypoints
                .get(a.waypoints.len().saturating_sub(2))
                .copied()
        })
        .unwrap_or(Waypoint::ZERO)
}

/// The engine's plan for a request: [`plan`] plus the history's last step extrapolated.
fn plan_for(request: &str) -> Vec<Waypoint> {
    let s = last_step(request);
    plan()
        .iter()
        .enumerate()
        .map(|(i, w)| {
            let k = (i + 1) as f64;
            Waypoint::new(w.dx - k * s.dx, w.dy - k * s.dy, w.dtheta - k * s.dtheta)
        })
        .collect()
}

/// The answer text an engine returns: the contract's answer without the stop sequence.
fn answer(request: &str, slow: bool, bad: bool) -> String {
    if bad {
        return "I would rather not drive.".into();
    }
    let z = slow.then_some(COT);
    let full = DrivingText::default().format_answer(&plan_for(request), z);
    full.trim_end_matches(gvla_policy::STOP_SEQUENCE)
        .to_string()
}

fn json_response(status: u16, v: Value) -> Response {
    let code = StatusCode::from_u16(status).unwrap_or(StatusCode::INTERNAL_SERVER_ERROR);
    (
        code,
        [(header::CONTENT_TYPE, "application/json")],
        v.to_string(),
    )
        .into_response()
}

/// vLLM/OpenAI error body.
fn error_body(status: u16) -> Value {
    json!({"error": {"message": format!("engine says {status}"), "type": "BadRequestError", "param": null, "code": status}})
}

/// Shared behaviour of every route: counts, in-flight, delay, injected errors.
async fn gate(e: &Behaviour, path: &str) -> Option<Response> {
    e.calls.lock().unwrap().push(path.to_string());
    let now = e.in_flight.fetch_add(1, SeqCst) + 1;
    e.max_in_flight.fetch_max(now, SeqCst);
    {
        let _busy = if e.serialize {
            Some(e.busy.lock().await)
        } else {
            None
        };
        tokio::time::sleep(Duration::from_millis(e.delay_ms.max(20))).await;
    }
    e.in_flight.fetch_sub(1, SeqCst);
    if let Some(s) = e.status {
        return Some(json_response(s, error_body(s)));
    }
    if e.fail_first
        .fetch_update(SeqCst, SeqCst, |n| n.checked_sub(1))
        .is_ok()
    {
        // SGLang's and older vLLM's error shape.
        return Some(json_response(
            503,
            json!({"object": "error", "message": "server overloaded", "code": 503}),
        ));
    }
    if e.malformed {
        return Some((StatusCode::OK, "<html>proxy error</html>").into_response());
    }
    None
}

/// Checks the image is a base64 PNG data URL of the context's size.
fn check_image(e: &Behaviour, url: Option<&str>) {
    let ok = url
        .and_then(|u| u.strip_prefix("data:image/png;base64,"))
        .and_then(|b| base64::engine::general_purpose::STANDARD.decode(b).ok())
        .and_then(|png| image::load_from_memory(&png).ok())
        .is_some_and(|img| img.width() == 16 && img.height() == 8);
    e.image_ok.store(ok, SeqCst);
}

fn is_slow(v: &Value) -> bool {
    v.to_string().contains("between <think>")
}

async fn chat(State(e): State<Arc<Behaviour>>, Json(v): Json<Value>) -> Response {
    if let Some(r) = gate(&e, "chat").await {
        return r;
    }
    check_image(
        &e,
        v.pointer("/messages/1/content/0/image_url/url")
            .and_then(Value::as_str),
    );
    assert_eq!(v["stop"][0], "</waypoints>");
    assert_eq!(v["model"], "qwen3-vl-4b-driving");
    json_response(
        200,
        json!({
            "id": "chatcmpl-1", "object": "chat.completion", "created": 0, "model": "qwen3-vl-4b-driving",
            "choices": [{"index": 0, "message": {"role": "assistant", "content": answer(&v.to_string(), is_slow(&v), e.bad_answer)}, "finish_reason": "stop"}],
            "usage": {"prompt_tokens": 812, "completion_tokens": 410, "total_tokens": 1222}
        }),
    )
}

/// Prompt rows: row i is [i; DIM] but the last one, h_last, which is
/// [n − 1 − dx of the history's last step; DIM], so it differs between decisions.
fn prompt_rows(n: usize, request: &str) -> Vec<Vec<f32>> {
    let mut rows: Vec<Vec<f32>> = (0..n).map(|i| vec![i as f32; DIM]).collect();
    if let Some(last) = rows.last_mut() {
        let v = (n - 1) as f32 - last_step(request).dx as f32;
        last.iter_mut().for_each(|x| *x = v);
    }
    rows
}

async fn generate(State(e): State<Arc<Behaviour>>, Json(v): Json<Value>) -> Response {
    if let Some(r) = gate(&e, "generate").await {
        return r;
    }
    check_image(&e, v["image_data"].as_str());
    let text = v["text"].as_str().unwrap_or_default();
    assert!(
        text.contains("<|vision_start|><|image_pad|><|vision_end|>")
            && text.ends_with("<|im_start|>assistant\n")
    );
    let mut meta = json!({"id": "g1", "prompt_tokens": 5, "completion_tokens": 300, "finish_reason": {"type": "stop", "matched": "</waypoints>"}});
    if v["return_hidden_states"] == true && !e.no_hidden {
        meta["hidden_states"] = json!([prompt_rows(5, text), vec![9.0f32; DIM], vec![9.5f32; DIM]]);
    }
    json_response(
        200,
        json!({"text": answer(text, text.contains("between <think>"), e.bad_answer), "meta_info": meta}),
    )
}

async fn pooling(State(e): State<Arc<Behaviour>>, Json(v): Json<Value>) -> Response {
    if let Some(r) = gate(&e, "pooling").await {
        return r;
    }
    check_image(
        &e,
        v.pointer("/messages/1/content/0/image_url/url")
            .and_then(Value::as_str),
    );
    assert_eq!(v["add_generation_prompt"], true);
    let data = if e.no_hidden {
        json!(null)
    } else {
        json!(vec![0.25f32; DIM])
    };
    json_response(
        200,
        json!({
            "id": "pool-1", "object": "list", "created": 0, "model": "qwen3-vl-4b-driving",
            "data": [{"index": 0, "object": "pooling", "data": data}],
            "usage": {"prompt_tokens": 812, "total_tokens": 812}
        }),
    )
}

/// Starts a loopback engine (all three APIs) and returns its base URL.
pub fn serve(e: Arc<Behaviour>) -> String {
    let app = Router::new()
        .route("/v1/chat/completions", post(chat))
        .route("/generate", post(generate))
        .route("/pooling", post(pooling))
        .with_state(e);
    let (tx, rx) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        let rt = tokio::runtime::Builder::new_multi_thread()
            .worker_threads(2)
            .enable_all()
            .build()
            .unwrap();
        rt.block_on(async move {
            let l = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
            tx.send(l.local_addr().unwrap()).unwrap();
            axum::serve(l, app).await.unwrap();
        });
    });
    format!("http://{}", rx.recv().unwrap())
}
