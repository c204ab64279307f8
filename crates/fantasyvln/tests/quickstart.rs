//! The quickstart end to end on a tiny plan: its JSON carries the CoT schedule, the number of
//! iterations that trained the CoT branches, every agent's ISR interval and random's draws.

mod common;

#[test]
fn a_tiny_quickstart_reports_cot_updates_and_isr_intervals() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("qs");
    let o = out.to_str().unwrap();
    let mut args = vec!["quickstart", "--out", o, "--json"];
    args.extend(common::TINY_PLAN);
    args.extend(["--steps", "5", "--cot-every", "2", "--wise", "0.5"]);
    let run = common::run(&args);
    let v: serde_json::Value = serde_json::from_slice(&run.stdout).expect("one JSON object");
    let train = &v["train"];
    assert_eq!(train["steps"], 5);
    assert_eq!(train["cot_every"], 2);
    // Iterations 1, 3 and 5 carry the CoT branches.
    assert_eq!(train["cot_updates"], 3);
    // The iteration's 8 samples are split between two in-process ranks (the default), and the
    // run records each rank's share.
    assert_eq!(train["ranks"], 2);
    let run_json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("run/run.json")).unwrap()).unwrap();
    assert_eq!(run_json["config"]["train"]["batch_size"], 4);
    for agent in ["random", "forward", "oracle", "fantasyvln"] {
        let a = &v["agents"][agent];
        let isr = a["ISR"].as_f64().unwrap();
        let ci: Vec<f64> = a["ISR_ci"]
            .as_array()
            .unwrap_or_else(|| panic!("{agent}: no ISR_ci in {a}"))
            .iter()
            .map(|x| x.as_f64().unwrap())
            .collect();
        assert_eq!(ci.len(), 2, "{agent}");
        assert!(
            ci[0] <= isr && isr <= ci[1],
            "{agent}: {isr} outside {ci:?}"
        );
    }
    // Each agent's results file is published whole; no staging file is left behind.
    for agent in ["random", "forward", "oracle", "fantasyvln"] {
        let r = out.join(format!("results_{agent}.jsonl"));
        assert!(r.is_file(), "{} missing", r.display());
    }
    let partial: Vec<_> = std::fs::read_dir(&out)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().to_string())
        .filter(|n| n.ends_with(".partial"))
        .collect();
    assert!(partial.is_empty(), "staging files left: {partial:?}");
    // With --wise 0.5 the evaluated policy is the trained one halfway back to its start
    // (WiSE-FT), a loadable checkpoint beside the run.
    assert_eq!(train["wise"], 0.5);
    assert!(out.join("run/wise-0.5/nav_model.json").is_file());
    assert!(out.join("run/wise-0.5/adapter_model.safetensors").is_file());
    // Random's figures pool eight seeded draws of every test episode; the others run once.
    let lines = |agent: &str| {
        std::fs::read_to_string(out.join(format!("results_{agent}.jsonl")))
            .unwrap()
            .lines()
            .count()
    };
    assert_eq!(v["agents"]["random"]["draws"], 8);
    assert_eq!(lines("random"), 8 * lines("forward"));
    for agent in ["forward", "oracle", "fantasyvln"] {
        assert_eq!(v["agents"][agent]["draws"], 1, "{agent}");
    }
    // The oracle succeeds on every subtask of every episode: no spread at all.
    assert_eq!(
        v["agents"]["oracle"]["ISR_ci"],
        serde_json::json!([1.0, 1.0])
    );
}
