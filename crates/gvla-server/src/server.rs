//! `Server`, `ServerBuilder`, `ServerHandle`: bind, serve, and drain on shutdown.

use crate::app::{router, AppState};
use crate::conn::{serve, ConnLimits};
use crate::{ServerConfig, ServerError};
use gvla_hybrid::HybridPolicy;
use std::future::Future;
use std::net::SocketAddr;
use std::sync::Arc;
use std::time::Duration;
use tokio::sync::watch;
use tokio::task::JoinHandle;

/// The HTTP planning service.
pub struct Server;

impl Server {
    pub fn builder(hybrid: Arc<HybridPolicy>) -> ServerBuilder {
        ServerBuilder {
            hybrid,
            config: ServerConfig::default(),
        }
    }
}

pub struct ServerBuilder {
    hybrid: Arc<HybridPolicy>,
    config: ServerConfig,
}

impl ServerBuilder {
    pub fn config(mut self, config: ServerConfig) -> Self {
        self.config = config;
        self
    }

    /// Binds `addr` (port 0 picks a free port) and starts serving on the current runtime.
    pub async fn bind(self, addr: &str) -> Result<ServerHandle, ServerError> {
        let c = &self.config;
        if c.max_concurrency == 0 {
            return Err(ServerError::Config("max_concurrency must be >= 1".into()));
        }
        if c.max_body_bytes == 0 || c.request_timeout_ms == 0 {
            return Err(ServerError::Config(
                "max_body_bytes and request_timeout_ms must be > 0".into(),
            ));
        }
        if c.header_timeout_ms == 0 || c.body_timeout_ms == 0 {
            return Err(ServerError::Config(
                "header_timeout_ms and body_timeout_ms must be > 0".into(),
            ));
        }
        if c.max_uploads == 0 || c.max_connections == 0 {
            return Err(ServerError::Config(
                "max_uploads and max_connections must be >= 1".into(),
            ));
        }
        c.batch.check().map_err(ServerError::Config)?;
        if c.auth_token.as_deref().is_some_and(|t| t.trim().is_empty()) {
            return Err(ServerError::Config("auth_token is empty".into()));
        }
        c.horizons
            .validate()
            .map_err(|e| ServerError::Config(e.to_string()))?;
        let listener = tokio::net::TcpListener::bind(addr)
            .await
            .map_err(|source| ServerError::Bind {
                addr: addr.to_string(),
                source,
            })?;
        let local_addr = listener.local_addr()?;
        let grace = Duration::from_millis(self.config.shutdown_grace_ms);
        let limits = ConnLimits {
            header_timeout: Duration::from_millis(self.config.header_timeout_ms),
            max_connections: self.config.max_connections,
        };
        if !local_addr.ip().is_loopback() {
            tracing::warn!(
                %local_addr,
                auth = self.config.auth_token.is_some(),
                "listening on a non-loopback address: anyone who can reach it can plan \
                 (set --auth-token-file, and put TLS in front; see docs/server.md)"
            );
        }
        let app = router(Arc::new(AppState::new(self.hybrid, self.config)));
        let (tx, rx) = watch::channel(false);
        let task = tokio::spawn(serve(listener, app, rx, grace, limits));
        tracing::info!(%local_addr, "gvla server listening");
        Ok(ServerHandle {
            local_addr,
            shutdown: tx,
            task,
        })
    }
}

/// A running server: its address, and the switch that drains and stops it.
pub struct ServerHandle {
    local_addr: SocketAddr,
    shutdown: watch::Sender<bool>,
    task: JoinHandle<Result<(), ServerError>>,
}

impl ServerHandle {
    pub fn local_addr(&self) -> SocketAddr {
        self.local_addr
    }

    /// Stops accepting connections; in-flight requests finish (up to the grace period).
    pub fn shutdown(&self) {
        let _ = self.shutdown.send(true);
    }

    /// Waits until the server has stopped (after [`Self::shutdown`] and draining).
    pub async fn wait(self) -> Result<(), ServerError> {
        self.task
            .await
            .map_err(|e| ServerError::Join(e.to_string()))?
    }

    /// Serves until `signal` resolves, then drains and returns.
    pub async fn run_until(self, signal: impl Future<Output = ()>) -> Result<(), ServerError> {
        signal.await;
        tracing::info!("shutdown requested: draining in-flight requests");
        self.shutdown();
        self.wait().await
    }
}

/// Resolves on Ctrl-C or (on Unix) SIGTERM: the signals a service manager sends.
pub async fn shutdown_signal() {
    let ctrl_c = async {
        if let Err(e) = tokio::signal::ctrl_c().await {
            tracing::warn!(error = %e, "cannot listen for Ctrl-C");
            std::future::pending::<()>().await;
        }
    };
    #[cfg(unix)]
    let term = async {
        match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            Ok(mut s) => {
                s.recv().await;
            }
            Err(e) => {
                tracing::warn!(error = %e, "cannot listen for SIGTERM");
                std::future::pending::<()>().await;
            }
        }
    };
    #[cfg(not(unix))]
    let term = std::future::pending::<()>();
    tokio::select! {
        () = ctrl_c => {}
        () = term => {}
    }
}

/// Serves on `addr` until Ctrl-C/SIGTERM, then drains: the whole of `gvla serve`.
pub fn serve_until_signal(
    hybrid: Arc<HybridPolicy>,
    config: ServerConfig,
    addr: &str,
) -> Result<(), ServerError> {
    let rt = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .thread_name("gvla-serve")
        .build()?;
    rt.block_on(async {
        let handle = Server::builder(hybrid).config(config).bind(addr).await?;
        eprintln!("gvla serve: listening on http://{}", handle.local_addr());
        handle.run_until(shutdown_signal()).await
    })
}
