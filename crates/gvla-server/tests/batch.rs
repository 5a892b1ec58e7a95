//! Batched serving answers every request exactly as unbatched serving does: the same
//! N concurrent requests (auto, fast and slow) sent to a batched and an unbatched server
//! over the same models get identical plans (waypoints, route, reasoning, fallbacks), and
//! `/metrics` reports the batch sizes.

#![allow(clippy::unwrap_used, clippy::expect_used)] // helpers outside #[test] fns

mod common;

use gvla_server::{BatchConfig, ServerConfig, ServerHandle};
use serde_json::{json, Value};

async fn start(batch: bool) -> (ServerHandle, String) {
    let config = ServerConfig {
        max_concurrency: 2,
        max_queue: 64,
        batch: BatchConfig {
            enabled: batch,
            window_ms: 20.0,
            max_batch: 8,
            ..BatchConfig::default()
        },
        ..ServerConfig::default()
    };
    common::start(config).await
}

fn request(i: usize) -> Value {
    let mut body = common::request_in(i, ["auto", "fast", "slow"][i % 3]);
    if i % 4 == 3 {
        // A generous deadline: the eager fast plan runs beside the slow decode.
        body["deadline_ms"] = json!(60_000);
    }
    body
}

/// Sends requests `0..n` at once; returns the answers in request order.
async fn serve_all(url: &str, n: usize) -> Vec<Value> {
    let client = reqwest::Client::new();
    let calls = (0..n).map(|i| {
        let (client, url) = (client.clone(), url.to_string());
        tokio::spawn(async move {
            let r = client
                .post(format!("{url}/v1/plan"))
                .json(&request(i))
                .send()
                .await
                .unwrap();
            assert_eq!(r.status().as_u16(), 200, "request {i}");
            r.json::<Value>().await.unwrap()
        })
    });
    let mut out = Vec::with_capacity(n);
    for c in calls.collect::<Vec<_>>() {
        out.push(c.await.unwrap());
    }
    out
}

/// Everything of an answer but its timings.
fn outcome(v: &Value) -> Value {
    let mut v = v.clone();
    if let Some(o) = v.as_object_mut() {
        o.remove("timings");
        o.remove("deadline_missed");
        if let Some(f) = o.get_mut("fallback").and_then(Value::as_object_mut) {
            f.remove("detail");
        }
    }
    v
}

async fn metrics(url: &str) -> String {
    let r = reqwest::get(format!("{url}/metrics")).await.unwrap();
    r.text().await.unwrap()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn batched_serving_answers_exactly_as_unbatched() {
    let n = 24;
    let (batched, burl) = start(true).await;
    let (single, surl) = start(false).await;
    let a = serve_all(&burl, n).await;
    let b = serve_all(&surl, n).await;
    let mut slow = 0;
    for (i, (x, y)) in a.iter().zip(&b).enumerate() {
        assert_eq!(outcome(x), outcome(y), "request {i}: batched vs unbatched");
        slow += usize::from(x["route"] == "slow");
    }
    assert!(slow >= n / 3, "only {slow} slow decisions");
    let text = metrics(&burl).await;
    let sample = |name: &str| -> f64 {
        let line = text.lines().find(|l| l.starts_with(name)).unwrap();
        line.rsplit(' ').next().unwrap().parse().unwrap()
    };
    let steps = sample("gvla_batch_size_count{kind=\"decode\"}");
    let decodes = sample("gvla_batch_size_sum{kind=\"decode\"}");
    assert!(
        steps > 0.0 && decodes > steps,
        "decode steps {steps}, decodes {decodes}"
    );
    assert_eq!(sample("gvla_batch_size_sum{kind=\"prefill\"}"), n as f64);
    let off = metrics(&surl).await;
    assert!(off.contains("gvla_batch_size_count{kind=\"decode\"} 0"));
    batched.shutdown();
    single.shutdown();
    batched.wait().await.unwrap();
    single.wait().await.unwrap();
}
