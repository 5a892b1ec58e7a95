//! Helpers shared by the server test binaries: a server over the fixture's shared-weight
//! hybrid on a free loopback port, and `/v1/plan` bodies of the fixture's decisions.

// Each test binary compiles this module and uses a part of it.
#![allow(dead_code)]

use base64::Engine;
use gvla_hybrid::HybridPolicy;
use gvla_server::{Server, ServerConfig, ServerHandle};
use gvla_testkit::fixture;
use serde_json::{json, Value};
use std::sync::Arc;

/// A server over the fixture's shared-weight hybrid; returns it and its base URL.
pub async fn start(config: ServerConfig) -> (ServerHandle, String) {
    let f = fixture();
    let hybrid = HybridPolicy::builder(f.shared.clone(), f.governor.clone())
        .build()
        .unwrap();
    bind(hybrid, config).await
}

/// A server over `hybrid` on a free loopback port; returns it and its base URL.
pub async fn bind(hybrid: HybridPolicy, config: ServerConfig) -> (ServerHandle, String) {
    let handle = Server::builder(Arc::new(hybrid))
        .config(config)
        .bind("127.0.0.1:0")
        .await
        .unwrap();
    let url = format!("http://{}", handle.local_addr());
    (handle, url)
}

/// The `/v1/plan` body of fixture decision `i` in `mode`.
pub fn request_in(i: usize, mode: &str) -> Value {
    let d = &fixture().decisions[i];
    json!({
        "image": base64::engine::general_purpose::STANDARD.encode(&d.image_png),
        "history": d.history.iter().map(|w| [w.dx, w.dy, w.dtheta]).collect::<Vec<_>>(),
        "mode": mode,
    })
}
