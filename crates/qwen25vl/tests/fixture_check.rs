//! `model check` parity against transformers on the upstream-made fixture (`fixtures/qwen25vl_tiny`)
//! and the crate's own fixtures.

mod common;

use qwen25vl::check::{check_fixture, Tolerances};

fn run(dir: &std::path::Path) {
    let rep = check_fixture(dir, Tolerances::default())
        .unwrap_or_else(|e| panic!("{}: {e:#}", dir.display()));
    for l in &rep.lines {
        eprintln!("{}: {l}", dir.display());
    }
    assert!(rep.passed(), "check failed on {}", dir.display());
    assert_eq!(rep.lines.len(), 6, "expected six comparisons");
}

#[test]
fn upstream_tiny_fixture_passes() {
    run(&common::upstream_tiny());
}

#[test]
fn own_fixtures_pass() {
    let dirs = common::own_fixtures();
    assert!(
        dirs.len() >= 2,
        "expected at least two fixtures under tests/fixtures, found {dirs:?}"
    );
    for d in dirs {
        run(&d);
    }
}
