//! The HTTP side: `GET /` upgrades to openpi's WebSocket protocol, `POST /act` takes JSON with
//! base64 images, `GET /healthz` answers `OK`, `GET /metadata` the metadata as JSON. An API key,
//! when set, is required on every route but `/healthz` (`Authorization: Api-Key K`, as
//! `openpi-client` sends it, or `Bearer K`).

use std::net::SocketAddr;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;

use anyhow::{Context, Result};
use axum::body::Body;
use axum::extract::ws::{Message, WebSocket, WebSocketUpgrade};
use axum::extract::{FromRequest, Request, State};
use axum::http::{HeaderMap, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use axum::Router;
use rmpv::Value;
use tokio::sync::watch;

use crate::engine::{Engine, ServeError};
use crate::openpi::{pack, unpack, StepRequest};

/// How the server runs.
#[derive(Debug, Clone, Default)]
pub struct ServerConfig {
    /// Required key (`Authorization: Api-Key K`), if any.
    pub api_key: Option<String>,
    /// The metadata map sent on connect (and at `GET /metadata`).
    pub metadata: serde_json::Value,
    /// Stop on SIGINT/SIGTERM (the binary; not in tests).
    pub handle_signals: bool,
}

struct App {
    engine: Engine,
    cfg: ServerConfig,
    shutdown: watch::Receiver<bool>,
    connections: AtomicU64,
    /// WebSockets open now (shutdown waits for them to send their close frame).
    open: AtomicU64,
}

fn json_to_msgpack(v: &serde_json::Value) -> Value {
    match v {
        serde_json::Value::Null => Value::Nil,
        serde_json::Value::Bool(b) => Value::Boolean(*b),
        serde_json::Value::Number(n) => {
            if let Some(u) = n.as_u64() {
                Value::from(u)
            } else if let Some(i) = n.as_i64() {
                Value::from(i)
            } else {
                Value::F64(n.as_f64().unwrap_or(f64::NAN))
            }
        }
        serde_json::Value::String(s) => Value::from(s.as_str()),
        serde_json::Value::Array(a) => Value::Array(a.iter().map(json_to_msgpack).collect()),
        serde_json::Value::Object(o) => Value::Map(
            o.iter()
                .map(|(k, v)| (Value::from(k.as_str()), json_to_msgpack(v)))
                .collect(),
        ),
    }
}

fn authorized(cfg: &ServerConfig, headers: &HeaderMap) -> Result<(), ServeError> {
    let Some(key) = &cfg.api_key else {
        return Ok(());
    };
    let given = headers
        .get(axum::http::header::AUTHORIZATION)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| {
            v.strip_prefix("Api-Key ")
                .or_else(|| v.strip_prefix("Bearer "))
        });
    match given {
        Some(g) if constant_time_eq(g.trim().as_bytes(), key.as_bytes()) => Ok(()),
        Some(_) => Err(ServeError::new(401, "unauthorized", "wrong API key")),
        None => Err(ServeError::new(
            401,
            "unauthorized",
            "this server needs an API key: send the header \"Authorization: Api-Key <key>\"",
        )),
    }
}

fn constant_time_eq(a: &[u8], b: &[u8]) -> bool {
    a.len() == b.len() && a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
}

fn error_response(e: &ServeError) -> Response {
    let status = StatusCode::from_u16(e.status).unwrap_or(StatusCode::INTERNAL_SERVER_ERROR);
    (
        status,
        axum::Json(serde_json::json!({"ok": false, "error": e.kind, "message": e.message})),
    )
        .into_response()
}

async fn healthz() -> &'static str {
    "OK\n"
}

async fn metadata(State(app): State<Arc<App>>, headers: HeaderMap) -> Response {
    if let Err(e) = authorized(&app.cfg, &headers) {
        return error_response(&e);
    }
    axum::Json(app.cfg.metadata.clone()).into_response()
}

