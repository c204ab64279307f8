//! `fantasyvln ablation` on tiny plans: a killed and then interrupted ablation resumes to
//! the tables of an uninterrupted one; the aggregates over seeds are the hand calculation of
//! the per-run figures; `--tables` trains and reports only the chosen families.

mod common;

use std::path::Path;
use std::time::{Duration, Instant};

use serde_json::Value;

/// The tiny plan: 5 houses x 1 task (one test episode), 2 training trajectories, 2 iterations
/// per run with a checkpoint after each, sampled decoding (so that seeds differ).
fn tiny(out: &Path, extra: &[&str]) -> Vec<String> {
    let mut a: Vec<&str> = vec!["ablation", "--out", out.to_str().unwrap()];
    a.extend(common::TINY_PLAN);
    a.extend([
        "--steps",
        "2",
        "--cot-every",
        "1",
        "--checkpoint-every",
        "1",
        "--cot-episodes",
        "1",
        "--max-cot-tokens",
        "8",
        "--temperature",
        "1",
    ]);
    a.extend(extra);
    a.iter().map(|s| s.to_string()).collect()
}

fn run(args: &[String]) -> std::process::Output {
    let refs: Vec<&str> = args.iter().map(String::as_str).collect();
    common::run(&refs)
}

fn read_json(p: &Path) -> Value {
    serde_json::from_slice(&std::fs::read(p).unwrap_or_else(|e| panic!("{}: {e}", p.display())))
        .unwrap()
}

/// What must not depend on interruptions: the tables, and every run's training losses and
/// test metrics (timings and paths left out).
fn deterministic(v: &Value) -> Value {
    let runs: Vec<Value> = v["runs"]
        .as_array()
        .unwrap()
        .iter()
        .map(|r| {
            let mut test = r["test"].clone();
            test.as_object_mut().unwrap().remove("APS");
            serde_json::json!({
                "variant": r["variant"],
                "seed": r["seed"],
                "decode": r["decode"],
                "iterations": r["iterations"],
                "initial_loss": r["train"]["initial_loss"],
                "final_loss": r["train"]["final_loss"],
                "test": test,
                "subtasks": r["subtasks"],
            })
        })
        .collect();
    serde_json::json!({ "tables": v["tables"], "runs": runs, "settings": v["settings"] })
}

