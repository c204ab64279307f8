//! Pixel primitives: rectangles, clipped pixel writes and thick straight lines.
//!
//! Everything here clips against both a caller-supplied [`Rect`] and the image bounds, so
//! callers may pass coordinates far outside the image without panicking.

use image::{Rgb, RgbImage};

/// An axis-aligned pixel rectangle: columns `x..x + w`, rows `y..y + h`.
///
/// Coordinates are signed so that partially off-image rectangles can be expressed; a
/// rectangle with `w <= 0` or `h <= 0` is empty.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Rect {
    /// Left column (inclusive).
    pub x: i64,
    /// Top row (inclusive).
    pub y: i64,
    /// Width in pixels.
    pub w: i64,
    /// Height in pixels.
    pub h: i64,
}

impl Rect {
    /// A rectangle from its top-left corner and size.
    pub fn new(x: i64, y: i64, w: i64, h: i64) -> Self {
        Self { x, y, w, h }
    }

    /// The rectangle covering a whole `width x height` image.
    pub fn of_image(img: &RgbImage) -> Self {
        Self::new(0, 0, i64::from(img.width()), i64::from(img.height()))
    }

    /// One past the right-most column.
    pub fn right(&self) -> i64 {
        self.x.saturating_add(self.w)
    }

    /// One past the bottom row.
    pub fn bottom(&self) -> i64 {
        self.y.saturating_add(self.h)
    }

    /// Whether the rectangle covers no pixel.
    pub fn is_empty(&self) -> bool {
        self.w <= 0 || self.h <= 0
    }

    /// Whether pixel `(px, py)` lies inside.
    pub fn contains(&self, px: i64, py: i64) -> bool {
        px >= self.x && px < self.right() && py >= self.y && py < self.bottom()
    }

    /// The overlap of two rectangles (possibly empty).
    pub fn intersect(&self, other: &Rect) -> Rect {
        let x = self.x.max(other.x);
        let y = self.y.max(other.y);
        let r = self.right().min(other.right());
        let b = self.bottom().min(other.bottom());
        Rect::new(x, y, r.saturating_sub(x).max(0), b.saturating_sub(y).max(0))
    }

    /// The rectangle shrunk by `d` pixels on every side (never negative in size).
    pub fn inset(&self, d: i64) -> Rect {
        Rect::new(
            self.x.saturating_add(d),
            self.y.saturating_add(d),
            self.w.saturating_sub(d.saturating_mul(2)).max(0),
            self.h.saturating_sub(d.saturating_mul(2)).max(0),
        )
    }
}

/// Sets pixel `(x, y)` to `color` if it lies inside both `clip` and the image.
pub fn put(img: &mut RgbImage, x: i64, y: i64, color: Rgb<u8>, clip: &Rect) {
    if !clip.contains(x, y) {
        return;
    }
    if x < 0 || y < 0 || x >= i64::from(img.width()) || y >= i64::from(img.height()) {
        return;
    }
    // Both coordinates were just checked against u32 image bounds.
    img.put_pixel(x as u32, y as u32, color);
}

/// Fills `rect` (clipped to `clip` and the image) with `color`.
pub fn fill_rect(img: &mut RgbImage, rect: &Rect, color: Rgb<u8>, clip: &Rect) {
    let area = rect.intersect(clip).intersect(&Rect::of_image(img));
    for y in area.y..area.bottom() {
        for x in area.x..area.right() {
            img.put_pixel(x as u32, y as u32, color);
        }
    }
}

/// Draws the 1-pixel outline of `rect`, clipped to `clip`.
pub fn stroke_rect(img: &mut RgbImage, rect: &Rect, color: Rgb<u8>, clip: &Rect) {
    if rect.is_empty() {
        return;
    }
    let (r, b) = (rect.right() - 1, rect.bottom() - 1);
    fill_rect(img, &Rect::new(rect.x, rect.y, rect.w, 1), color, clip);
    fill_rect(img, &Rect::new(rect.x, b, rect.w, 1), color, clip);
    fill_rect(img, &Rect::new(rect.x, rect.y, 1, rect.h), color, clip);
    fill_rect(img, &Rect::new(r, rect.y, 1, rect.h), color, clip);
}

