//! `var check` parity against reference fixtures made by the upstream PyTorch code: the
//! upstream-made fixture at the repository root (`fixtures/var`, VAR's default 10 scales) and the
//! committed small fixtures of other shapes and seeds (`tests/fixtures/*`, made by
//! `tools/var_fixtures`). A missing fixture fails the test, naming the path.

use candle_core::Device;
use std::path::{Path, PathBuf};
use var::check::{run_check, CheckInputs};

fn assert_pass(dir: &Path) {
    assert!(
        dir.join("expected.safetensors").is_file(),
        "fixture missing: {}",
        dir.display()
    );
    let report = run_check(&CheckInputs::from_dir(dir), &Device::Cpu).expect("check runs");
    for l in &report.lines {
        eprintln!("{l}");
    }
    assert!(report.pass, "{}: check FAILED", dir.display());
    // Every tensor of the fixture was compared.
    let names: Vec<&str> = report.lines.iter().map(|l| l.name.as_str()).collect();
    for want in [
        "f",
        "idx_scale1",
        "idx_overall",
        "fhat_scale4",
        "fhat_all",
        "rec_scale4",
        "rec_all",
    ] {
        assert!(
            names.contains(&want),
            "{}: no line for {want}",
            dir.display()
        );
    }
    assert!(names.iter().any(|n| n.starts_with("var_logits_class")));
    assert!(names.iter().any(|n| n.starts_with("var_greedy_cfg")));
}

fn fixtures() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures")
}

#[test]
fn check_passes_on_the_upstream_fixture() {
    assert_pass(&Path::new(env!("CARGO_MANIFEST_DIR")).join("../../fixtures/var"));
}

#[test]
fn check_passes_on_fixture_tiny_b() {
    assert_pass(&fixtures().join("tiny_b"));
}

#[test]
fn check_passes_on_fixture_tiny_c() {
    assert_pass(&fixtures().join("tiny_c"));
}

#[test]
fn check_fails_when_the_expected_tensors_are_perturbed() {
    let src = fixtures().join("tiny_b");
    let tmp = tempfile::tempdir().unwrap();
    for f in ["vqvae.pth", "var.pth", "input.png", "meta.json"] {
        std::fs::copy(src.join(f), tmp.path().join(f)).unwrap();
    }
    let mut t =
        candle_core::safetensors::load(src.join("expected.safetensors"), &Device::Cpu).unwrap();
    let f = t.get("f").unwrap().clone();
    t.insert("f".into(), (f + 1e-2).unwrap());
    candle_core::safetensors::save(&t, tmp.path().join("expected.safetensors")).unwrap();
    let report = run_check(&CheckInputs::from_dir(tmp.path()), &Device::Cpu).unwrap();
    assert!(!report.pass);
    let bad: Vec<&str> = report
        .lines
        .iter()
        .filter(|l| !l.ok)
        .map(|l| l.name.as_str())
        .collect();
    assert_eq!(bad, vec!["f"]);
}
