//! Helpers of the `umcot::prepare` integration tests (`umcot_prepare/`): a tiny embedded dataset, a deterministic
//! stand-in VAR encoder, a local OpenAI-compatible HTTP server, and an independent re-derivation
//! of the official slicing rule straight from the step folders on disk.

#![allow(dead_code)]

use std::collections::HashMap;
use std::io::{BufRead, BufReader, Read, Write};
use std::net::{TcpListener, TcpStream};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};

use image::RgbImage;
use sha2::{Digest, Sha256};
use umcot::vcot::{FutureEncoder, VAR_PATCH_NUMS};

/// Generates a small embedded dataset (64 px views, small houses) under `root`.
pub fn dataset(root: &Path, scenes: usize, tasks_per_scene: usize, seed: u64) {
    housesim::dataset::generate(
        root,
        &housesim::dataset::GenOptions {
            scenes,
            tasks_per_scene,
            seed,
            size: 64,
            preset: housesim::Preset::Small,
        },
        &|_| {},
    )
    .expect("generating the test dataset");
}

/// A deterministic stand-in for the VAR tokenizer: tokens derived from a hash of the pixels,
/// with the real per-scale sizes; counts the images it encodes.
#[derive(Default)]
pub struct HashEncoder {
    /// Images encoded so far.
    pub calls: AtomicUsize,
}

impl FutureEncoder for HashEncoder {
    fn encode(&self, images: &[RgbImage], max_scale: usize) -> anyhow::Result<Vec<Vec<Vec<u32>>>> {
        self.calls.fetch_add(images.len(), Ordering::SeqCst);
        Ok(images
            .iter()
            .map(|img| {
                let h = Sha256::digest(img.as_raw());
                (0..max_scale)
                    .map(|s| {
                        (0..VAR_PATCH_NUMS[s].pow(2))
                            .map(|i| (h[(i + s) % 32] as u32 * 7 + i as u32) % 4096)
                            .collect()
                    })
                    .collect()
            })
            .collect())
    }

    fn describe(&self) -> String {
        "hash-encoder (test)".into()
    }
}

/// One slice re-derived from the folders on disk.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Expected {
    /// Task folder relative to the root.
    pub task_dir: String,
    /// Current step folder name.
    pub current: String,
    /// History step folder names, oldest first.
    pub history: Vec<String>,
    /// Action names.
    pub actions: Vec<String>,
    /// Stops before the chunk.
    pub stop_count: usize,
    /// Step folder after each action.
    pub future: Vec<String>,
}

/// Re-derives every slice of every task under `root/task` from the step folder names alone:
/// folders sorted by `(step, is_stop)`, the observation of folder i paired with the action of
/// folder i+1, chunks of <= 5 actions closed by a `stop`, the history of a chunk being every
/// folder from the start of its subtask (the last stop folder, or the first folder) up to the
/// current one, the last 20 kept; an unfinished trailing chunk is dropped.
pub fn rederive(root: &Path) -> Vec<Expected> {
    let mut out = Vec::new();
    let mut task_dirs = Vec::new();
    for batch in sorted_dirs(&root.join("task")) {
        for n in sorted_dirs(&batch) {
            for t in sorted_dirs(&n) {
                task_dirs.push(t);
            }
        }
    }
    for t in task_dirs {
        let rel = t.strip_prefix(root).unwrap().to_str().unwrap().to_string();
        let mut folders: Vec<(i64, bool, String, String)> = sorted_dirs(&t.join("success/trial_1"))
            .into_iter()
            .map(|p| {
                let name = p.file_name().unwrap().to_str().unwrap().to_string();
                let parts: Vec<&str> = name.split('_').collect();
                let step: i64 = parts[0].parse().unwrap();
                let for_at = parts.iter().position(|x| *x == "for").unwrap();
                let action = parts[1..for_at].join("_");
                (step, action == "stop", action, name)
            })
            .collect();
        folders.sort_by_key(|f| (f.0, f.1));
        let mut cur = 0;
        let mut subtask_start = 0;
        let mut stops = 0;
        let mut chunk = Vec::new();
        for i in 1..folders.len() {
            chunk.push(i);
            let stop = folders[i].1;
            if chunk.len() == 5 || stop {
                let hist: Vec<usize> = (subtask_start..cur).collect();
                let hist = &hist[hist.len().saturating_sub(20)..];
                out.push(Expected {
                    task_dir: rel.clone(),
                    current: folders[cur].3.clone(),
                    history: hist.iter().map(|&h| folders[h].3.clone()).collect(),
                    actions: chunk.iter().map(|&c| folders[c].2.clone()).collect(),
                    stop_count: stops,
                    future: chunk.iter().map(|&c| folders[c].3.clone()).collect(),
                });
                chunk.clear();
                cur = i;
                if stop {
                    stops += 1;
                    subtask_start = i;
                }
            }
        }
    }
    out
}