/// Draws a straight line from `(x0, y0)` to `(x1, y1)` with a square pen `thickness`
/// pixels wide, clipped to `clip`.
///
/// The endpoints are first clamped into `clip` (grown by the pen size), which bounds the
/// work done for wildly out-of-range coordinates.
pub fn draw_line(
    img: &mut RgbImage,
    (x0, y0): (i64, i64),
    (x1, y1): (i64, i64),
    thickness: u32,
    color: Rgb<u8>,
    clip: &Rect,
) {
    if clip.is_empty() {
        return;
    }
    let t = i64::from(thickness.max(1));
    let clamp_x = |x: i64| x.clamp(clip.x - t, clip.right() + t);
    let clamp_y = |y: i64| y.clamp(clip.y - t, clip.bottom() + t);
    let (mut x, mut y) = (clamp_x(x0), clamp_y(y0));
    let (x1, y1) = (clamp_x(x1), clamp_y(y1));
    // The pen covers offsets lo..=hi around each point of the centre line.
    let lo = -(t - 1) / 2;
    let hi = t / 2;
    let stamp = |img: &mut RgbImage, cx: i64, cy: i64| {
        for dy in lo..=hi {
            for dx in lo..=hi {
                put(img, cx + dx, cy + dy, color, clip);
            }
        }
    };
    // Bresenham over all octants.
    let dx = (x1 - x).abs();
    let dy = -(y1 - y).abs();
    let sx = if x < x1 { 1 } else { -1 };
    let sy = if y < y1 { 1 } else { -1 };
    let mut err = dx + dy;
    loop {
        stamp(img, x, y);
        if x == x1 && y == y1 {
            break;
        }
        let e2 = 2 * err;
        if e2 >= dy {
            err += dy;
            x += sx;
        }
        if e2 <= dx {
            err += dx;
            y += sy;
        }
    }
}

/// Rounds an axis-space pixel coordinate to a column/row index inside `lo..=hi`.
///
/// `NaN` maps to `lo`; infinities saturate. This is what keeps line drawing bounded.
pub fn to_pixel(v: f64, lo: i64, hi: i64) -> i64 {
    if v.is_nan() {
        return lo;
    }
    v.round().clamp(lo as f64, hi as f64) as i64
}

#[cfg(test)]
mod tests {
    use super::*;

    const BLACK: Rgb<u8> = Rgb([0, 0, 0]);

    fn count(img: &RgbImage, c: Rgb<u8>) -> usize {
        img.pixels().filter(|p| **p == c).count()
    }

    #[test]
    fn rect_intersection_and_inset() {
        let a = Rect::new(0, 0, 10, 10);
        let b = Rect::new(5, -5, 10, 10);
        assert_eq!(a.intersect(&b), Rect::new(5, 0, 5, 5));
        assert!(a.intersect(&Rect::new(20, 20, 3, 3)).is_empty());
        assert_eq!(a.inset(2), Rect::new(2, 2, 6, 6));
        assert!(a.inset(6).is_empty());
    }

    #[test]
    fn horizontal_line_has_requested_thickness() {
        let mut img = RgbImage::from_pixel(20, 20, Rgb([255, 255, 255]));
        let clip = Rect::of_image(&img);
        draw_line(&mut img, (2, 10), (17, 10), 2, BLACK, &clip);
        // The 2-px pen covers columns 2..=18 and rows 10..=11.
        assert_eq!(count(&img, BLACK), 17 * 2);
        for x in 2..=17 {
            assert_eq!(*img.get_pixel(x, 10), BLACK);
            assert_eq!(*img.get_pixel(x, 11), BLACK);
        }
    }

    #[test]
    fn far_out_of_range_lines_are_clipped_without_panicking() {
        let mut img = RgbImage::from_pixel(16, 16, Rgb([255, 255, 255]));
        let clip = Rect::new(4, 4, 8, 8);
        draw_line(
            &mut img,
            (i64::MIN / 2, -5),
            (i64::MAX / 2, 7),
            3,
            BLACK,
            &clip,
        );
        for (x, y, p) in img.enumerate_pixels() {
            if *p == BLACK {
                assert!(clip.contains(i64::from(x), i64::from(y)));
            }
        }
        assert!(count(&img, BLACK) > 0);
        assert_eq!(to_pixel(f64::NAN, 3, 9), 3);
        assert_eq!(to_pixel(f64::INFINITY, 3, 9), 9);
        assert_eq!(to_pixel(5.4, 3, 9), 5);
    }
}
