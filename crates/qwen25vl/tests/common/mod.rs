//! Helpers shared by the qwen25vl integration tests.
#![allow(dead_code)]

use std::path::PathBuf;

/// The upstream-made tiny fixture committed at the repository root (`fixtures/qwen25vl_tiny`,
/// see `fixtures/README.md`); panics naming the path when it is missing.
pub fn upstream_tiny() -> PathBuf {
    let p = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../fixtures/qwen25vl_tiny");
    assert!(
        p.join("expected.safetensors").is_file(),
        "fixture missing: {}",
        p.display()
    );
    p
}

/// The fixtures committed with this crate (`tests/fixtures/*`, made by `tools/qwen25vl_fixtures`);
/// panics naming the folder when it cannot be read.
pub fn own_fixtures() -> Vec<PathBuf> {
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures");
    let mut v: Vec<PathBuf> = std::fs::read_dir(&root)
        .unwrap_or_else(|e| panic!("fixtures missing: {}: {e}", root.display()))
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.join("expected.safetensors").exists())
        .collect();
    v.sort();
    v
}
