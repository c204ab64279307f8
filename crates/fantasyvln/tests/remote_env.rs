//! `eval --env http://HOST:PORT` against `fantasyvln sim serve` (fvln-env v1 over loopback)
//! writes the same records as the in-process run: the oracle, `random --seed` from the random
//! start, and a checkpoint of the policy.

use std::io::{BufRead, BufReader};
use std::path::Path;
use std::process::{Child, Command, Stdio};

use serde_json::Value;

mod common;
use common::{run, run_err};

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

/// `sim serve` on a free port, killed when dropped.
struct Served {
    child: Child,
    url: String,
}

impl Drop for Served {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

fn sim_serve(data: &Path) -> Served {
    let mut child = Command::new(env!("CARGO_BIN_EXE_fantasyvln"))
        .args(["sim", "serve", "--data", s(data), "--port", "0"])
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit())
        .spawn()
        .expect("starting sim serve");
    let mut line = String::new();
    BufReader::new(child.stdout.take().unwrap())
        .read_line(&mut line)
        .unwrap();
    let url = line
        .split_whitespace()
        .find(|w| w.starts_with("http://"))
        .unwrap_or_else(|| panic!("no address in {line:?}"))
        .to_string();
    Served { child, url }
}

/// The records of a results file by episode, without the fields that time the run.
fn records(path: &Path) -> Vec<Value> {
    let mut v: Vec<Value> = std::fs::read_to_string(path)
        .unwrap()
        .lines()
        .filter(|l| !l.trim().is_empty())
        .map(|l| {
            let mut r: Value = serde_json::from_str(l).unwrap();
            let m = r.as_object_mut().unwrap();
            for k in ["agent_seconds", "aps", "model_seconds"] {
                m.remove(k);
            }
            r
        })
        .collect();
    v.sort_by(|a, b| a["episode"].as_str().cmp(&b["episode"].as_str()));
    v
}

fn eval(data: &Path, env: &str, out: &Path, extra: &[&str]) -> Vec<Value> {
    let mut args = vec![
        "eval",
        "--data",
        s(data),
        "--split",
        "all",
        "--env",
        env,
        "--out",
        s(out),
        "--json",
    ];
    args.extend_from_slice(extra);
    run(&args);
    records(out)
}

#[test]
fn remote_env_eval_equals_in_process_eval() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("sim");
    common::gen_dataset(&data, 2, 2, 5, &["--size", "64"]);
    let served = sim_serve(&data);
    let ck = tmp.path().join("model");
    {
        let spec = umcot::navmodel::ModelSpec {
            image_side: 56,
            ..umcot::navmodel::ModelSpec::tiny(1)
        };
        umcot::navmodel::NavModel::new(&spec, &candle_core::Device::Cpu)
            .unwrap()
            .save(&ck)
            .unwrap();
    }
    let runs: [(&str, Vec<&str>); 3] = [
        ("oracle", vec!["--agent", "oracle", "--jobs", "2"]),
        (
            "random",
            vec![
                "--agent",
                "random",
                "--seed",
                "3",
                "--random-start",
                "--step-tasks",
            ],
        ),
        (
            "policy",
            vec![
                "--agent",
                "fantasyvln",
                "--checkpoint",
                s(&ck),
                "--temperature",
                "1",
                "--seed",
                "2",
                "--max-steps",
                "25",
                "--limit",
                "2",
                "--jobs",
                "1",
            ],
        ),
    ];
    for (name, extra) in &runs {
        let local = eval(
            &data,
            "sim",
            &tmp.path().join(format!("{name}-local.jsonl")),
            extra,
        );
        let remote = eval(
            &data,
            &served.url,
            &tmp.path().join(format!("{name}-remote.jsonl")),
            extra,
        );
        assert!(!local.is_empty());
        assert_eq!(local.len(), remote.len(), "{name}");
        for (a, b) in local.iter().zip(&remote) {
            assert_eq!(a, b, "{name}: the remote record differs");
        }
    }
    drop(served);
}

#[test]
fn a_remote_env_that_is_not_there_is_named() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("sim");
    common::gen_dataset(&data, 1, 1, 5, &["--size", "32"]);
    let out = tmp.path().join("o.jsonl");
    let mut args = common::eval_args(s(&data), "oracle", s(&out));
    args.extend(["--env", "http://127.0.0.1:9"]);
    let e = run_err(&args);
    assert!(
        e.contains("http://127.0.0.1:9") && e.contains("fvln-env"),
        "{e}"
    );
    let e = run_err(&[
        "eval",
        "--data",
        s(&data),
        "--agent",
        "oracle",
        "--env",
        "habitat",
        "--out",
        s(&tmp.path().join("o.jsonl")),
    ]);
    assert!(e.contains("http://HOST:PORT"), "{e}");
}
