//! The real server on loopback, driven with a real HTTP client (reqwest), over real tiny
//! models (see `gvla-testkit`). Every answer is checked against `openapi.json`.

#![allow(clippy::unwrap_used, clippy::expect_used)] // helpers outside #[test] fns

mod common;
mod schema;

use base64::Engine;
use gvla_hybrid::HybridPolicy;
use gvla_policy::{DecodeOptions, Mode, Policy};
use gvla_server::{Server, ServerConfig, ServerHandle, REQUEST_FIELDS};
use gvla_testkit::fixture;
use serde_json::{json, Value};
use std::sync::Arc;
use std::time::{Duration, Instant};

async fn start(config: ServerConfig, slow_delay: Option<Duration>) -> (ServerHandle, String) {
    let f = fixture();
    let mut b = HybridPolicy::builder(f.shared.clone(), f.governor.clone());
    if let Some(d) = slow_delay {
        b = b.inject_slow_delay(d); // test instrumentation
    }
    common::bind(b.build().unwrap(), config).await
}

fn request(i: usize, mode: &str) -> Value {
    let d = &fixture().decisions[i];
    json!({
        "image": base64::engine::general_purpose::STANDARD.encode(&d.image_png),
        "history": d.history.iter().map(|w| [w.dx, w.dy, w.dtheta]).collect::<Vec<_>>(),
        "mode": mode,
    })
}

async fn post(client: &reqwest::Client, url: &str, body: &Value) -> (u16, Value) {
    let r = client
        .post(format!("{url}/v1/plan"))
        .json(body)
        .send()
        .await
        .unwrap();
    let status = r.status().as_u16();
    (status, r.json().await.unwrap())
}

fn waypoints(v: &Value) -> Vec<[f64; 3]> {
    serde_json::from_value(v["waypoints"].clone()).unwrap()
}

/// serde_json's default float parsing is within an ulp or so, not bit-exact.
fn assert_close(a: &[[f64; 3]], b: &[[f64; 3]]) {
    assert_eq!(a.len(), b.len());
    for (x, y) in a.iter().flatten().zip(b.iter().flatten()) {
        assert!(
            (x - y).abs() <= 1e-12 * (1.0 + y.abs()),
            "served plan differs from a direct call: {x} vs {y}"
        );
    }
}

fn direct_fast(i: usize) -> Vec<[f64; 3]> {
    let f = fixture();
    let plan = f
        .shared
        .plan(&f.contexts[i], Mode::Fast, &DecodeOptions::default())
        .unwrap();
    plan.waypoints
        .iter()
        .map(|w| [w.dx, w.dy, w.dtheta])
        .collect()
}

async fn metrics(client: &reqwest::Client, url: &str) -> String {
    client
        .get(format!("{url}/metrics"))
        .send()
        .await
        .unwrap()
        .text()
        .await
        .unwrap()
}

