//! The port of `sim serve`: fvln-env v1's `POST /v1/<op>` and `GET /healthz` over an
//! [`lhvln::remote::Host`], until SIGINT/SIGTERM.

use std::path::Path;
use std::sync::Arc;

use anyhow::Context;
use axum::body::Bytes;
use axum::extract::{DefaultBodyLimit, Path as UrlPath, State};
use axum::http::{header, StatusCode};
use axum::response::IntoResponse;
use axum::routing::{get, post};
use lhvln::remote::{Host, MAX_BODY_BYTES};

async fn op(
    State(host): State<Arc<Host>>,
    UrlPath(op): UrlPath<String>,
    body: Bytes,
) -> impl IntoResponse {
    let (status, bytes) = tokio::task::spawn_blocking(move || host.handle(&op, &body))
        .await
        .unwrap_or_else(|_| (500, Vec::new()));
    (
        StatusCode::from_u16(status).unwrap_or(StatusCode::INTERNAL_SERVER_ERROR),
        [(header::CONTENT_TYPE, "application/msgpack")],
        bytes,
    )
}

/// Serves `host` on `addr` until a signal; prints the bound address first.
pub fn serve_blocking(addr: &str, host: Host, data: &Path) -> anyhow::Result<i32> {
    let (listener, bound) = serve::server::bind(addr)?;
    println!(
        "sim serve: fvln-env v1 on http://{bound} ({}; POST /v1/<op>, GET /healthz)",
        data.display()
    );
    use std::io::Write;
    std::io::stdout().flush()?;
    serve::server::runtime()?.block_on(async move {
        let listener = tokio::net::TcpListener::from_std(listener)?;
        let app = axum::Router::new()
            .route("/v1/{op}", post(op))
            .route("/healthz", get(|| async { "OK\n" }))
            .layer(DefaultBodyLimit::max(MAX_BODY_BYTES))
            .with_state(Arc::new(host));
        axum::serve(listener, app)
            .with_graceful_shutdown(serve::server::shutdown_signal())
            .await
            .context("serving")
    })?;
    eprintln!("sim serve: stopped");
    Ok(0)
}
