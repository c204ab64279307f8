//! One check per class of bad input found by the reliability pass (issue 17): each gives a
//! clean error (exit status 2, the message naming the file, field or flag and the value, no
//! panic and no abort) or a correct result, and nothing written before is lost.

mod common;

use std::path::{Path, PathBuf};

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

/// The parity fixtures in the repository.
fn fixtures() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../fixtures")
}

/// Runs a command that must fail cleanly: exit status 2 (an error, not a panic's 101 or an
/// abort's signal) with a message; returns stderr.
fn fails_cleanly(args: &[&str]) -> String {
    let out = common::bin()
        .args(args)
        .output()
        .expect("running fantasyvln");
    let err = String::from_utf8_lossy(&out.stderr).to_string();
    assert_eq!(
        out.status.code(),
        Some(2),
        "fantasyvln {}: status {:?}\n{err}",
        args.join(" "),
        out.status
    );
    assert!(!err.contains("panicked"), "{err}");
    err
}

/// `eval --agent oracle` of every episode of `data` into `out`.
fn oracle_eval<'a>(data: &'a str, out: &'a str) -> Vec<&'a str> {
    common::eval_args(data, "oracle", out)
}

/// A fresh temporary folder holding a one-scene embedded dataset with 16-px views in `data`:
/// (folder, data).
fn tiny_dataset() -> (tempfile::TempDir, PathBuf) {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("data");
    common::gen_dataset(&data, 1, 1, 3, &["--size", "16"]);
    (tmp, data)
}

#[test]
fn dividing_config_values_and_zero_scales_are_errors_not_panics() {
    let tmp = tempfile::tempdir().unwrap();
    let model = tmp.path().join("model");
    std::fs::create_dir_all(&model).unwrap();
    let src = fixtures().join("qwen25vl_tiny");
    for f in std::fs::read_dir(&src).unwrap() {
        let f = f.unwrap();
        std::fs::copy(f.path(), model.join(f.file_name())).unwrap();
    }
    common::replace_in_file(
        &model.join("config.json"),
        "\"spatial_merge_size\": 2",
        "\"spatial_merge_size\": 0",
    );
    let e = fails_cleanly(&["model", "check", "--model-dir", s(&model)]);
    assert!(
        e.contains("spatial_merge_size") && e.contains("config.json"),
        "{e}"
    );

    let vqvae = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../fixtures/var");
    let e = fails_cleanly(&[
        "var",
        "encode",
        "--patch-nums",
        "0,1",
        "--vqvae",
        s(&vqvae.join("vqvae.pth")),
        s(&vqvae.join("input.png")),
    ]);
    assert!(e.contains("scale side 0"), "{e}");
}

#[test]
fn sizes_from_files_and_flags_are_bounded() {
    let (tmp, data) = tiny_dataset();
    let samples = tmp.path().join("samples");
    let mut prepare = common::prepare_args(s(&data), s(&samples));
    prepare.extend(["--image-size", "100000", "--vqvae", "/nonexistent.pth"]);
    let (d2, d3) = (tmp.path().join("d2"), tmp.path().join("d3"));
    let cases: [(Vec<&str>, &str); 3] = [
        (prepare, "--image-size = 100000"),
        (
            vec!["sim", "gen", "--out", s(&d2), "--size", "100000"],
            "--size = 100000",
        ),
        (
            vec!["sim", "gen", "--out", s(&d3), "--scenes", "1000000000000"],
            "--scenes = 1000000000000",
        ),
    ];
    for (args, want) in cases {
        let e = fails_cleanly(&args);
        assert!(e.contains(want), "{args:?}: {e}");
    }

    common::replace_in_file(
        &data.join("fantasyvln_sim.json"),
        "\"size\": 16",
        "\"size\": 1000000000",
    );
    let e = fails_cleanly(&oracle_eval(s(&data), s(&tmp.path().join("r.jsonl"))));
    assert!(
        e.contains("fantasyvln_sim.json") && e.contains("1000000000"),
        "{e}"
    );
}

