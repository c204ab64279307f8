//! End-to-end checks of `fantasyvln prepare`, `prepare export`, `prepare stats` and
//! `prepare bench` through the binary (issue 5): a fresh embedded dataset prepared with the
//! template annotator and the fixture VAR tokenizer, exported to ms-swift JSONL; a run with the
//! `openai` annotator against a local server, killed mid-annotation and restarted, which must
//! not ask again for finished slices; bad flags.

use std::collections::hash_map::DefaultHasher;
use std::collections::HashSet;
use std::hash::{Hash, Hasher};
use std::io::{BufRead, BufReader, Read, Write};
use std::net::TcpListener;
use std::path::{Path, PathBuf};
use std::process::Stdio;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use serde_json::Value;

mod common;
use common::{bin, run, run_err};

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

/// A short VAR schedule (64 px tokenizer inputs) keeps the CPU tests fast; the default
/// 10-scale schedule costs seconds per image on a CPU.
const FAST: &str = "1,2,3,4";

/// The upstream-made VQ-VAE (`fixtures/var/vqvae.pth` at the repository root); panics naming
/// the path when it is missing.
fn vqvae() -> PathBuf {
    let p = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../fixtures/var/vqvae.pth");
    assert!(p.is_file(), "fixture missing: {}", p.display());
    p
}

/// The VAR flags of the fast runs: the VQ-VAE at `vq`, 32-px images, the [`FAST`] schedule.
fn fast_var(vq: &Path) -> [&str; 6] {
    [
        "--vqvae",
        s(vq),
        "--image-size",
        "32",
        "--var-schedule",
        FAST,
    ]
}

/// `prepare export` of the store `samples` into `to`, only the given `modes`, asserting success.
fn export_modes(samples: &Path, to: &Path, modes: &str) {
    run(&[
        "prepare",
        "export",
        "--samples",
        s(samples),
        "--out",
        s(to),
        "--modes",
        modes,
    ]);
}

fn gen(dir: &Path, scenes: u32, tasks: u32, seed: u64) {
    common::gen_dataset(
        dir,
        scenes,
        tasks,
        seed,
        &["--size", "64", "--preset", "small"],
    );
}

/// A fresh temporary folder holding a generated dataset `data` ([`gen`] of `scenes` x `tasks`
/// from `seed`) and the path of a sample store `samples` yet to write: (folder, data, store).
fn dataset_and_store(scenes: u32, tasks: u32, seed: u64) -> (tempfile::TempDir, PathBuf, PathBuf) {
    let d = tempfile::tempdir().unwrap();
    let data = d.path().join("data");
    gen(&data, scenes, tasks, seed);
    let out = d.path().join("samples");
    (d, data, out)
}