async fn act(State(app): State<Arc<App>>, req: Request) -> Response {
    if let Err(e) = authorized(&app.cfg, req.headers()) {
        return error_response(&e);
    }
    let limits = app.engine.limits().clone();
    let body = match axum::body::to_bytes(req.into_body(), limits.max_body_bytes).await {
        Ok(b) => b,
        Err(_) => {
            return error_response(&ServeError::new(
                413,
                "too_large",
                format!("the request body exceeds {} bytes", limits.max_body_bytes),
            ))
        }
    };
    let parsed = serde_json::from_slice::<serde_json::Value>(&body)
        .map_err(|e| ServeError::bad(format!("the body is not JSON: {e}")))
        .and_then(|v| {
            StepRequest::from_json(&v, limits.max_image_side)
                .map_err(|e| ServeError::bad(format!("{e:#}")))
        });
    let step = match parsed {
        Ok(s) => s,
        Err(e) => return error_response(&e),
    };
    match app.engine.step(step, None).await {
        Ok(r) => axum::Json(r.to_json()).into_response(),
        Err(e) => error_response(&e),
    }
}

async fn ws_entry(State(app): State<Arc<App>>, req: Request<Body>) -> Response {
    if let Err(e) = authorized(&app.cfg, req.headers()) {
        return error_response(&e);
    }
    let upgrade = match WebSocketUpgrade::from_request(req, &()).await {
        Ok(u) => u,
        Err(_) => {
            return (
                StatusCode::OK,
                "fantasyvln policy server: connect a WebSocket here (openpi protocol), POST /act, GET /healthz\n",
            )
                .into_response()
        }
    };
    let max = app.engine.limits().max_body_bytes;
    // Frames up to twice the limit are read and refused with an error frame (the connection
    // stays usable); beyond that the connection is closed.
    upgrade
        .max_message_size(max.saturating_mul(2))
        .max_frame_size(max.saturating_mul(2))
        .on_upgrade(move |socket| connection(app, socket))
}

async fn connection(app: Arc<App>, mut socket: WebSocket) {
    app.open.fetch_add(1, Ordering::SeqCst);
    connection_loop(&app, &mut socket).await;
    app.open.fetch_sub(1, Ordering::SeqCst);
}

async fn connection_loop(app: &Arc<App>, socket: &mut WebSocket) {
    let n = app.connections.fetch_add(1, Ordering::Relaxed) + 1;
    let own = format!("ws{n}");
    let meta = pack(&json_to_msgpack(&app.cfg.metadata));
    if socket.send(Message::Binary(meta.into())).await.is_err() {
        return;
    }
    let limits = app.engine.limits().clone();
    let mut shutdown = app.shutdown.clone();
    let mut used_own = false;
    loop {
        let msg = tokio::select! {
            m = socket.recv() => m,
            _ = shutdown.changed() => {
                let _ = socket.send(Message::Close(Some(axum::extract::ws::CloseFrame {
                    code: 1001,
                    reason: "server shutting down".into(),
                }))).await;
                break;
            }
        };
        let Some(Ok(msg)) = msg else {
            break;
        };
        let bytes = match msg {
            Message::Binary(b) => b,
            Message::Text(_) => {
                let e =
                    ServeError::bad("send observations as binary msgpack frames (openpi protocol)");
                if socket
                    .send(Message::Text(e.to_string().into()))
                    .await
                    .is_err()
                {
                    break;
                }
                continue;
            }
            Message::Close(_) => break,
            _ => continue,
        };
        let result = if bytes.len() > limits.max_body_bytes {
            Err(ServeError::new(
                413,
                "too_large",
                format!(
                    "the frame holds {} bytes, more than the {} allowed",
                    bytes.len(),
                    limits.max_body_bytes
                ),
            ))
        } else {
            match unpack(&bytes).and_then(|v| StepRequest::from_msgpack(&v, limits.max_image_side))
            {
                Ok(req) => {
                    if req.session.is_none() {
                        used_own = true;
                    }
                    app.engine.step(req, Some(own.clone())).await
                }
                Err(e) => Err(ServeError::bad(format!("{e:#}"))),
            }
        };
        let out = match result {
            Ok(r) => Message::Binary(pack(&r.to_msgpack()).into()),
            Err(e) => Message::Text(e.to_string().into()),
        };
        if socket.send(out).await.is_err() {
            break;
        }
    }
    if used_own {
        app.engine.drop_session(own);
    }
}

/// A running server (tests, the bench and the binary).
pub struct Running {
    /// The bound address.
    pub addr: SocketAddr,
    stop: Arc<watch::Sender<bool>>,
    thread: Option<std::thread::JoinHandle<Result<()>>>,
    engine: Engine,
}