#[test]
fn a_failing_eval_keeps_the_earlier_results_and_a_held_output_is_refused() {
    let (tmp, data) = tiny_dataset();
    let out = tmp.path().join("r.jsonl");
    common::run(&oracle_eval(s(&data), s(&out)));
    let before = std::fs::read(&out).unwrap();
    assert!(!before.is_empty());
    for (dataset, agent, extra) in [
        (
            s(&data),
            "fantasyvln",
            ["--checkpoint", "/no/such/checkpoint"],
        ),
        ("/no/such/dataset", "oracle", ["--seed", "1"]),
    ] {
        let mut args = common::eval_args(dataset, agent, s(&out));
        args.extend(extra);
        fails_cleanly(&args);
        assert_eq!(
            std::fs::read(&out).unwrap(),
            before,
            "{args:?} changed {}",
            out.display()
        );
    }
    let _held = durable::OutputLock::file(&out, "eval").unwrap();
    let e = fails_cleanly(&oracle_eval(s(&data), s(&out)));
    assert!(
        e.contains("in use") && e.contains(&std::process::id().to_string()),
        "{e}"
    );
}

#[test]
fn impossible_records_and_non_finite_settings_are_refused() {
    let tmp = tempfile::tempdir().unwrap();
    let r = tmp.path().join("r.jsonl");
    let rec = r#"{"episode":"a","kind":"lh","robot":"spot","successes":[],"oracle_successes":[],"navigation_steps":[],"navigation_errors":[],"gt_step":[],"gt_path":[]}"#;
    std::fs::write(&r, format!("{rec}\n")).unwrap();
    let e = fails_cleanly(&["metrics", s(&r)]);
    assert!(
        e.contains("r.jsonl line 1") && e.contains("no subtasks"),
        "{e}"
    );
    let neg = rec
        .replace("\"successes\":[]", "\"successes\":[true]")
        .replace("\"oracle_successes\":[]", "\"oracle_successes\":[true]")
        .replace("\"gt_step\":[]", "\"gt_step\":[-3]");
    std::fs::write(&r, format!("{neg}\n")).unwrap();
    let e = fails_cleanly(&["metrics", s(&r)]);
    assert!(e.contains("gt_step[0] = -3"), "{e}");

    let cfg = tmp.path().join("train.toml");
    std::fs::write(&cfg, "[data]\nsamples = \"s\"\n[train]\nlr = nan\n").unwrap();
    let e = fails_cleanly(&["train", "--config", s(&cfg)]);
    assert!(
        e.contains("train.lr = NaN") && e.contains("train.toml"),
        "{e}"
    );
}

#[test]
fn counts_steps_sides_and_reals_of_flags_are_bounded() {
    // `var recon` with one flag out of range: (the arguments, the flag).
    let recon = |flag, value| {
        let args = vec![
            "var", "recon", "--vqvae", "v.pth", "--out", "o.png", flag, value, "i.png",
        ];
        (args, flag)
    };
    // `var train` with `bad` flags, out of range for `flag`.
    let var_train = |bad: &[&'static str], flag| {
        let args = [&["var", "train", "--images", "i", "--out", "o"][..], bad].concat();
        (args, flag)
    };
    let mut cases: Vec<(Vec<&str>, &str)> = vec![
        recon("--tile", "1000000000"),
        recon("--top-k", "1000000000000"),
        recon("--top-p", "nan"),
        var_train(&["--steps", "1000000000000"], "--steps"),
        var_train(&["--max-minutes=-1"], "--max-minutes"),
    ];
    let others: &[(&[&str], &str)] = &[
        (
            &[
                "var",
                "bench",
                "--vqvae",
                "v.pth",
                "--images",
                "1000000000000",
            ],
            "--images",
        ),
        (
            &["train", "bench", "--preset", "tiny", "--seq", "100000000"],
            "--seq",
        ),
        (
            &["prepare", "--data", "d", "--out", "o", "--timeout-s", "inf"],
            "--timeout-s",
        ),
        (
            &["pretrain", "--out", "o", "--steps", "1000000000000"],
            "--steps",
        ),
    ];
    cases.extend(others.iter().map(|(args, flag)| (args.to_vec(), *flag)));
    for (args, flag) in &cases {
        let e = fails_cleanly(args);
        assert!(
            e.contains(flag) && e.contains("out of range"),
            "{args:?}: {e}"
        );
    }
    // A product of bounded flags is bounded too: the benchmark's tokens per step.
    let e = fails_cleanly(&[
        "train", "bench", "--preset", "tiny", "--seq", "1000000", "--batch", "1000000",
    ]);
    assert!(e.contains("--seq x --batch"), "{e}");
}

