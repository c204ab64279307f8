//! `fantasyvln serve bench`: N concurrent WebSocket sessions against a server over loopback for
//! a bounded time; latency percentiles, throughput and the process's peak memory.

use std::net::SocketAddr;
use std::time::{Duration, Instant};

use anyhow::{Context, Result};
use futures_util::{SinkExt, StreamExt};
use image::RgbImage;
use lhvln::Views;
use rand::{Rng, SeedableRng};
use serde::Serialize;
use tokio_tungstenite::tungstenite::client::IntoClientRequest;
use tokio_tungstenite::tungstenite::Message;

use crate::openpi::{observation, pack, unpack, StepReply};

/// What to run.
#[derive(Debug, Clone)]
pub struct BenchOptions {
    /// Concurrent sessions (one WebSocket each).
    pub sessions: usize,
    /// How long to send for.
    pub duration: Duration,
    /// Side of the (seeded noise) views.
    pub size: u32,
    /// The API key, if the server needs one.
    pub api_key: Option<String>,
}

/// The figures.
#[derive(Debug, Clone, Serialize)]
pub struct BenchReport {
    /// Concurrent sessions.
    pub sessions: usize,
    /// Seconds measured.
    pub seconds: f64,
    /// Steps answered.
    pub steps: u64,
    /// Steps that ran the model.
    pub model_calls: u64,
    /// Error replies.
    pub errors: u64,
    /// Steps per second over all sessions.
    pub steps_per_s: f64,
    /// Median round trip of a step, ms.
    pub p50_ms: f64,
    /// 99th percentile round trip of a step, ms.
    pub p99_ms: f64,
    /// Median round trip of a step that ran the model, ms.
    pub model_p50_ms: f64,
    /// 99th percentile of those, ms.
    pub model_p99_ms: f64,
    /// Median `server_timing.queue_ms` of model steps.
    pub model_queue_p50_ms: f64,
    /// Peak resident memory of this process (server included when in-process), MiB.
    pub peak_rss_mib: Option<f64>,
}

fn percentile(xs: &mut [f64], q: f64) -> f64 {
    if xs.is_empty() {
        return f64::NAN;
    }
    xs.sort_by(f64::total_cmp);
    let k = ((xs.len() as f64 - 1.0) * q).round() as usize;
    xs[k.min(xs.len() - 1)]
}

/// Peak resident set of this process in MiB (`VmHWM`), where the OS tells it.
pub fn peak_rss_mib() -> Option<f64> {
    let s = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = s.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kb: f64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb / 1024.0)
}

fn noise_views(rng: &mut rand_chacha::ChaCha8Rng, size: u32) -> Views {
    let mut f = || {
        let mut img = RgbImage::new(size, size);
        for p in img.pixels_mut() {
            *p = image::Rgb([rng.random(), rng.random(), rng.random()]);
        }
        img
    };
    Views {
        left: f(),
        front: f(),
        right: f(),
    }
}

struct ClientTimes {
    all: Vec<f64>,
    model: Vec<f64>,
    queue: Vec<f64>,
    errors: u64,
}

async fn client(
    addr: SocketAddr,
    k: usize,
    opts: BenchOptions,
    deadline: Instant,
) -> Result<ClientTimes> {
    let mut req = format!("ws://{addr}/").into_client_request()?;
    if let Some(key) = &opts.api_key {
        req.headers_mut()
            .insert("authorization", format!("Api-Key {key}").parse()?);
    }
    let (mut ws, _) = tokio_tungstenite::connect_async(req)
        .await
        .context("connecting")?;
    ws.next().await.context("no metadata frame")??;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(k as u64);
    // A few distinct frames per client, cycled (encoding noise per step would time the client).
    let frames: Vec<Views> = (0..4).map(|_| noise_views(&mut rng, opts.size)).collect();
    let instruction = "Bring the towel from the bathroom to the sofa in the living room";
    let mut t = ClientTimes {
        all: Vec::new(),
        model: Vec::new(),
        queue: Vec::new(),
        errors: 0,
    };
    let mut step = 0usize;
    while Instant::now() < deadline {
        let obs = observation(
            instruction,
            &frames[step % frames.len()],
            None,
            step == 0,
            None,
        );
        let bytes = pack(&obs);
        let t0 = Instant::now();
        ws.send(Message::Binary(bytes.into())).await?;
        let reply = ws.next().await.context("connection closed")??;
        let ms = t0.elapsed().as_secs_f64() * 1e3;
        match reply {
            Message::Binary(b) => {
                let r = StepReply::from_msgpack(&unpack(&b)?)?;
                t.all.push(ms);
                if r.model_call {
                    t.model.push(ms);
                    t.queue.push(r.queue_ms);
                }
            }
            _ => t.errors += 1,
        }
        step += 1;
    }
    let _ = ws.close(None).await;
    Ok(t)
}

/// Runs the bench against the server at `addr`.
pub fn run(addr: SocketAddr, opts: &BenchOptions) -> Result<BenchReport> {
    anyhow::ensure!(opts.sessions > 0, "at least one session");
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()?;
    let t0 = Instant::now();
    let deadline = t0 + opts.duration;
    let results = rt.block_on(async {
        let tasks: Vec<_> = (0..opts.sessions)
            .map(|k| tokio::spawn(client(addr, k, opts.clone(), deadline)))
            .collect();
        let mut out = Vec::new();
        for t in tasks {
            out.push(t.await.context("a bench client panicked")?);
        }
        anyhow::Ok(out)
    })?;
    let seconds = t0.elapsed().as_secs_f64();
    let (mut all, mut model, mut queue, mut errors) = (Vec::new(), Vec::new(), Vec::new(), 0);
    for r in results {
        let r = r?;
        all.extend(r.all);
        model.extend(r.model);
        queue.extend(r.queue);
        errors += r.errors;
    }
    Ok(BenchReport {
        sessions: opts.sessions,
        seconds,
        steps: all.len() as u64,
        model_calls: model.len() as u64,
        errors,
        steps_per_s: all.len() as f64 / seconds,
        p50_ms: percentile(&mut all, 0.5),
        p99_ms: percentile(&mut all, 0.99),
        model_p50_ms: percentile(&mut model, 0.5),
        model_p99_ms: percentile(&mut model, 0.99),
        model_queue_p50_ms: percentile(&mut queue, 0.5),
        peak_rss_mib: peak_rss_mib(),
    })
}
