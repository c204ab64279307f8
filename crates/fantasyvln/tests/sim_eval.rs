//! End-to-end checks of `fantasyvln sim`, `eval` and `metrics` through the binary: a fresh
//! embedded dataset evaluated with the baseline agents (issue 2, "What it must show"),
//! `metrics --json` against LH-VLN's `NavigationMetrics` fixtures, `sim view`, and bad input.

use std::path::{Path, PathBuf};
use std::process::Output;

use serde_json::Value;

mod common;
use common::{run, run_err};

fn json_of(out: &Output) -> Value {
    serde_json::from_slice(&out.stdout).unwrap_or_else(|e| {
        panic!(
            "stdout is not one JSON object ({e}):\n{}",
            String::from_utf8_lossy(&out.stdout)
        )
    })
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

fn eval(data: &Path, agent: &str, out: &Path) -> Value {
    let mut args = common::eval_args(s(data), agent, s(out));
    args.extend(["--seed", "3", "--json"]);
    let o = run(&args);
    let v = json_of(&o);
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(stderr.contains("APS"), "eval reports APS: {stderr}");
    v
}

fn metric(v: &Value, bucket: &str, key: &str) -> f64 {
    v[bucket][key]
        .as_f64()
        .unwrap_or_else(|| panic!("{bucket}/{key} missing in {v}"))
}

fn records(path: &Path) -> Vec<Value> {
    std::fs::read_to_string(path)
        .unwrap()
        .lines()
        .filter(|l| !l.trim().is_empty())
        .map(|l| serde_json::from_str(l).unwrap())
        .collect()
}

/// The acceptance run: `sim gen --scenes 3 --tasks-per-scene 2 --seed 11`, `--split all`.
#[test]
fn baseline_agents_on_a_fresh_embedded_dataset() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("sim");
    common::gen_dataset(&data, 3, 2, 11, &[]);
    assert!(data.join("task").is_dir() && data.join("episode_task").is_dir());

    // Oracle: the greedy geodesic expert from the expert start.
    let oracle_out = tmp.path().join("oracle.jsonl");
    let o = eval(&data, "oracle", &oracle_out);
    assert_eq!(metric(&o, "result", "episodes"), 6.0, "{o}");
    assert!(metric(&o, "result", "SR") >= 0.98, "oracle SR: {o}");
    assert!(metric(&o, "result", "ISR") >= 0.99, "oracle ISR: {o}");
    for key in [
        "SR", "OSR", "SPL", "NE", "ISR", "CSR", "CGT", "TAR", "score", "episodes",
    ] {
        assert!(o["result"][key].is_number(), "key {key} in {o}");
    }
    // `eval --json` prints the object of `metrics --json` on the same file.
    let m = json_of(&run(&["metrics", s(&oracle_out), "--json"]));
    assert_eq!(m, o, "eval --json and metrics --json differ");

    // Random: never succeeds at the whole task, rarely at a subtask.
    let r = eval(&data, "random", &tmp.path().join("random.jsonl"));
    assert_eq!(metric(&r, "result", "SR"), 0.0, "random SR: {r}");
    assert!(metric(&r, "result", "ISR") < 0.1, "random ISR: {r}");

    // Replay of the recorded expert actions succeeds on every subtask: the reader, the writer and
    // the simulator agree.
    let replay_out = tmp.path().join("replay.jsonl");
    let p = eval(&data, "replay", &replay_out);
    let recs = records(&replay_out);
    assert_eq!(recs.len(), 6);
    for rec in &recs {
        let succ = rec["successes"].as_array().unwrap();
        assert!(
            succ.len() >= 2 && succ.iter().all(|b| b == true),
            "replay failed a subtask: {rec}"
        );
        assert_eq!(rec["start"], "expert");
    }
    assert_eq!(metric(&p, "result", "ISR"), 1.0);

    // `sim view`: the three views of a step and the top-down map.
    let png = tmp.path().join("view.png");
    let out = run(&[
        "sim",
        "view",
        "--data",
        s(&data),
        "--episode",
        "0",
        "--step",
        "3",
        "--out",
        s(&png),
    ]);
    assert!(String::from_utf8_lossy(&out.stdout).contains("wrote"));
    let img = image::open(&png).unwrap().to_rgb8();
    assert!(
        img.width() >= 3 * 366 && img.height() > 366,
        "{}x{}",
        img.width(),
        img.height()
    );
    let e = run_err(&[
        "sim",
        "view",
        "--data",
        s(&data),
        "--episode",
        "nope",
        "--out",
        s(&png),
    ]);
    assert!(e.contains("nope") && e.contains("not found"), "{e}");
}

