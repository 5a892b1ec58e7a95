//! The server under hostile and slow clients (issue 13), on loopback over the tiny test
//! models: absurd inputs get 400, every error status carries a JSON body, the optional
//! bearer token, and a soak in which slow clients (trickled headers, stalled bodies) run
//! beside normal load without costing it a single 503. Assertions are on status codes,
//! never on speed.

#![allow(clippy::unwrap_used, clippy::expect_used)] // helpers outside #[test] fns

mod common;

use common::start;

use gvla_server::ServerConfig;
use serde_json::{json, Value};
use std::io::{Read, Write};
use std::time::{Duration, Instant};

fn request(i: usize) -> Value {
    common::request_in(i, "fast")
}

/// Status and JSON body (which every answer here must have).
async fn answer(r: reqwest::Response) -> (u16, Value) {
    let status = r.status().as_u16();
    let text = r.text().await.unwrap();
    let v = serde_json::from_str(&text)
        .unwrap_or_else(|e| panic!("status {status}: body is not JSON ({e}): {text:?}"));
    (status, v)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn absurd_inputs_and_wrong_methods_get_json_errors() {
    let (handle, url) = start(ServerConfig::default()).await;
    let c = reqwest::Client::new();
    let mut body = request(3);
    body["history"][1][0] = json!(1e40);
    let (s, v) = answer(
        c.post(format!("{url}/v1/plan"))
            .json(&body)
            .send()
            .await
            .unwrap(),
    )
    .await;
    assert_eq!(
        (s, v["error"]["field"].as_str()),
        (400, Some("history[1][0]")),
        "{v}"
    );
    let (s, v) = answer(c.get(format!("{url}/v1/plan")).send().await.unwrap()).await;
    assert_eq!(
        (s, v["error"]["code"].as_str()),
        (405, Some("method_not_allowed"))
    );
    let r = c
        .post(format!("{url}/v1/plan"))
        .header("content-type", "text/plain")
        .body(serde_json::to_vec(&request(3)).unwrap())
        .send()
        .await
        .unwrap();
    let (s, v) = answer(r).await;
    assert_eq!(
        (s, v["error"]["code"].as_str()),
        (415, Some("unsupported_media_type"))
    );
    let (s, _) = answer(
        c.post(format!("{url}/v1/plan"))
            .json(&request(3))
            .send()
            .await
            .unwrap(),
    )
    .await;
    assert_eq!(s, 200);
    handle.shutdown();
    handle.wait().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_bearer_token_guards_plan_and_metrics_not_health() {
    let config = ServerConfig {
        auth_token: Some("tok-123".into()),
        ..ServerConfig::default()
    };
    let (handle, url) = start(config).await;
    let c = reqwest::Client::new();
    let plan = |token: Option<&'static str>| {
        let mut r = c.post(format!("{url}/v1/plan")).json(&request(4));
        if let Some(t) = token {
            r = r.bearer_auth(t);
        }
        r.send()
    };
    let r = plan(None).await.unwrap();
    assert_eq!(r.headers()["www-authenticate"], "Bearer");
    let (s, v) = answer(r).await;
    assert_eq!(
        (s, v["error"]["code"].as_str()),
        (401, Some("unauthorized"))
    );
    assert_eq!(answer(plan(Some("tok-12")).await.unwrap()).await.0, 401);
    assert_eq!(answer(plan(Some("tok-123")).await.unwrap()).await.0, 200);
    let m = c.get(format!("{url}/metrics")).send().await.unwrap();
    assert_eq!(m.status().as_u16(), 401);
    let h = c.get(format!("{url}/healthz")).send().await.unwrap();
    assert_eq!(h.status().as_u16(), 200);
    handle.shutdown();
    handle.wait().await.unwrap();
}

/// Whether the server hung up on `s`: reading within `gap` gives 0 bytes or an error.
/// `None` while the connection stays open.
fn hung_up(s: &mut std::net::TcpStream, gap: Duration, buf: &mut [u8]) -> Option<usize> {
    s.set_read_timeout(Some(gap)).unwrap();
    match s.read(buf) {
        Ok(n) => Some(n),
        Err(e)
            if matches!(
                e.kind(),
                std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut
            ) =>
        {
            None
        }
        Err(_) => Some(0),
    }
}

/// Sends a request line and headers one byte every `gap` (blocking; run off the runtime)
/// until the server hangs up; returns whether it did within `within`.
fn trickle_headers(addr: std::net::SocketAddr, gap: Duration, within: Duration) -> bool {
    let mut s = std::net::TcpStream::connect(addr).unwrap();
    let head = b"POST /v1/plan HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\nX-Pad: aaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaa\r\n";
    let t0 = Instant::now();
    let mut buf = [0u8; 256];
    for b in head {
        if s.write_all(&[*b]).is_err() || hung_up(&mut s, gap, &mut buf).is_some() {
            return t0.elapsed() < within;
        }
    }
    false
}

/// Sends complete headers announcing `len` body bytes, then a byte every `gap`; returns
/// the status code the server answered with.
fn stall_body(addr: std::net::SocketAddr, len: usize, gap: Duration) -> Option<u16> {
    let text = stall_body_answer(addr, len, gap)?;
    text.split(' ').nth(1).and_then(|c| c.parse().ok())
}

/// As [`stall_body`], returning the start of the server's answer.
fn stall_body_answer(addr: std::net::SocketAddr, len: usize, gap: Duration) -> Option<String> {
    let mut s = std::net::TcpStream::connect(addr).unwrap();
    let head = format!(
        "POST /v1/plan HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\nContent-Length: {len}\r\n\r\n"
    );
    s.write_all(head.as_bytes()).ok()?;
    let mut buf = vec![0u8; 4096];
    for _ in 0..len {
        if s.write_all(b" ").is_err() {
            break;
        }
        if let Some(mut n) = hung_up(&mut s, gap, &mut buf) {
            // The rest of the answer (its JSON body), if it came in a later segment.
            while n > 0 && n < buf.len() {
                match hung_up(&mut s, Duration::from_millis(200), &mut buf[n..]) {
                    Some(m) if m > 0 => n += m,
                    _ => break,
                }
            }
            return Some(String::from_utf8_lossy(&buf[..n]).to_string());
        }
    }
    None
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn slow_clients_cost_normal_requests_no_503() {
    // Two admission slots only: before the fix, two stalled uploads took both.
    let config = ServerConfig {
        max_concurrency: 1,
        max_queue: 1,
        header_timeout_ms: 1_000,
        body_timeout_ms: 1_500,
        // The timeout, not the minimum rate, cuts these uploads here.
        body_min_rate: 0,
        ..ServerConfig::default()
    };
    let (handle, url) = start(config).await;
    let addr = handle.local_addr();
    let gap = Duration::from_millis(150);
    let mut slow = Vec::new();
    for _ in 0..3 {
        slow.push(tokio::task::spawn_blocking(move || {
            stall_body(addr, 10_000, gap)
        }));
    }
    let mut loris = Vec::new();
    for _ in 0..3 {
        loris.push(tokio::task::spawn_blocking(move || {
            trickle_headers(addr, gap, Duration::from_secs(4))
        }));
    }
    tokio::time::sleep(Duration::from_millis(200)).await;
    let c = reqwest::Client::new();
    let mut statuses = Vec::new();
    let t0 = Instant::now();
    let mut i = 0;
    while t0.elapsed() < Duration::from_secs(3) {
        let r = c
            .post(format!("{url}/v1/plan"))
            .json(&request(i % 8))
            .send()
            .await
            .unwrap();
        statuses.push(r.status().as_u16());
        i += 1;
    }
    eprintln!(
        "soak: {} normal requests beside 3 stalled uploads + 3 header tricklers",
        statuses.len()
    );
    assert!(statuses.len() >= 3, "{statuses:?}");
    assert!(
        statuses.iter().all(|&s| s == 200),
        "normal requests got {statuses:?}"
    );
    for h in slow {
        assert_eq!(
            h.await.unwrap(),
            Some(408),
            "a stalled upload was not timed out"
        );
    }
    for h in loris {
        assert!(h.await.unwrap(), "trickled headers were not timed out");
    }
    handle.shutdown();
    handle.wait().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_body_below_the_minimum_rate_is_cut_with_408_outside_admission() {
    // One admission slot; the body timeout is far away, so only the rate can cut the upload.
    let config = ServerConfig {
        max_concurrency: 1,
        max_queue: 0,
        body_timeout_ms: 60_000,
        body_min_rate: 200,
        ..ServerConfig::default()
    };
    let (handle, url) = start(config).await;
    let addr = handle.local_addr();
    // ~10 bytes/s, far below 200 bytes/s.
    let slow = tokio::task::spawn_blocking(move || {
        stall_body_answer(addr, 10_000, Duration::from_millis(100))
    });
    tokio::time::sleep(Duration::from_millis(300)).await;
    // While the trickle is being read, the only slot is free for a ready request.
    let r = reqwest::Client::new()
        .post(format!("{url}/v1/plan"))
        .json(&request(0))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status().as_u16(), 200);
    let answer = slow
        .await
        .unwrap()
        .expect("the server answered the trickler");
    assert!(answer.starts_with("HTTP/1.1 408"), "{answer}");
    assert!(answer.contains("body_too_slow"), "{answer}");
    let metrics = reqwest::get(format!("{url}/metrics"))
        .await
        .unwrap()
        .text()
        .await
        .unwrap();
    assert!(
        metrics.contains("gvla_rejections_total{reason=\"body_too_slow\"} 1"),
        "{metrics}"
    );
    handle.shutdown();
    handle.wait().await.unwrap();
}

/// Latencies (ms) of sequential normal requests for `secs`, and their status codes.
async fn normal_load(url: &str, secs: u64) -> (Vec<f64>, Vec<u16>) {
    let c = reqwest::Client::new();
    let (mut ms, mut codes) = (Vec::new(), Vec::new());
    let t0 = Instant::now();
    let mut i = 0;
    while t0.elapsed() < Duration::from_secs(secs) {
        let t = Instant::now();
        let r = c
            .post(format!("{url}/v1/plan"))
            .json(&request(i % 8))
            .send()
            .await
            .unwrap();
        codes.push(r.status().as_u16());
        let _ = r.bytes().await;
        ms.push(t.elapsed().as_secs_f64() * 1e3);
        i += 1;
    }
    (ms, codes)
}

/// The soak's numbers for BENCHMARKS.md ("Reliability"): p50/p99 of normal requests alone
/// and beside 8 stalled uploads + 8 header tricklers (default limits), and the 503s.
/// A measurement, not a check: run it by hand with
/// `cargo test --release -p gvla-server --test hostile soak_p99 -- --ignored --nocapture`.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
#[ignore = "a measurement; run by hand for BENCHMARKS.md"]
async fn soak_p99_with_and_without_slow_clients() {
    let secs = std::env::var("GVLA_SOAK_SECS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(10);
    let config = ServerConfig {
        max_concurrency: 1,
        max_queue: 1,
        ..ServerConfig::default()
    };
    let (handle, url) = start(config).await;
    let addr = handle.local_addr();
    let pct = |v: &[f64], p: f64| gvla_core::percentile(v, p).unwrap_or(f64::NAN);
    let (alone, codes_alone) = normal_load(&url, secs).await;
    let gap = Duration::from_millis(150);
    let until = Instant::now() + Duration::from_secs(secs + 1);
    let mut slow = Vec::new();
    for k in 0..16usize {
        slow.push(tokio::task::spawn_blocking(move || {
            // Each slow client reconnects until the soak ends.
            while Instant::now() < until {
                if k.is_multiple_of(2) {
                    let _ = stall_body(addr, 10_000, gap);
                } else {
                    let _ = trickle_headers(addr, gap, Duration::from_secs(30));
                }
            }
        }));
    }
    tokio::time::sleep(Duration::from_millis(300)).await;
    let (beside, codes_beside) = normal_load(&url, secs).await;
    for h in slow {
        h.await.unwrap();
    }
    let n503 = |c: &[u16]| c.iter().filter(|&&s| s == 503).count();
    eprintln!(
        "soak {secs} s each: alone n={} p50 {:.1} ms p99 {:.1} ms 503s {}; beside 8 stalled \
         uploads + 8 header tricklers n={} p50 {:.1} ms p99 {:.1} ms 503s {}; non-200 {:?}",
        alone.len(),
        pct(&alone, 50.0),
        pct(&alone, 99.0),
        n503(&codes_alone),
        beside.len(),
        pct(&beside, 50.0),
        pct(&beside, 99.0),
        n503(&codes_beside),
        codes_beside
            .iter()
            .filter(|&&s| s != 200)
            .collect::<Vec<_>>(),
    );
    handle.shutdown();
    handle.wait().await.unwrap();
}
