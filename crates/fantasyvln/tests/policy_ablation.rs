//! Input errors of `fantasyvln policy bench` and `fantasyvln ablation` name the bad value and
//! fail before any work starts (the commands themselves run in the README's measurements).

mod common;

#[test]
fn policy_bench_names_bad_inputs() {
    let tmp = tempfile::tempdir().unwrap();
    let missing = tmp.path().join("no-such-checkpoint");
    let ck = missing.to_str().unwrap();
    let err = common::run_err(&["policy", "bench", "--checkpoint", ck, "--history", "0,21"]);
    assert!(err.contains("--history 21"), "{err}");
    let err = common::run_err(&[
        "policy",
        "bench",
        "--checkpoint",
        ck,
        "--modes",
        "non_cot,cot",
    ]);
    assert!(err.contains("--modes") && err.contains("cot"), "{err}");
    let err = common::run_err(&["policy", "bench", "--checkpoint", ck, "--repeats", "0"]);
    assert!(err.contains("--repeats"), "{err}");
    let err = common::run_err(&["policy", "bench", "--checkpoint", ck]);
    assert!(err.contains("no-such-checkpoint"), "{err}");
}

#[test]
fn ablation_refuses_an_unknown_table_before_generating_data() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("abl");
    let o = out.to_str().unwrap();
    for (flag, value, needle) in [
        ("--tables", "3,best", "\"best\""),
        ("--var-k", "2,11", "--var-k 11"),
        ("--seeds", "1,1", "repeats"),
        ("--budget", "equal-time", "equal-time"),
    ] {
        let arg = format!("{flag}={value}");
        let err = common::run_err(&["ablation", "--out", o, &arg]);
        assert!(err.contains(needle), "{flag} {value}: {err}");
        assert!(
            !out.exists(),
            "{flag} {value}: the ablation wrote {} before failing",
            out.display()
        );
    }
}

#[test]
fn quickstart_names_a_bad_setting_before_generating_data() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("qs");
    let o = out.to_str().unwrap();
    for (flag, value, needle) in [
        ("--preset", "castle", "castle"),
        ("--temperature", "-1", "--temperature"),
        ("--cot-every", "0", "cot_every"),
        ("--ranks", "3", "--ranks 3"),
        ("--ranks", "0", "--ranks 0"),
        ("--alignment", "best", "best"),
        ("--base", "/no/such/base", "--base /no/such/base"),
        ("--vqvae", "/no/such/vqvae.pth", "/no/such/vqvae.pth"),
    ] {
        let arg = format!("{flag}={value}");
        let err = common::run_err(&["quickstart", "--out", o, &arg]);
        assert!(err.contains(needle), "{flag} {value}: {err}");
        assert!(!out.exists(), "{flag} {value}: wrote {o} before failing");
    }
}

#[test]
fn eval_refuses_a_negative_temperature() {
    let err = common::run_err(&[
        "eval",
        "--data",
        "no-such-data",
        "--agent",
        "fantasyvln",
        "--temperature=-0.5",
        "--out",
        "unused.jsonl",
    ]);
    assert!(
        err.contains("--temperature") && err.contains("-0.5"),
        "{err}"
    );
}