fn fixtures() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../fixtures/lhvln_metrics")
}

/// `metrics --json` against the numbers of LH-VLN's `NavigationMetrics` (written by
/// `tools/lhvln_metrics/parity.py replay`), to 1e-6, on every fixture file.
#[test]
fn metrics_json_matches_navigation_metrics() {
    let dir = fixtures();
    let mut names: Vec<String> = std::fs::read_dir(&dir)
        .unwrap()
        .filter_map(|e| {
            let n = e.unwrap().file_name().to_string_lossy().to_string();
            n.strip_suffix(".expected.json").map(str::to_string)
        })
        .collect();
    names.sort();
    assert!(names.len() >= 4, "fixtures: {names:?}");
    for name in names {
        let got = json_of(&run(&[
            "metrics",
            s(&dir.join(format!("{name}.jsonl"))),
            "--json",
        ]));
        let want: Value = serde_json::from_slice(
            &std::fs::read(dir.join(format!("{name}.expected.json"))).unwrap(),
        )
        .unwrap();
        let (g, w) = (got.as_object().unwrap(), want.as_object().unwrap());
        assert_eq!(
            g.keys().collect::<Vec<_>>(),
            w.keys().collect::<Vec<_>>(),
            "{name}: buckets"
        );
        for (bucket, wb) in w {
            for (key, wv) in wb.as_object().unwrap() {
                let gv = &g[bucket][key];
                match wv.as_f64() {
                    Some(x) => {
                        let y = gv
                            .as_f64()
                            .unwrap_or_else(|| panic!("{name}/{bucket}/{key}: got {gv}"));
                        assert!(
                            (x - y).abs() <= 1e-6,
                            "{name}/{bucket}/{key}: expected {x}, got {y}"
                        );
                    }
                    // Non-finite upstream (NE = inf, TAR = NaN): JSON has no number for it.
                    None => assert!(
                        gv.as_f64().is_none_or(|y| !y.is_finite()),
                        "{name}/{bucket}/{key}: {gv}"
                    ),
                }
            }
        }
    }
}

#[test]
fn metrics_table_and_bad_input() {
    let dir = fixtures();
    let out = run(&["metrics", s(&dir.join("small.jsonl"))]);
    let table = String::from_utf8_lossy(&out.stdout);
    assert!(table.contains("result") && table.contains("ISR"), "{table}");

    // `--ci SEED`: the ISR's bootstrap interval over episodes, the one lhvln computes for these
    // records with that seed, around the point value; in the table as one more line.
    let small = dir.join("small.jsonl");
    let m = json_of(&run(&["metrics", s(&small), "--json", "--ci", "3"]));
    let records = lhvln::results::read_results(&small).unwrap();
    let want = lhvln::interval::isr_interval(&records, lhvln::metrics::IsrMode::Micro, 3);
    let got: Vec<f64> = m["result"]["ISR_ci"]
        .as_array()
        .unwrap_or_else(|| panic!("no ISR_ci in {m}"))
        .iter()
        .map(|x| x.as_f64().unwrap())
        .collect();
    assert_eq!(got, want.to_vec());
    let isr = metric(&m, "result", "ISR");
    assert!(got[0] <= isr && isr <= got[1], "{got:?} around {isr}");
    let out = run(&["metrics", s(&small), "--ci", "3"]);
    let table = String::from_utf8_lossy(&out.stdout);
    assert!(
        table.contains(&format!("[{:.2}, {:.2}]", 100.0 * want[0], 100.0 * want[1])),
        "{table}"
    );

    let tmp = tempfile::tempdir().unwrap();
    // A truncated record: the error names the file and the line.
    let bad = tmp.path().join("bad.jsonl");
    let text = std::fs::read_to_string(dir.join("small.jsonl")).unwrap();
    let first = text.lines().next().unwrap();
    std::fs::write(&bad, format!("{first}\n{}\n", &first[..first.len() / 2])).unwrap();
    let e = run_err(&["metrics", s(&bad)]);
    assert!(e.contains("bad.jsonl") && e.contains("line 2"), "{e}");

    // Not a dataset, unknown agent, unknown split.
    let res = tmp.path().join("r.jsonl");
    let cases: [(&str, &[&str], &str); 3] = [
        ("oracle", &[], "not an LH-VLN dataset"),
        ("clever", &[], "clever"),
        ("oracle", &["--split", "dev"], "dev"),
    ];
    for (agent, extra, want) in cases {
        let mut args = vec!["eval", "--data", s(tmp.path()), "--agent", agent];
        args.extend(extra);
        args.extend(["--out", s(&res)]);
        let e = run_err(&args);
        assert!(e.contains(want), "{args:?}: {e}");
    }
}