fn sorted_dirs(p: &Path) -> Vec<PathBuf> {
    let mut v: Vec<PathBuf> = std::fs::read_dir(p)
        .unwrap_or_else(|e| panic!("{}: {e}", p.display()))
        .map(|e| e.unwrap().path())
        .filter(|p| p.is_dir())
        .collect();
    v.sort();
    v
}

/// A canned reply of the fake endpoint: HTTP status and body.
pub type Reply = (u16, String);

/// A local OpenAI-compatible chat-completions server for tests. Every request is logged with a
/// hash of its body; replies come from the handler.
pub struct FakeServer {
    /// `http://127.0.0.1:<port>/v1`.
    pub url: String,
    /// SHA-256 of each request body, in arrival order.
    pub requests: Arc<Mutex<Vec<String>>>,
}

/// The body of a chat-completions reply whose message content is `content`.
pub fn completion(content: &str) -> String {
    serde_json::json!({
        "id": "x", "object": "chat.completion",
        "choices": [{"index": 0, "message": {"role": "assistant", "content": content}, "finish_reason": "stop"}]
    })
    .to_string()
}

/// A valid `<think>` block mentioning the request's actions (in words, without tokens).
pub fn good_answer(body: &str) -> String {
    let n = body.matches("\"type\":\"image_url\"").count();
    format!(
        "<think>Semantic Plan: reach the targets one by one.\nVisual Description: I was shown {n} pictures.\nAction Planning: follow the corridor.\nVisual Imagination: the room opens up.</think>"
    )
}

impl FakeServer {
    /// Starts the server on a free port; `handler(body, nth request with this body)` replies.
    pub fn start(handler: impl Fn(&str, usize) -> Reply + Send + Sync + 'static) -> FakeServer {
        let listener = TcpListener::bind("127.0.0.1:0").unwrap();
        let url = format!("http://{}/v1", listener.local_addr().unwrap());
        let requests: Arc<Mutex<Vec<String>>> = Arc::default();
        let seen: Arc<Mutex<HashMap<String, usize>>> = Arc::default();
        let handler = Arc::new(handler);
        let reqs = requests.clone();
        std::thread::spawn(move || {
            for stream in listener.incoming() {
                let Ok(stream) = stream else { continue };
                let (h, r, s) = (handler.clone(), reqs.clone(), seen.clone());
                std::thread::spawn(move || {
                    let _ = serve(stream, &*h, &r, &s);
                });
            }
        });
        FakeServer { url, requests }
    }

    /// Hashes of the bodies received so far.
    pub fn received(&self) -> Vec<String> {
        self.requests.lock().unwrap().clone()
    }
}

fn serve(
    stream: TcpStream,
    handler: &(dyn Fn(&str, usize) -> Reply + Send + Sync),
    requests: &Mutex<Vec<String>>,
    seen: &Mutex<HashMap<String, usize>>,
) -> std::io::Result<()> {
    let mut reader = BufReader::new(stream.try_clone()?);
    let mut len: Option<usize> = None;
    loop {
        let mut line = String::new();
        if reader.read_line(&mut line)? == 0 {
            return Ok(());
        }
        let l = line.trim_end();
        if l.is_empty() {
            break;
        }
        if let Some((k, v)) = l.split_once(':') {
            if k.eq_ignore_ascii_case("content-length") {
                len = v.trim().parse().ok();
            }
        }
    }
    let Some(len) = len else {
        let msg = "{\"error\": \"Content-Length required\"}";
        let mut w = stream;
        write!(
            w,
            "HTTP/1.1 411 X\r\nContent-Length: {}\r\nConnection: close\r\n\r\n{msg}",
            msg.len()
        )?;
        return w.flush();
    };
    let mut body = vec![0u8; len];
    reader.read_exact(&mut body)?;
    let body = String::from_utf8_lossy(&body).to_string();
    let hash = hex::encode(Sha256::digest(body.as_bytes()));
    let nth = {
        let mut s = seen.lock().unwrap();
        let c = s.entry(hash.clone()).or_default();
        *c += 1;
        *c
    };
    requests.lock().unwrap().push(hash);
    let (status, reply) = handler(&body, nth);
    let mut w = stream;
    write!(
        w,
        "HTTP/1.1 {status} X\r\nContent-Type: application/json\r\nContent-Length: {}\r\nConnection: close\r\n\r\n{reply}",
        reply.len()
    )?;
    w.flush()
}