#[test]
fn prepare_export_stats_and_bench() {
    let (d, data, out) = dataset_and_store(1, 2, 4);
    let vq = vqvae();
    let mut args = common::prepare_args(s(&data), s(&out));
    args.extend(["--annotator", "template"]);
    args.extend(fast_var(&vq));
    let o = run(&args);
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert!(stdout.contains("slices/s"), "{stdout}");
    // progress (plain lines when stderr is not a terminal): throughput and failures
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(stderr.contains("prepare: 2/2 trajectories"), "{stderr}");
    assert!(
        stderr.contains("slices (") && stderr.contains("/s)") && stderr.contains("0 failed"),
        "{stderr}"
    );

    let jsonl = d.path().join("train.jsonl");
    let e = run(&[
        "prepare",
        "export",
        "--samples",
        s(&out),
        "--format",
        "swift",
        "--out",
        s(&jsonl),
    ]);
    assert!(String::from_utf8_lossy(&e.stdout).contains("mm_cot"));
    let recs: Vec<Value> = std::fs::read_to_string(&jsonl)
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert!(!recs.is_empty());
    let modes: HashSet<&str> = recs.iter().map(|r| r["mode"].as_str().unwrap()).collect();
    assert_eq!(modes, ["non_cot", "t_cot", "v_cot", "mm_cot"].into());
    for r in &recs {
        let prompt = r["messages"][0]["content"].as_str().unwrap();
        let answer = r["messages"][1]["content"].as_str().unwrap();
        let images = r["images"].as_array().unwrap();
        assert_eq!(prompt.matches("<image>").count(), images.len());
        assert!(r["task_dir"].as_str().unwrap().starts_with("task/batch_"));
        if r["mode"] == "v_cot" {
            let futures = r["future_images"].as_array().unwrap().len();
            assert_eq!(answer.matches("<var>").count(), futures);
            assert_eq!(
                answer.matches("<|").count(),
                16 * futures
                    + answer
                        .split("<answer>")
                        .nth(1)
                        .unwrap()
                        .matches("<|")
                        .count()
            );
        }
    }
    // modes filter
    let nc = d.path().join("nc.jsonl");
    export_modes(&out, &nc, "non_cot");
    assert_eq!(
        std::fs::read_to_string(&nc).unwrap().lines().count() * 4,
        recs.len()
    );

    let st = run(&["prepare", "stats", s(&out)]);
    let text = String::from_utf8_lossy(&st.stdout);
    for w in [
        "samples per split and mode",
        "non_cot",
        "mm_cot",
        "p50",
        "p90",
    ] {
        assert!(text.contains(w), "{w} in {text}");
    }

    let b = run(&[
        "prepare",
        "bench",
        "--data",
        s(&data),
        "--vqvae",
        s(&vqvae()),
        "--limit",
        "1",
        "--image-size",
        "32",
        "--var-schedule",
        FAST,
        "--no-progress",
    ]);
    let bt = String::from_utf8_lossy(&b.stdout);
    assert!(
        bt.contains("prepare bench: 1 trajectories") && bt.contains("slices/s"),
        "{bt}"
    );

    // bad flags and bad stores are clear errors
    let err = run_err(&["prepare", "export", "--samples", s(&data), "--out", s(&nc)]);
    assert!(err.contains("not a sample store"), "{err}");
    for (flags, want) in [
        (["--format", "llama"], "--format"),
        (["--modes", "cot"], "unknown mode"),
    ] {
        let mut args = vec!["prepare", "export", "--samples", s(&out), "--out", s(&nc)];
        args.extend(flags);
        let err = run_err(&args);
        assert!(err.contains(want), "{flags:?}: {err}");
    }
    let vq = vqvae();
    for (flags, want) in [
        (["--var-scales", "0-3"], "--var-scales"),
        (["--annotator", "openai"], "--endpoint"),
    ] {
        let mut args = vec![
            "prepare",
            "--data",
            s(&data),
            "--out",
            s(&out),
            "--vqvae",
            s(&vq),
        ];
        args.extend(flags);
        let err = run_err(&args);
        assert!(err.contains(want), "{flags:?}: {err}");
    }
}

/// A local chat-completions server: answers every request with a valid `<think>` block after
/// `delay`; while `hold` is set, requests after the first `answer_first` are held unanswered.
struct Server {
    url: String,
    /// Hash of each request body, in arrival order.
    requests: Arc<Mutex<Vec<u64>>>,
    hold: Arc<AtomicBool>,
}

fn body_hash(b: &[u8]) -> u64 {
    let mut h = DefaultHasher::new();
    b.hash(&mut h);
    h.finish()
}

