//! The accept loop: hyper's HTTP/1 connections with a header read timeout and a cap on
//! open connections, drained gracefully on shutdown. `axum::serve` offers neither limit,
//! and without them a client trickling headers a byte a second holds its connection (and
//! task) forever, as nginx's `client_header_timeout` and hyper's own default guard against.

use crate::ServerError;
use hyper_util::rt::{TokioIo, TokioTimer};
use hyper_util::server::graceful::GracefulShutdown;
use hyper_util::service::TowerToHyperService;
use std::sync::Arc;
use std::time::Duration;
use tokio::net::TcpListener;
use tokio::sync::{watch, Semaphore};

/// Per-connection limits of the accept loop.
#[derive(Debug, Clone, Copy)]
pub(crate) struct ConnLimits {
    pub header_timeout: Duration,
    pub max_connections: usize,
}

async fn wait_for_signal(mut rx: watch::Receiver<bool>) {
    // An Err means the handle was dropped: shut down as well.
    let _ = rx.wait_for(|stop| *stop).await;
}

/// Serves `app` on `listener` until `rx` turns true, then stops accepting and lets open
/// connections finish for up to `grace`.
pub(crate) async fn serve(
    listener: TcpListener,
    app: axum::Router,
    rx: watch::Receiver<bool>,
    grace: Duration,
    limits: ConnLimits,
) -> Result<(), ServerError> {
    let graceful = GracefulShutdown::new();
    let open = Arc::new(Semaphore::new(limits.max_connections.max(1)));
    loop {
        let permit = tokio::select! {
            p = open.clone().acquire_owned() => p.map_err(|e| ServerError::Join(e.to_string()))?,
            () = wait_for_signal(rx.clone()) => break,
        };
        let stream = tokio::select! {
            r = listener.accept() => match r {
                Ok((s, _)) => s,
                // Per-connection failures (e.g. the peer reset before accept): keep serving.
                Err(e) => {
                    tracing::debug!(error = %e, "accept failed");
                    continue;
                }
            },
            () = wait_for_signal(rx.clone()) => break,
        };
        let conn = hyper::server::conn::http1::Builder::new()
            .timer(TokioTimer::new())
            .header_read_timeout(limits.header_timeout)
            .serve_connection(TokioIo::new(stream), TowerToHyperService::new(app.clone()));
        let conn = graceful.watch(conn);
        tokio::spawn(async move {
            let _open = permit;
            if let Err(e) = conn.await {
                tracing::debug!(error = %e, "connection ended with an error");
            }
        });
    }
    drop(listener);
    tokio::select! {
        () = graceful.shutdown() => {
            tracing::info!("gvla server drained");
        }
        () = tokio::time::sleep(grace) => {
            tracing::warn!(?grace, "shutdown grace elapsed with requests still in flight");
        }
    }
    Ok(())
}
