//! Images as data URIs: the three views of a step side by side as one small JPEG, maps as PNG.

use anyhow::Context;
use base64::Engine;
use image::{imageops::FilterType, Rgb, RgbImage};
use lhvln::Views;

/// Gap in pixels between the views of a strip.
const GAP: u32 = 2;

/// `[left | front | right]` at `side x side` pixels each (resized when the views differ), with a
/// white gap between them.
pub fn strip(views: &Views, side: u32) -> RgbImage {
    let mut out = RgbImage::from_pixel(3 * side + 2 * GAP, side, Rgb([255, 255, 255]));
    for (k, v) in [&views.left, &views.front, &views.right]
        .into_iter()
        .enumerate()
    {
        let v = fit(v, side);
        image::imageops::replace(&mut out, &v, (k as u32 * (side + GAP)) as i64, 0);
    }
    out
}

/// `img` resized to `side x side` (a copy when it already is).
pub fn fit(img: &RgbImage, side: u32) -> RgbImage {
    if img.width() == side && img.height() == side {
        img.clone()
    } else {
        image::imageops::resize(img, side, side, FilterType::Triangle)
    }
}

/// `img` as a `data:image/jpeg;base64,...` URI at `quality` (1-100).
pub fn jpeg_uri(img: &RgbImage, quality: u8) -> anyhow::Result<String> {
    let mut bytes = Vec::new();
    image::codecs::jpeg::JpegEncoder::new_with_quality(&mut bytes, quality)
        .encode_image(img)
        .with_context(|| format!("encoding a {}x{} JPEG", img.width(), img.height()))?;
    Ok(uri("image/jpeg", &bytes))
}

/// `img` as a `data:image/png;base64,...` URI.
pub fn png_uri(img: &RgbImage) -> anyhow::Result<String> {
    let mut bytes = Vec::new();
    img.write_to(
        &mut std::io::Cursor::new(&mut bytes),
        image::ImageFormat::Png,
    )
    .with_context(|| format!("encoding a {}x{} PNG", img.width(), img.height()))?;
    Ok(uri("image/png", &bytes))
}

fn uri(mime: &str, bytes: &[u8]) -> String {
    format!(
        "data:{mime};base64,{}",
        base64::engine::general_purpose::STANDARD.encode(bytes)
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn strip_places_the_three_views_and_encodes() {
        let v = |c: u8| RgbImage::from_pixel(8, 8, Rgb([c, c, c]));
        let views = Views {
            left: v(10),
            front: v(100),
            right: v(200),
        };
        let s = strip(&views, 4);
        assert_eq!(s.dimensions(), (3 * 4 + 2 * GAP, 4));
        assert_eq!(s.get_pixel(0, 0).0, [10; 3]);
        assert_eq!(s.get_pixel(4 + GAP, 0).0, [100; 3]);
        assert_eq!(s.get_pixel(2 * (4 + GAP), 3).0, [200; 3]);
        assert!(jpeg_uri(&s, 70)
            .unwrap()
            .starts_with("data:image/jpeg;base64,"));
        assert!(png_uri(&s).unwrap().starts_with("data:image/png;base64,"));
    }
}