fn start_server(answer_first: usize) -> Server {
    let listener = TcpListener::bind("127.0.0.1:0").unwrap();
    let url = format!("http://{}/v1", listener.local_addr().unwrap());
    let requests: Arc<Mutex<Vec<u64>>> = Arc::default();
    let hold = Arc::new(AtomicBool::new(true));
    let (r, h) = (requests.clone(), hold.clone());
    std::thread::spawn(move || {
        for stream in listener.incoming() {
            let Ok(stream) = stream else { continue };
            let (r, h) = (r.clone(), h.clone());
            std::thread::spawn(move || {
                let mut reader = BufReader::new(stream.try_clone().unwrap());
                let mut len = 0;
                loop {
                    let mut line = String::new();
                    if reader.read_line(&mut line).unwrap_or(0) == 0 {
                        return;
                    }
                    if line.trim().is_empty() {
                        break;
                    }
                    if let Some((k, v)) = line.split_once(':') {
                        if k.eq_ignore_ascii_case("content-length") {
                            len = v.trim().parse().unwrap_or(0);
                        }
                    }
                }
                let mut body = vec![0u8; len];
                if reader.read_exact(&mut body).is_err() {
                    return;
                }
                let nth = {
                    let mut g = r.lock().unwrap();
                    g.push(body_hash(&body));
                    g.len()
                };
                while nth > answer_first && h.load(Ordering::SeqCst) {
                    std::thread::sleep(Duration::from_millis(10));
                }
                let content = "<think>Semantic Plan: one target after the other.\nVisual Description: a hall.\nAction Planning: walk on.\nVisual Imagination: a door.</think>";
                let reply = serde_json::json!({"choices": [{"message": {"role": "assistant", "content": content}}]}).to_string();
                let mut w = stream;
                let _ = write!(
                    w,
                    "HTTP/1.1 200 OK\r\nContent-Type: application/json\r\nContent-Length: {}\r\nConnection: close\r\n\r\n{reply}",
                    reply.len()
                );
            });
        }
    });
    Server {
        url,
        requests,
        hold,
    }
}

#[test]
fn openai_run_killed_and_restarted_does_not_ask_twice() {
    let (d, data, out) = dataset_and_store(1, 1, 8);
    const FIRST: usize = 3;
    let server = start_server(FIRST);
    let vq = vqvae();
    let args = |url: &str| -> Vec<String> {
        let mut args = common::prepare_args(s(&data), s(&out));
        args.extend([
            "--annotator",
            "openai",
            "--endpoint",
            url,
            "--model",
            "test-vl",
            "--concurrency",
            "1",
            "--no-augment",
        ]);
        args.extend(fast_var(&vq));
        args.iter().map(|x| x.to_string()).collect()
    };
    let mut child = bin()
        .args(args(&server.url))
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    // With one request in flight, request FIRST+1 arrives only after answer FIRST is cached.
    let t0 = Instant::now();
    while server.requests.lock().unwrap().len() <= FIRST {
        assert!(
            t0.elapsed() < Duration::from_secs(120),
            "the server never got request {}",
            FIRST + 1
        );
        assert!(
            child.try_wait().unwrap().is_none(),
            "prepare ended before it was killed"
        );
        std::thread::sleep(Duration::from_millis(10));
    }
    child.kill().unwrap();
    child.wait().unwrap();
    server.hold.store(false, Ordering::SeqCst);
    let answered: Vec<u64> = server.requests.lock().unwrap()[..FIRST].to_vec();
    let before = server.requests.lock().unwrap().len();

    let o = run(&args(&server.url)
        .iter()
        .map(|x| x.as_str())
        .collect::<Vec<_>>());
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert!(stdout.contains(&format!("{FIRST} cached")), "{stdout}");
    let again = server.requests.lock().unwrap()[before..].to_vec();
    assert!(!again.is_empty());
    for h in &answered {
        assert!(!again.contains(h), "a finished slice was asked again");
    }
    let cache = std::fs::read_to_string(out.join("tcot_cache.jsonl")).unwrap();
    let keys: Vec<String> = cache
        .lines()
        .map(|l| {
            serde_json::from_str::<Value>(l).unwrap()["key"]
                .as_str()
                .unwrap()
                .to_string()
        })
        .collect();
    let distinct: HashSet<&String> = keys.iter().collect();
    assert_eq!(distinct.len(), keys.len(), "each slice paid once");
    let e = d.path().join("x.jsonl");
    export_modes(&out, &e, "t_cot");
    assert_eq!(
        std::fs::read_to_string(&e).unwrap().lines().count(),
        keys.len()
    );
}
