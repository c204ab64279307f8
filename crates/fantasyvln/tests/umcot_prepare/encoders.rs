//! The V-CoT encoders: the stand-in hash encoder the other tests use gives the real per-scale
//! sizes, and the VQ-VAE fixture tokenizes futures behind the cache.

use std::path::Path;

use umcot::vcot::{FutureEncoder, VarScales, VqVaeEncoder};

use crate::prepare_support::HashEncoder;

/// The upstream-made VQ-VAE (`fixtures/var/vqvae.pth` at the repository root: VAR's 10-scale
/// schedule, 512 codes); panics naming the path when it is missing.
fn fixture_vqvae() -> std::path::PathBuf {
    let p = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../fixtures/var/vqvae.pth");
    assert!(p.is_file(), "fixture missing: {}", p.display());
    p
}

#[test]
fn hash_encoder_is_a_valid_future_encoder() {
    // guards the stand-in the other tests use: the real per-scale sizes
    let img = image::RgbImage::new(8, 8);
    let t = HashEncoder::default().encode(&[img], 4).unwrap();
    assert_eq!(
        t[0].iter().map(|s| s.len()).collect::<Vec<_>>(),
        vec![1, 4, 9, 16]
    );
}

#[test]
fn vqvae_encoder_tokens_futures_at_scale_four() {
    // The real tokenizer (the random-weight fixture) behind the cache: 16 tokens per image at
    // scale 4, 30 for scales 1-4, ids inside the fixture's 512-entry codebook, deterministic.
    let enc = VqVaeEncoder::load(&fixture_vqvae(), &candle_core::Device::Cpu).unwrap();
    assert_eq!(enc.image_size(), 256);
    assert!(enc.describe().contains("vqvae.pth"));
    let imgs: Vec<image::RgbImage> = (0..3u8)
        .map(|k| {
            image::RgbImage::from_fn(64, 64, |x, y| {
                image::Rgb([x as u8 * 4, y as u8 * 4, k * 80])
            })
        })
        .collect();
    let t0 = std::time::Instant::now();
    let per = enc.encode(&imgs, 4).unwrap();
    eprintln!(
        "VQ-VAE fixture: {:.3} s per image",
        t0.elapsed().as_secs_f64() / 3.0
    );
    assert_eq!(per.len(), 3);
    for p in &per {
        assert_eq!(
            p.iter().map(|s| s.len()).collect::<Vec<_>>(),
            vec![1, 4, 9, 16]
        );
        assert!(p.iter().flatten().all(|&t| t < 512));
    }
    let d = tempfile::tempdir().unwrap();
    let mut cache = umcot::vcot::VarCache::open(&d.path().join("c.jsonl")).unwrap();
    let s4 = VarScales::parse("4").unwrap();
    let items: Vec<(String, &image::RgbImage)> = imgs
        .iter()
        .enumerate()
        .map(|(i, m)| (format!("h{i}"), m))
        .collect();
    assert_eq!(cache.encode_missing(&enc, &s4, &items, 2).unwrap(), 3);
    assert_eq!(cache.get("h1").unwrap(), &per[1][3]);
    assert_eq!(
        cache.encode_missing(&enc, &s4, &items, 2).unwrap(),
        0,
        "cached by hash"
    );
    let again = umcot::vcot::VarCache::open(&d.path().join("c.jsonl")).unwrap();
    assert_eq!(again.len(), 3, "the cache persists");
    // A shorter schedule: 64 px inputs, same per-scale sizes, scales beyond it refused.
    let fast = VqVaeEncoder::load_with_schedule(
        &fixture_vqvae(),
        &candle_core::Device::Cpu,
        &[1, 2, 3, 4],
    )
    .unwrap();
    assert_eq!(fast.image_size(), 64);
    assert!(fast.describe().contains("schedule [1, 2, 3, 4]"));
    let t = fast.encode(&imgs[..1], 4).unwrap();
    assert_eq!(
        t[0].iter().map(|s| s.len()).collect::<Vec<_>>(),
        vec![1, 4, 9, 16]
    );
    assert!(fast.encode(&imgs[..1], 5).is_err());
    assert!(VqVaeEncoder::load_with_schedule(
        &fixture_vqvae(),
        &candle_core::Device::Cpu,
        &[1, 2, 4]
    )
    .is_err());
}