#[test]
fn every_long_job_refuses_an_output_in_use_naming_the_holder() {
    let (tmp, data) = tiny_dataset();
    let held = tmp.path().join("held");
    let _lock = durable::OutputLock::dir(&held, "test").unwrap();
    let pid = std::process::id().to_string();
    let vqvae = fixtures().join("var/vqvae.pth");
    let mut prepare = common::prepare_args(s(&data), s(&held));
    prepare.extend(["--vqvae", s(&vqvae), "--var-schedule", "1,2,3,4"]);
    let jobs: [&[&str]; 3] = [
        &prepare,
        &["pretrain", "--out", s(&held), "--steps", "1"],
        &[
            "ablation",
            "--out",
            s(&held),
            "--tables",
            "3",
            "--seeds",
            "0",
            "--steps",
            "1",
        ],
    ];
    for args in jobs {
        let e = fails_cleanly(args);
        assert!(e.contains("in use") && e.contains(&pid), "{args:?}: {e}");
    }
}

/// Runs `fantasyvln args` as rank 0 of a launcher's two-process job (`WORLD_SIZE=2`), expects
/// exit status 2 and returns its stderr.
fn refused_under_a_launcher(args: &[&str]) -> String {
    let out = common::bin()
        .args(args)
        .env("WORLD_SIZE", "2")
        .env("RANK", "0")
        .env("MASTER_ADDR", "127.0.0.1")
        .env("MASTER_PORT", "29500")
        .output()
        .expect("running fantasyvln");
    let err = String::from_utf8_lossy(&out.stderr).to_string();
    assert_eq!(out.status.code(), Some(2), "{args:?}: {err}");
    err
}

/// `pretrain` runs in one process: under a launcher's `WORLD_SIZE=2` it stops before anything
/// runs, with one line naming the variable (only `train` is data-parallel).
#[test]
fn pretrain_refuses_a_data_parallel_launch() {
    let tmp = tempfile::tempdir().unwrap();
    let out_dir = tmp.path().join("run");
    let o = out_dir.to_str().unwrap();
    let err = refused_under_a_launcher(&["pretrain", "--out", o, "--steps", "1"]);
    assert!(
        err.contains("WORLD_SIZE=2") && err.contains("one process"),
        "{err}"
    );
    assert!(!out_dir.exists(), "nothing is written: {err}");
}

/// `train --ranks N` starts its own ranks: under a launcher's `WORLD_SIZE=2` it stops before
/// anything runs, naming both.
#[test]
fn train_ranks_refuses_a_launchers_world_size() {
    let tmp = tempfile::tempdir().unwrap();
    let run_dir = tmp.path().join("run");
    let config = tmp.path().join("train.toml");
    std::fs::write(
        &config,
        format!(
            "[data]\nsamples = \"{}\"\n[train]\nout = \"{}\"\n",
            tmp.path().join("samples").display(),
            run_dir.display()
        ),
    )
    .unwrap();
    let c = config.to_str().unwrap();
    let err = refused_under_a_launcher(&["train", "--config", c, "--ranks", "2"]);
    assert!(
        err.contains("--ranks 2") && err.contains("WORLD_SIZE=2"),
        "{err}"
    );
    assert!(!run_dir.exists(), "nothing is written: {err}");
}