fn metric(text: &str, sample: &str) -> f64 {
    text.lines()
        .find_map(|l| l.strip_prefix(sample).and_then(|r| r.strip_prefix(' ')))
        .unwrap_or_else(|| panic!("no sample {sample}"))
        .parse()
        .unwrap()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn fast_slow_and_auto_over_http() {
    let doc = schema::doc();
    let (handle, url) = start(ServerConfig::default(), None).await;
    let c = reqwest::Client::new();

    let (s, v) = post(&c, &url, &request(0, "fast")).await;
    assert_eq!(s, 200, "{v}");
    schema::check(&doc, "PlanResponse", &v).unwrap();
    assert_eq!(
        (v["route"].as_str(), v["mode_used"].as_str()),
        (Some("fast"), Some("fast"))
    );
    assert_close(&waypoints(&v), &direct_fast(0));
    assert!(v["timings"]["decode_slow_ms"].is_null());

    let (s, v) = post(&c, &url, &request(1, "slow")).await;
    assert_eq!(s, 200, "{v}");
    schema::check(&doc, "PlanResponse", &v).unwrap();
    assert_eq!(
        (v["route"].as_str(), v["slow_path"].as_str()),
        (Some("slow"), Some("shared_kv"))
    );
    if v["mode_used"] == "slow" {
        assert!(v["reasoning"].as_str().is_some_and(|r| !r.is_empty()));
        assert!(v["timings"]["decode_slow_ms"].as_f64().unwrap() > 0.0);
    } else {
        assert_eq!(v["fallback"]["reason"], "unparseable");
    }

    let mut slow = 0;
    for i in 0..20 {
        let (s, v) = post(&c, &url, &request(i, "auto")).await;
        assert_eq!(s, 200);
        schema::check(&doc, "PlanResponse", &v).unwrap();
        let routed_slow = v["score"].as_f64().unwrap() > v["threshold"].as_f64().unwrap();
        assert_eq!(v["route"], if routed_slow { "slow" } else { "fast" });
        slow += usize::from(routed_slow);
    }
    let m = metrics(&c, &url).await;
    assert_eq!(
        metric(
            &m,
            "gvla_requests_total{endpoint=\"plan\",mode=\"auto\",status=\"200\"}"
        ),
        20.0
    );
    assert_eq!(metric(&m, "gvla_auto_routed_slow_total"), slow as f64);
    assert!((metric(&m, "gvla_routed_fraction") - slow as f64 / 20.0).abs() < 1e-12);
    assert_eq!(
        metric(&m, "gvla_stage_latency_seconds_count{stage=\"prefill\"}"),
        22.0
    );

    let h: Value = c
        .get(format!("{url}/healthz"))
        .send()
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    schema::check(&doc, "Health", &h).unwrap();
    assert_eq!(h["router_kind"], "governor");
    assert_eq!(h["router"], h["governor"]);
    assert!(h["router"].as_str().unwrap().starts_with("governor(d="));
    handle.shutdown();
    handle.wait().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn deadline_falls_back_to_the_fast_plan() {
    let (handle, url) = start(ServerConfig::default(), Some(Duration::from_secs(2))).await;
    let c = reqwest::Client::new();
    let mut body = request(2, "slow");
    body["deadline_ms"] = json!(60);
    let t = Instant::now();
    let (s, v) = post(&c, &url, &body).await;
    assert_eq!(s, 200, "{v}");
    assert!(
        t.elapsed() < Duration::from_millis(1500),
        "not anytime: {:?}",
        t.elapsed()
    );
    schema::check(&schema::doc(), "PlanResponse", &v).unwrap();
    assert_eq!(v["fallback"]["reason"], "deadline_exceeded");
    assert_eq!(
        (v["route"].as_str(), v["mode_used"].as_str()),
        (Some("slow"), Some("fast"))
    );
    assert_close(&waypoints(&v), &direct_fast(2));

    // A tiny deadline, no instrumentation involved: expired before the slow path starts.
    body["deadline_ms"] = json!(0.001);
    let (s, v) = post(&c, &url, &body).await;
    assert_eq!(s, 200);
    assert_eq!(v["fallback"]["reason"], "deadline_exceeded");
    assert_eq!(v["deadline_missed"], true);
    let m = metrics(&c, &url).await;
    assert_eq!(
        metric(&m, "gvla_fallbacks_total{reason=\"deadline_exceeded\"}"),
        2.0
    );
    handle.shutdown();
    handle.wait().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn overload_is_answered_503() {
    let config = ServerConfig {
        max_concurrency: 1,
        max_queue: 1,
        ..ServerConfig::default()
    };
    let (handle, url) = start(config, Some(Duration::from_millis(1500))).await;
    let c = reqwest::Client::new();
    let body = request(3, "slow");
    let sends = (0..6).map(|_| {
        let (c, url, body) = (c.clone(), url.clone(), body.clone());
        tokio::spawn(async move {
            let r = c
                .post(format!("{url}/v1/plan"))
                .json(&body)
                .send()
                .await
                .unwrap();
            let retry = r
                .headers()
                .get("retry-after")
                .map(|h| h.to_str().unwrap().to_string());
            (r.status().as_u16(), retry, r.json::<Value>().await.unwrap())
        })
    });
    let mut results = Vec::new();
    for s in sends.collect::<Vec<_>>() {
        results.push(s.await.unwrap());
    }
    let ok = results.iter().filter(|r| r.0 == 200).count();
    let shed: Vec<_> = results.iter().filter(|r| r.0 == 503).collect();
    assert_eq!((ok, shed.len()), (2, 4), "{results:?}");
    let doc = schema::doc();
    for (_, retry, v) in shed {
        assert_eq!(retry.as_deref(), Some("1"));
        assert_eq!(v["error"]["code"], "overloaded");
        schema::check(&doc, "ErrorResponse", v).unwrap();
    }
    let m = metrics(&c, &url).await;
    assert_eq!(
        metric(&m, "gvla_rejections_total{reason=\"overload\"}"),
        4.0
    );
    handle.shutdown();
    handle.wait().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn malformed_inputs_get_400_naming_the_field() {
    let config = ServerConfig {
        max_body_bytes: 64 << 10,
        ..ServerConfig::default()
    };
    let (handle, url) = start(config, None).await;
    let c = reqwest::Client::new();
    let doc = schema::doc();
    let good = request(4, "fast");
    let with = |k: &str, v: Value| {
        let mut b = good.clone();
        b[k] = v;
        b
    };
    let mut bad_cell = good.clone();
    bad_cell["history"][2][1] = json!("left");
    let mut no_history = good.clone();
    no_history.as_object_mut().unwrap().remove("history");
    let text_b64 = base64::engine::general_purpose::STANDARD.encode("not an image");
    let cases = [
        (no_history, "history"),
        (with("history", json!([[0, 0, 0]])), "history"),
        (bad_cell, "history[2][1]"),
        (with("image", json!("***")), "image"),
        (with("image", json!(text_b64)), "image"),
        (with("image", json!(7)), "image"),
        (with("mode", json!("turbo")), "mode"),
        (with("deadline_ms", json!(-1)), "deadline_ms"),
        (with("colour", json!("red")), "colour"),
    ];
    for (body, field) in cases {
        let (s, v) = post(&c, &url, &body).await;
        assert_eq!(s, 400, "{field}: {v}");
        assert_eq!(v["error"]["field"], field, "{v}");
        schema::check(&doc, "ErrorResponse", &v).unwrap();
    }
    let r = c
        .post(format!("{url}/v1/plan"))
        .header("content-type", "application/json")
        .body("{\"image\": ")
        .send()
        .await
        .unwrap();
    assert_eq!(r.status().as_u16(), 400);
    assert_eq!(r.json::<Value>().await.unwrap()["error"]["field"], "body");

    let big = with("image", json!("A".repeat(100 << 10)));
    let (s, v) = post(&c, &url, &big).await;
    assert_eq!(
        (s, v["error"]["code"].as_str()),
        (413, Some("body_too_large"))
    );
    schema::check(&doc, "ErrorResponse", &v).unwrap();
    // The server answers 413 before reading the whole body and closes that connection;
    // a fresh client keeps the next request off the pooled, half-written connection.
    let c = reqwest::Client::new();

    let r = c.get(format!("{url}/v2/nothing")).send().await.unwrap();
    assert_eq!(r.status().as_u16(), 404);
    schema::check(&doc, "ErrorResponse", &r.json().await.unwrap()).unwrap();
    // The server is unharmed.
    assert_eq!(post(&c, &url, &good).await.0, 200);
    handle.shutdown();
    handle.wait().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn per_request_timeout_is_504() {
    let config = ServerConfig {
        request_timeout_ms: 200,
        ..ServerConfig::default()
    };
    let (handle, url) = start(config, Some(Duration::from_secs(1))).await;
    let c = reqwest::Client::new();
    let t = Instant::now();
    let (s, v) = post(&c, &url, &request(5, "slow")).await;
    assert_eq!(
        (s, v["error"]["code"].as_str()),
        (504, Some("timeout")),
        "{v}"
    );
    assert!(t.elapsed() < Duration::from_millis(900));
    schema::check(&schema::doc(), "ErrorResponse", &v).unwrap();
    handle.shutdown();
    handle.wait().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn graceful_shutdown_drains_in_flight_requests() {
    let (handle, url) = start(ServerConfig::default(), Some(Duration::from_millis(800))).await;
    let c = reqwest::Client::new();
    let in_flight = {
        let (c, url) = (c.clone(), url.clone());
        tokio::spawn(async move { post(&c, &url, &request(6, "slow")).await })
    };
    tokio::time::sleep(Duration::from_millis(200)).await;
    let asked = Instant::now();
    handle.shutdown();
    tokio::time::sleep(Duration::from_millis(100)).await;
    // No new connections once draining started.
    let fresh = reqwest::Client::new();
    assert!(
        fresh.get(format!("{url}/healthz")).send().await.is_err(),
        "accepted a new connection while draining"
    );
    handle.wait().await.unwrap();
    let stopped = Instant::now();
    // The server waited for the decision (≈ 600 ms of injected slow path were left) and
    // the client got its answer instead of a broken connection.
    assert!(
        stopped - asked >= Duration::from_millis(400),
        "stopped {:?} after the signal, before the in-flight decision could finish",
        stopped - asked
    );
    let (status, v) = in_flight.await.unwrap();
    assert_eq!(status, 200, "{v}");
    assert_eq!(v["route"], "slow");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn openapi_document_matches_the_server() {
    let doc = schema::doc();
    let (handle, url) = start(ServerConfig::default(), None).await;
    let c = reqwest::Client::new();
    // Every documented operation exists (and answers a documented status).
    for (path, ops) in doc["paths"].as_object().unwrap() {
        for (method, op) in ops.as_object().unwrap() {
            let r = match method.as_str() {
                "get" => c.get(format!("{url}{path}")).send().await.unwrap(),
                "post" => c
                    .post(format!("{url}{path}"))
                    .json(&request(7, "fast"))
                    .send()
                    .await
                    .unwrap(),
                m => panic!("undocumented method {m}"),
            };
            let status = r.status().as_u16().to_string();
            assert!(
                op["responses"].get(&status).is_some(),
                "{method} {path}: status {status} not documented"
            );
        }
    }
    // The request schema lists exactly the fields the parser accepts.
    let props = doc["components"]["schemas"]["PlanRequest"]["properties"]
        .as_object()
        .unwrap();
    let mut documented: Vec<&str> = props.keys().map(String::as_str).collect();
    let mut accepted = REQUEST_FIELDS.to_vec();
    documented.sort_unstable();
    accepted.sort_unstable();
    assert_eq!(documented, accepted);
    assert_eq!(
        props["mode"]["enum"],
        json!(["auto", "fast", "slow", "latent"])
    );
    let served: Value = c
        .get(format!("{url}/openapi.json"))
        .send()
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    assert_eq!(served, doc);
    // A documented request validates against the document, and so does its answer.
    schema::check(&doc, "PlanRequest", &request(7, "auto")).unwrap();
    // The checker itself rejects what the document forbids.
    let (_, mut v) = post(&c, &url, &request(7, "fast")).await;
    v["surprise"] = json!(1);
    assert!(schema::check(&doc, "PlanResponse", &v).is_err());
    handle.shutdown();
    handle.wait().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn latent_mode_and_three_tier_auto_over_http() {
    let doc = schema::doc();
    let c = reqwest::Client::new();
    // Without a latent tier, `latent` is a 400 naming the field.
    let (handle, url) = start(ServerConfig::default(), None).await;
    let (s, v) = post(&c, &url, &request(2, "latent")).await;
    assert_eq!(
        (s, v["error"]["field"].as_str()),
        (400, Some("mode")),
        "{v}"
    );
    schema::check(&doc, "ErrorResponse", &v).unwrap();
    handle.shutdown();

    let f = fixture();
    let z = gvla_testkit::latent_student();
    let tiers = gvla_governor::TierThresholds::new(-1.0, 2.0).unwrap();
    let hybrid = HybridPolicy::builder(f.shared.clone(), f.governor.clone())
        .latent(z.student.clone(), tiers)
        .build()
        .unwrap();
    let handle = Server::builder(Arc::new(hybrid))
        .bind("127.0.0.1:0")
        .await
        .unwrap();
    let url = format!("http://{}", handle.local_addr());
    let (s, v) = post(&c, &url, &request(2, "latent")).await;
    assert_eq!(s, 200, "{v}");
    schema::check(&doc, "PlanResponse", &v).unwrap();
    assert_eq!(
        (v["tier"].as_str(), v["route"].as_str()),
        (Some("latent"), Some("slow"))
    );
    let direct = z
        .student
        .plan(&f.contexts[2], Mode::Slow, &DecodeOptions::default());
    if let Ok(d) = direct {
        let w: Vec<[f64; 3]> = d.waypoints.iter().map(|w| [w.dx, w.dy, w.dtheta]).collect();
        assert_close(&waypoints(&v), &w);
        assert!(v["timings"]["decode_latent_ms"].as_f64().is_some());
    }
    // auto with thresholds (−1, 2] around every probability: the latent tier.
    let (s, v) = post(&c, &url, &request(3, "auto")).await;
    assert_eq!((s, v["tier"].as_str()), (200, Some("latent")), "{v}");
    let h: Value = c
        .get(format!("{url}/healthz"))
        .send()
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    schema::check(&doc, "Health", &h).unwrap();
    assert_eq!(h["tier_thresholds"]["textual"], 2.0);
    assert!(h["latent"].is_string());
    handle.shutdown();
}