#[test]
fn a_killed_and_interrupted_ablation_resumes_to_the_same_tables() {
    let dir = tempfile::tempdir().unwrap();
    let plan = ["--tables", "4", "--seeds", "0,1"];
    let a = dir.path().join("a");
    run(&tiny(&a, &plan));
    let whole = read_json(&a.join("ablation.json"));

    // A kill -9 once the first run has a checkpoint (or wherever the process got to).
    let b = dir.path().join("b");
    let args = tiny(&b, &plan);
    let mut child = common::bin()
        .args(&args[..])
        .stderr(std::process::Stdio::null())
        .stdout(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let first = b.join("runs/paper/seed-0/checkpoints");
    let t0 = Instant::now();
    while !first.exists() && t0.elapsed() < Duration::from_secs(300) {
        if child.try_wait().unwrap().is_some() {
            break;
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    let _ = child.kill();
    child.wait().unwrap();
    assert!(
        !b.join("ablation.json").exists(),
        "the killed ablation got to its end"
    );

    // Then a process that stops after one iteration of the run it resumes or starts, and one
    // that runs to the end.
    let mut stop = args.clone();
    stop.extend(["--stop-after".to_string(), "1".to_string()]);
    run(&stop);
    assert!(
        !b.join("ablation.json").exists(),
        "--stop-after 1 did not interrupt a run"
    );
    run(&args);
    let resumed = read_json(&b.join("ablation.json"));
    assert_eq!(deterministic(&whole), deterministic(&resumed));

    // A rerun of a finished ablation trains and evaluates nothing again.
    let again = run(&tiny(&b, &plan));
    let err = String::from_utf8_lossy(&again.stderr);
    assert!(
        !err.contains("training ") && !err.contains("evaluating "),
        "{err}"
    );
    assert_eq!(
        deterministic(&resumed),
        deterministic(&read_json(&b.join("ablation.json")))
    );

    // The aggregates of table 4 are the hand calculation of the runs' figures.
    check_aggregates(&whole);
    let md = std::fs::read_to_string(a.join("ablation.md")).unwrap();
    assert!(md.contains("## Table 4"), "{md}");
    assert!(md.contains("alignment > none"), "{md}");
    assert!(!md.contains("## Table 3"), "{md}");
    let png = std::fs::read(a.join("plots/table4_isr.png")).unwrap();
    assert_eq!(&png[1..4], b"PNG");
}

/// Mean, sample std and t-interval (t(0.975, 1) = 12.706 for two seeds) of every row and
/// metric, and the pooled ISR, recomputed from the per-run records.
fn check_aggregates(v: &Value) {
    let close = |a: f64, b: f64| (a - b).abs() < 1e-9;
    for t in v["tables"].as_array().unwrap() {
        for row in t["rows"].as_array().unwrap() {
            let runs: Vec<&Value> = v["runs"]
                .as_array()
                .unwrap()
                .iter()
                .filter(|r| r["variant"] == row["variant"] && r["decode"] == row["decode"])
                .collect();
            assert_eq!(runs.len(), 2, "{row}");
            for m in ["ISR", "SR", "CSR", "TAR", "NE"] {
                let x: Vec<f64> = runs
                    .iter()
                    .map(|r| r["test"][m].as_f64().unwrap())
                    .collect();
                let mean = (x[0] + x[1]) / 2.0;
                let std = ((x[0] - mean).powi(2) + (x[1] - mean).powi(2)).sqrt();
                let half = 12.706 * std / 2f64.sqrt();
                let s = &row[m];
                assert!(close(s["mean"].as_f64().unwrap(), mean), "{m} {s}");
                assert!(close(s["std"].as_f64().unwrap(), std), "{m} {s}");
                assert!(close(s["t95"][0].as_f64().unwrap(), mean - half), "{m} {s}");
                assert!(close(s["t95"][1].as_f64().unwrap(), mean + half), "{m} {s}");
                assert_eq!(s["values"], serde_json::json!(x), "{m}");
            }
            let (mut ok, mut n) = (0, 0);
            for r in &runs {
                for c in r["subtasks"].as_array().unwrap() {
                    ok += c[0].as_u64().unwrap();
                    n += c[1].as_u64().unwrap();
                }
            }
            assert!(n > 0);
            assert!(close(
                row["ISR_pooled"].as_f64().unwrap(),
                ok as f64 / n as f64
            ));
            assert_eq!(row["interval"], row["ISR"]["t95"]);
        }
    }
}

#[test]
fn tables_selects_the_families_and_their_runs() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("sel");
    run(&tiny(
        &out,
        &["--tables", "5,var", "--var-k", "1", "--seeds", "3"],
    ));
    let v = read_json(&out.join("ablation.json"));
    let ids: Vec<&str> = v["tables"]
        .as_array()
        .unwrap()
        .iter()
        .map(|t| t["id"].as_str().unwrap())
        .collect();
    assert_eq!(ids, ["5", "var"]);
    let mut trained: Vec<String> = std::fs::read_dir(out.join("runs"))
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().to_string())
        .collect();
    trained.sort();
    assert_eq!(trained, ["paper", "var1-1"]);
    assert!(out.join("runs/paper/seed-3/train_done.json").exists());
    // The k = 1 store keeps scale 1 alone.
    let manifest = read_json(&out.join("samples_var1-1/manifest.json"));
    assert_eq!(manifest["var_scales"], serde_json::json!([1]));
    // Table 5: the one checkpoint decoded in the four modes, on the CoT subset.
    let t5 = &v["tables"][0]["rows"];
    let decodes: Vec<&str> = t5
        .as_array()
        .unwrap()
        .iter()
        .map(|r| r["decode"].as_str().unwrap())
        .collect();
    assert_eq!(decodes, ["non_cot", "t_cot", "v_cot", "mm_cot"]);
    for r in t5.as_array().unwrap() {
        assert_eq!(r["variant"], "paper");
        assert_eq!(r["episodes"], 1);
        // One seed: no seed spread, the interval is the bootstrap over episodes.
        assert!(r["ISR"]["std"].is_null());
        assert_eq!(r["interval"], r["ISR_pooled_ci"]);
    }
    let md = std::fs::read_to_string(out.join("ablation.md")).unwrap();
    assert!(
        md.contains("## Table 5") && md.contains("## VAR scales"),
        "{md}"
    );
    assert!(
        !md.contains("## Table 3") && !md.contains("## Table 4"),
        "{md}"
    );
    assert!(md.contains("implicit >= explicit T-CoT"), "{md}");
    assert!(md.contains("needs at least three k values"), "{md}");
    assert!(out.join("plots/table5_isr.png").exists());
    assert!(out.join("plots/tablevar_isr.png").exists());
}

/// An ablation begun in one process (`--ranks 1`, each iteration's 8 samples together) and
/// continued at the default two ranks (4 + 4) is refused, and the error says how to continue it.
#[test]
fn an_ablation_from_one_process_says_to_continue_with_ranks_1() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("abl");
    let plan = ["--tables", "3", "--seeds", "0"];
    let mut first = tiny(&out, &plan);
    first.extend(["--ranks", "1", "--stop-after", "1"].map(String::from));
    let o = run(&first);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let again = tiny(&out, &plan);
    let refs: Vec<&str> = again.iter().map(String::as_str).collect();
    let err = common::run_err(&refs);
    assert!(
        err.contains("--ranks 1") && err.contains("one process of 8 samples"),
        "{err}"
    );
}
