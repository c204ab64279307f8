//! The image side's geometry: `smart_resize`'s errors and sizes, and the vision tower's window
//! layout with its empty windows deduplicated.

use qwen25vl::preprocess::ImageProcessor;
use qwen25vl::vision::window_layout;
use qwen25vl::Config;

use crate::common;

#[test]
fn image_too_small_or_too_elongated_is_an_error() {
    let p = ImageProcessor::default();
    let e = p.smart_resize(10, 300).unwrap_err().to_string();
    assert!(e.contains("too small") && e.contains("10"), "{e}");
    let e = p.smart_resize(30, 6100).unwrap_err().to_string();
    assert!(e.contains("too elongated") && e.contains("200"), "{e}");
    assert_eq!(p.smart_resize(150, 230).unwrap(), (140, 224));
    assert_eq!(p.smart_resize(90, 150).unwrap(), (84, 140));
    // ties to even: 42/28 = 1.5 -> 2, 70/28 = 2.5 -> 2.
    assert_eq!(p.smart_resize(42, 70).unwrap().0 % 28, 0);
    assert_eq!(
        ImageProcessor {
            min_pixels: 0,
            ..p.clone()
        }
        .smart_resize(42, 70)
        .unwrap(),
        (56, 56)
    );
}

#[test]
fn window_layout_dedups_empty_windows() {
    let dir = common::upstream_tiny();
    let mut cfg = Config::from_path(&dir).unwrap().vision;
    cfg.window_size = 112;
    let l = window_layout(&[[1, 10, 16]], &cfg);
    // merged 5x8, windows 4x4: rows [4,1] x cols [4,4] (+ an empty padded column, deduplicated).
    assert_eq!(l.cu_window_seqlens, vec![0, 64, 128, 144, 160]);
    assert_eq!(l.cu_seqlens, vec![0, 160]);
    assert_eq!(&l.window_index[..5], &[0, 1, 2, 3, 8]);
    let mut sorted = l.window_index.clone();
    sorted.sort();
    assert_eq!(sorted, (0..40).collect::<Vec<_>>());
}