impl Running {
    /// The engine (for its counters).
    pub fn engine(&self) -> &Engine {
        &self.engine
    }

    /// Stops accepting, closes WebSockets, waits for the server thread.
    pub fn stop(mut self) -> Result<()> {
        let _ = self.stop.send(true);
        self.join()
    }

    /// Waits until the server ends (a signal, with `handle_signals`).
    pub fn join(&mut self) -> Result<()> {
        match self.thread.take() {
            Some(t) => t
                .join()
                .map_err(|_| anyhow::anyhow!("the server thread panicked"))?,
            None => Ok(()),
        }
    }
}

impl Drop for Running {
    fn drop(&mut self) {
        let _ = self.stop.send(true);
        let _ = self.join();
    }
}

/// Resolves on SIGINT or SIGTERM (SIGINT alone where SIGTERM cannot be watched): when the
/// servers of this crate and `sim serve` start their graceful shutdown.
pub async fn shutdown_signal() {
    #[cfg(unix)]
    {
        use tokio::signal::unix::{signal, SignalKind};
        if let Ok(mut term) = signal(SignalKind::terminate()) {
            tokio::select! {
                _ = tokio::signal::ctrl_c() => {},
                _ = term.recv() => {},
            }
            return;
        }
    }
    let _ = tokio::signal::ctrl_c().await;
}

/// Binds `addr` (`HOST:PORT`, port 0 picks one) for a tokio server: the non-blocking listener
/// (for `tokio::net::TcpListener::from_std`) and the address it got.
pub fn bind(addr: &str) -> Result<(std::net::TcpListener, std::net::SocketAddr)> {
    let listener = std::net::TcpListener::bind(addr).with_context(|| format!("binding {addr}"))?;
    listener.set_nonblocking(true)?;
    let bound = listener.local_addr()?;
    Ok((listener, bound))
}

/// The runtime a server runs on: two worker threads (requests only wait on the policy or
/// the simulator, which run on blocking threads), IO and timers.
pub fn runtime() -> std::io::Result<tokio::runtime::Runtime> {
    tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
}

/// The router over an engine.
fn router(app: Arc<App>) -> Router {
    Router::new()
        .route("/", get(ws_entry))
        .route("/act", post(act))
        .route("/healthz", get(healthz))
        .route("/metadata", get(metadata))
        .with_state(app)
}

/// Binds `addr` (`HOST:PORT`, port 0 picks one) and serves `engine` on a thread of its own
/// until [`Running::stop`] or, with `handle_signals`, SIGINT/SIGTERM: then it stops accepting,
/// closes WebSockets with 1001 ("going away") and lets requests in flight finish.
pub fn spawn(addr: &str, engine: Engine, cfg: ServerConfig) -> Result<Running> {
    let (listener, bound) = bind(addr)?;
    let (stop, stop_rx) = watch::channel(false);
    let stop = Arc::new(stop);
    let stop2 = stop.clone();
    let e2 = engine.clone();
    let thread = std::thread::Builder::new()
        .name("fantasyvln-serve".into())
        .spawn(move || -> Result<()> {
            runtime()?.block_on(async move {
                let listener = tokio::net::TcpListener::from_std(listener)?;
                if cfg.handle_signals {
                    tokio::spawn(async move {
                        shutdown_signal().await;
                        eprintln!("serve: signal received, shutting down");
                        let _ = stop2.send(true);
                    });
                }
                let app = Arc::new(App {
                    engine: e2,
                    cfg,
                    shutdown: stop_rx.clone(),
                    connections: AtomicU64::new(0),
                    open: AtomicU64::new(0),
                });
                let mut rx = stop_rx;
                let r = axum::serve(listener, router(app.clone()))
                    .with_graceful_shutdown(async move {
                        let _ = rx.wait_for(|v| *v).await;
                    })
                    .await
                    .context("serving");
                // Upgraded connections are not hyper's to wait for: give them time to close.
                let t0 = std::time::Instant::now();
                while app.open.load(Ordering::SeqCst) > 0
                    && t0.elapsed() < std::time::Duration::from_secs(5)
                {
                    tokio::time::sleep(std::time::Duration::from_millis(10)).await;
                }
                r
            })
        })?;
    Ok(Running {
        addr: bound,
        stop,
        thread: Some(thread),
        engine,
    })
}
