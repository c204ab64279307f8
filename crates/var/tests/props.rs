//! Property tests of the checkpoint readers and the scale-schedule validation: truncated or
//! corrupted `.pth` and safetensors files, and any `--patch-nums`, give `Ok` or a clean `Err`
//! naming the file or the value, never a panic.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use candle_core::{DType, Device, Tensor};
use proptest::prelude::*;
use var::config::check_patch_nums;
use var::weights::read_checkpoint;

fn fixture() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/tiny_b/var.pth")
}

fn small_safetensors() -> Vec<u8> {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("a.safetensors");
    let mut m = HashMap::new();
    m.insert(
        "w".to_string(),
        Tensor::arange(0f32, 12.0, &Device::Cpu)
            .unwrap()
            .reshape((3, 4))
            .unwrap(),
    );
    m.insert(
        "b".to_string(),
        Tensor::zeros(2, DType::U8, &Device::Cpu).unwrap(),
    );
    candle_core::safetensors::save(&m, &p).unwrap();
    std::fs::read(&p).unwrap()
}

/// `bytes` truncated to `keep` (a fraction) with `flips` bytes overwritten.
fn damaged(bytes: &[u8], keep: f64, flips: &[(usize, u8)], near_start: bool) -> Vec<u8> {
    let n = ((bytes.len() as f64) * keep) as usize;
    let mut out = bytes[..n.min(bytes.len())].to_vec();
    if !out.is_empty() {
        let span = if near_start {
            out.len().min(256)
        } else {
            out.len()
        };
        for &(at, b) in flips {
            out[at % span] = b;
        }
    }
    out
}

fn read_bytes(bytes: &[u8], ext: &str) -> anyhow::Result<usize> {
    let dir = tempfile::tempdir()?;
    let p = dir.path().join(format!("x.{ext}"));
    std::fs::write(&p, bytes)?;
    let r = read_checkpoint(&p, DType::F32, &Device::Cpu);
    if let Err(e) = &r {
        assert!(
            format!("{e:#}").contains("x."),
            "error does not name the file: {e:#}"
        );
    }
    Ok(r?.len())
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(64))]

    #[test]
    fn corrupted_safetensors_read_or_err(keep in 0.0f64..=1.0, flips in proptest::collection::vec((any::<usize>(), any::<u8>()), 0..4), start in any::<bool>()) {
        let bytes = damaged(&small_safetensors(), keep, &flips, start);
        let _ = read_bytes(&bytes, "safetensors");
    }

    #[test]
    fn corrupted_pth_read_or_err(keep in 0.0f64..=1.0, flips in proptest::collection::vec((any::<usize>(), any::<u8>()), 0..4), start in any::<bool>()) {
        let bytes = damaged(&std::fs::read(fixture()).unwrap(), keep, &flips, start);
        let _ = read_bytes(&bytes, "pth");
    }

    #[test]
    fn patch_nums_validate_or_err(p in proptest::collection::vec(0usize..100, 0..12)) {
        match check_patch_nums(&p) {
            Ok(()) => prop_assert!(!p.is_empty() && p[0] >= 1 && p.windows(2).all(|w| w[0] < w[1])),
            Err(e) => prop_assert!(e.to_string().contains("patch_nums")),
        }
    }
}

#[test]
fn a_zero_in_the_scale_schedule_is_an_error_naming_it() {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/tiny_b/vqvae.pth");
    let opts = var::LoadOptions {
        patch_nums: vec![0, 1],
        ..Default::default()
    };
    let e = format!(
        "{:#}",
        var::VqVae::load_with(&path, &Device::Cpu, &opts)
            .err()
            .unwrap()
    );
    assert!(e.contains("[0, 1]") && e.contains("scale side 0"), "{e}");
    let e = format!(
        "{:#}",
        var::Var::load(&fixture(), &Device::Cpu, &[0, 1], None)
            .err()
            .unwrap()
    );
    assert!(e.contains("scale side 0") && e.contains("var.pth"), "{e}");
}
