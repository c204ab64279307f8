//! An embedded 5x7 bitmap font for printable ASCII (32..=126), drawn at an integer scale.
//!
//! Each glyph is seven rows of five bits; bit 4 is the left-most column. Characters outside
//! the printable range are drawn as `?`. Text is clipped to a rectangle, so any string at
//! any position can be drawn without panicking.

use image::{Rgb, RgbImage};

use crate::raster::{fill_rect, Rect};

/// Glyph width in font pixels.
pub const GLYPH_W: u32 = 5;
/// Glyph height in font pixels.
pub const GLYPH_H: u32 = 7;
/// Horizontal advance per character in font pixels (glyph plus one column of spacing).
pub const ADVANCE: u32 = GLYPH_W + 1;

/// First character in the table (space).
const FIRST: u32 = 32;
/// Last character in the table (`~`).
const LAST: u32 = 126;

/// Glyph rows for characters 32..=126, in order.
#[rustfmt::skip]
const GLYPHS: [[u8; 7]; 95] = [
    [0b00000, 0b00000, 0b00000, 0b00000, 0b00000, 0b00000, 0b00000], // ' '
    [0b00100, 0b00100, 0b00100, 0b00100, 0b00100, 0b00000, 0b00100], // '!'
    [0b01010, 0b01010, 0b01010, 0b00000, 0b00000, 0b00000, 0b00000], // '"'
    [0b01010, 0b01010, 0b11111, 0b01010, 0b11111, 0b01010, 0b01010], // '#'
    [0b00100, 0b01111, 0b10100, 0b01110, 0b00101, 0b11110, 0b00100], // '$'
    [0b11000, 0b11001, 0b00010, 0b00100, 0b01000, 0b10011, 0b00011], // '%'
    [0b01100, 0b10010, 0b10100, 0b01000, 0b10101, 0b10010, 0b01101], // '&'
    [0b00100, 0b00100, 0b01000, 0b00000, 0b00000, 0b00000, 0b00000], // '\''
    [0b00010, 0b00100, 0b01000, 0b01000, 0b01000, 0b00100, 0b00010], // '('
    [0b01000, 0b00100, 0b00010, 0b00010, 0b00010, 0b00100, 0b01000], // ')'
    [0b00000, 0b00100, 0b10101, 0b01110, 0b10101, 0b00100, 0b00000], // '*'
    [0b00000, 0b00100, 0b00100, 0b11111, 0b00100, 0b00100, 0b00000], // '+'
    [0b00000, 0b00000, 0b00000, 0b00000, 0b01100, 0b00100, 0b01000], // ','
    [0b00000, 0b00000, 0b00000, 0b11111, 0b00000, 0b00000, 0b00000], // '-'
    [0b00000, 0b00000, 0b00000, 0b00000, 0b00000, 0b01100, 0b01100], // '.'
    [0b00000, 0b00001, 0b00010, 0b00100, 0b01000, 0b10000, 0b00000], // '/'
    [0b01110, 0b10001, 0b10011, 0b10101, 0b11001, 0b10001, 0b01110], // '0'
    [0b00100, 0b01100, 0b00100, 0b00100, 0b00100, 0b00100, 0b01110], // '1'
    [0b01110, 0b10001, 0b00001, 0b00010, 0b00100, 0b01000, 0b11111], // '2'
    [0b11111, 0b00010, 0b00100, 0b00010, 0b00001, 0b10001, 0b01110], // '3'
    [0b00010, 0b00110, 0b01010, 0b10010, 0b11111, 0b00010, 0b00010], // '4'
    [0b11111, 0b10000, 0b11110, 0b00001, 0b00001, 0b10001, 0b01110], // '5'
    [0b00110, 0b01000, 0b10000, 0b11110, 0b10001, 0b10001, 0b01110], // '6'
    [0b11111, 0b00001, 0b00010, 0b00100, 0b01000, 0b01000, 0b01000], // '7'
    [0b01110, 0b10001, 0b10001, 0b01110, 0b10001, 0b10001, 0b01110], // '8'
    [0b01110, 0b10001, 0b10001, 0b01111, 0b00001, 0b00010, 0b01100], // '9'
    [0b00000, 0b01100, 0b01100, 0b00000, 0b01100, 0b01100, 0b00000], // ':'
    [0b00000, 0b01100, 0b01100, 0b00000, 0b01100, 0b00100, 0b01000], // ';'
    [0b00010, 0b00100, 0b01000, 0b10000, 0b01000, 0b00100, 0b00010], // '<'
    [0b00000, 0b00000, 0b11111, 0b00000, 0b11111, 0b00000, 0b00000], // '='
    [0b01000, 0b00100, 0b00010, 0b00001, 0b00010, 0b00100, 0b01000], // '>'
    [0b01110, 0b10001, 0b00001, 0b00010, 0b00100, 0b00000, 0b00100], // '?'
    [0b01110, 0b10001, 0b00001, 0b01101, 0b10101, 0b10101, 0b01110], // '@'
    [0b01110, 0b10001, 0b10001, 0b11111, 0b10001, 0b10001, 0b10001], // 'A'
    [0b11110, 0b10001, 0b10001, 0b11110, 0b10001, 0b10001, 0b11110], // 'B'
    [0b01110, 0b10001, 0b10000, 0b10000, 0b10000, 0b10001, 0b01110], // 'C'
    [0b11100, 0b10010, 0b10001, 0b10001, 0b10001, 0b10010, 0b11100], // 'D'
    [0b11111, 0b10000, 0b10000, 0b11110, 0b10000, 0b10000, 0b11111], // 'E'
    [0b11111, 0b10000, 0b10000, 0b11110, 0b10000, 0b10000, 0b10000], // 'F'
    [0b01110, 0b10001, 0b10000, 0b10111, 0b10001, 0b10001, 0b01111], // 'G'
    [0b10001, 0b10001, 0b10001, 0b11111, 0b10001, 0b10001, 0b10001], // 'H'
    [0b01110, 0b00100, 0b00100, 0b00100, 0b00100, 0b00100, 0b01110], // 'I'
    [0b00111, 0b00010, 0b00010, 0b00010, 0b00010, 0b10010, 0b01100], // 'J'
    [0b10001, 0b10010, 0b10100, 0b11000, 0b10100, 0b10010, 0b10001], // 'K'
    [0b10000, 0b10000, 0b10000, 0b10000, 0b10000, 0b10000, 0b11111], // 'L'
    [0b10001, 0b11011, 0b10101, 0b10101, 0b10001, 0b10001, 0b10001], // 'M'
    [0b10001, 0b10001, 0b11001, 0b10101, 0b10011, 0b10001, 0b10001], // 'N'
    [0b01110, 0b10001, 0b10001, 0b10001, 0b10001, 0b10001, 0b01110], // 'O'
    [0b11110, 0b10001, 0b10001, 0b11110, 0b10000, 0b10000, 0b10000], // 'P'
    [0b01110, 0b10001, 0b10001, 0b10001, 0b10101, 0b10010, 0b01101], // 'Q'
    [0b11110, 0b10001, 0b10001, 0b11110, 0b10100, 0b10010, 0b10001], // 'R'
    [0b01111, 0b10000, 0b10000, 0b01110, 0b00001, 0b00001, 0b11110], // 'S'
    [0b11111, 0b00100, 0b00100, 0b00100, 0b00100, 0b00100, 0b00100], // 'T'
    [0b10001, 0b10001, 0b10001, 0b10001, 0b10001, 0b10001, 0b01110], // 'U'
    [0b10001, 0b10001, 0b10001, 0b10001, 0b10001, 0b01010, 0b00100], // 'V'
    [0b10001, 0b10001, 0b10001, 0b10101, 0b10101, 0b10101, 0b01010], // 'W'
    [0b10001, 0b10001, 0b01010, 0b00100, 0b01010, 0b10001, 0b10001], // 'X'
    [0b10001, 0b10001, 0b10001, 0b01010, 0b00100, 0b00100, 0b00100], // 'Y'
    [0b11111, 0b00001, 0b00010, 0b00100, 0b01000, 0b10000, 0b11111], // 'Z'
    [0b01110, 0b01000, 0b01000, 0b01000, 0b01000, 0b01000, 0b01110], // '['
    [0b00000, 0b10000, 0b01000, 0b00100, 0b00010, 0b00001, 0b00000], // '\\'
    [0b01110, 0b00010, 0b00010, 0b00010, 0b00010, 0b00010, 0b01110], // ']'
    [0b00100, 0b01010, 0b10001, 0b00000, 0b00000, 0b00000, 0b00000], // '^'
    [0b00000, 0b00000, 0b00000, 0b00000, 0b00000, 0b00000, 0b11111], // '_'
    [0b01000, 0b00100, 0b00010, 0b00000, 0b00000, 0b00000, 0b00000], // '`'
    [0b00000, 0b00000, 0b01110, 0b00001, 0b01111, 0b10001, 0b01111], // 'a'
    [0b10000, 0b10000, 0b10110, 0b11001, 0b10001, 0b10001, 0b11110], // 'b'
    [0b00000, 0b00000, 0b01110, 0b10000, 0b10000, 0b10001, 0b01110], // 'c'
    [0b00001, 0b00001, 0b01101, 0b10011, 0b10001, 0b10001, 0b01111], // 'd'
    [0b00000, 0b00000, 0b01110, 0b10001, 0b11111, 0b10000, 0b01110], // 'e'
    [0b00110, 0b01001, 0b01000, 0b11100, 0b01000, 0b01000, 0b01000], // 'f'
    [0b00000, 0b00000, 0b01111, 0b10001, 0b01111, 0b00001, 0b01110], // 'g'
    [0b10000, 0b10000, 0b10110, 0b11001, 0b10001, 0b10001, 0b10001], // 'h'
    [0b00100, 0b00000, 0b01100, 0b00100, 0b00100, 0b00100, 0b01110], // 'i'
    [0b00010, 0b00000, 0b00110, 0b00010, 0b00010, 0b10010, 0b01100], // 'j'
    [0b10000, 0b10000, 0b10010, 0b10100, 0b11000, 0b10100, 0b10010], // 'k'
    [0b01100, 0b00100, 0b00100, 0b00100, 0b00100, 0b00100, 0b01110], // 'l'
    [0b00000, 0b00000, 0b11010, 0b10101, 0b10101, 0b10001, 0b10001], // 'm'
    [0b00000, 0b00000, 0b10110, 0b11001, 0b10001, 0b10001, 0b10001], // 'n'
    [0b00000, 0b00000, 0b01110, 0b10001, 0b10001, 0b10001, 0b01110], // 'o'
    [0b00000, 0b00000, 0b11110, 0b10001, 0b11110, 0b10000, 0b10000], // 'p'
    [0b00000, 0b00000, 0b01101, 0b10011, 0b01111, 0b00001, 0b00001], // 'q'
    [0b00000, 0b00000, 0b10110, 0b11001, 0b10000, 0b10000, 0b10000], // 'r'
    [0b00000, 0b00000, 0b01110, 0b10000, 0b01110, 0b00001, 0b11110], // 's'
    [0b01000, 0b01000, 0b11100, 0b01000, 0b01000, 0b01001, 0b00110], // 't'
    [0b00000, 0b00000, 0b10001, 0b10001, 0b10001, 0b10011, 0b01101], // 'u'
    [0b00000, 0b00000, 0b10001, 0b10001, 0b10001, 0b01010, 0b00100], // 'v'
    [0b00000, 0b00000, 0b10001, 0b10001, 0b10101, 0b10101, 0b01010], // 'w'
    [0b00000, 0b00000, 0b10001, 0b01010, 0b00100, 0b01010, 0b10001], // 'x'
    [0b00000, 0b00000, 0b10001, 0b10001, 0b01111, 0b00001, 0b01110], // 'y'
    [0b00000, 0b00000, 0b11111, 0b00010, 0b00100, 0b01000, 0b11111], // 'z'
    [0b00010, 0b00100, 0b00100, 0b01000, 0b00100, 0b00100, 0b00010], // '{'
    [0b00100, 0b00100, 0b00100, 0b00100, 0b00100, 0b00100, 0b00100], // '|'
    [0b01000, 0b00100, 0b00100, 0b00010, 0b00100, 0b00100, 0b01000], // '}'
    [0b00000, 0b00000, 0b01000, 0b10101, 0b00010, 0b00000, 0b00000], // '~'
];

/// The seven 5-bit rows of `c`'s glyph (bit 4 = left column); non-printable or non-ASCII
/// characters map to the `?` glyph.
pub fn glyph(c: char) -> &'static [u8; 7] {
    let code = u32::from(c);
    let code = if (FIRST..=LAST).contains(&code) {
        code
    } else {
        u32::from('?')
    };
    &GLYPHS[(code - FIRST) as usize]
}

/// Whether font pixel `(col, row)` of `c`'s glyph is set; out-of-glyph positions are unset.
pub fn glyph_pixel(c: char, col: u32, row: u32) -> bool {
    if col >= GLYPH_W || row >= GLYPH_H {
        return false;
    }
    glyph(c)[row as usize] & (1 << (GLYPH_W - 1 - col)) != 0
}

/// Width in image pixels of `text` drawn at `scale` (no trailing spacing column).
pub fn text_width(text: &str, scale: u32) -> i64 {
    let n = text.chars().count() as i64;
    if n == 0 {
        return 0;
    }
    (n * i64::from(ADVANCE) - 1) * i64::from(scale.max(1))
}

/// Height in image pixels of one line of text drawn at `scale`.
pub fn text_height(scale: u32) -> i64 {
    i64::from(GLYPH_H) * i64::from(scale.max(1))
}

/// Draws `text` left to right with its top-left corner at `(x, y)`, each font pixel a
/// `scale x scale` block, clipped to `clip` (and the image).
pub fn draw_text(
    img: &mut RgbImage,
    x: i64,
    y: i64,
    text: &str,
    scale: u32,
    color: Rgb<u8>,
    clip: &Rect,
) {
    let s = i64::from(scale.max(1));
    let adv = i64::from(ADVANCE) * s;
    let visible = clip.intersect(&Rect::of_image(img));
    for (i, c) in text.chars().enumerate() {
        let gx = x.saturating_add((i as i64).saturating_mul(adv));
        if gx >= visible.right() {
            break;
        }
        if gx.saturating_add(adv) <= visible.x {
            continue;
        }
        for row in 0..GLYPH_H {
            for col in 0..GLYPH_W {
                if glyph_pixel(c, col, row) {
                    let block = Rect::new(
                        gx + i64::from(col) * s,
                        y.saturating_add(i64::from(row) * s),
                        s,
                        s,
                    );
                    fill_rect(img, &block, color, &visible);
                }
            }
        }
    }
}

/// Draws `text` rotated a quarter turn anticlockwise (reading bottom to top), with the
/// bottom-left corner of its first glyph at `(x, y_bottom)`; it occupies columns
/// `x..x + text_height(scale)` and rows up to `y_bottom`, clipped to `clip`.
pub fn draw_text_vertical(
    img: &mut RgbImage,
    x: i64,
    y_bottom: i64,
    text: &str,
    scale: u32,
    color: Rgb<u8>,
    clip: &Rect,
) {
    let s = i64::from(scale.max(1));
    let adv = i64::from(ADVANCE) * s;
    let visible = clip.intersect(&Rect::of_image(img));
    for (i, c) in text.chars().enumerate() {
        // Bottom row (exclusive) of this glyph's cell along the text direction.
        let cell_bottom = y_bottom.saturating_sub((i as i64).saturating_mul(adv));
        if cell_bottom <= visible.y {
            break;
        }
        if cell_bottom.saturating_sub(adv) >= visible.bottom() {
            continue;
        }
        for row in 0..GLYPH_H {
            for col in 0..GLYPH_W {
                if glyph_pixel(c, col, row) {
                    // Rotating anticlockwise: glyph column -> upward, glyph row -> rightward.
                    let px = x.saturating_add(i64::from(row) * s);
                    let py = cell_bottom - (i64::from(col) + 1) * s;
                    fill_rect(img, &Rect::new(px, py, s, s), color, &visible);
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const INK: Rgb<u8> = Rgb([0, 0, 0]);
    const PAPER: Rgb<u8> = Rgb([255, 255, 255]);

    fn ink_pixels(img: &RgbImage) -> Vec<(u32, u32)> {
        img.enumerate_pixels()
            .filter(|(_, _, p)| **p == INK)
            .map(|(x, y, _)| (x, y))
            .collect()
    }

    fn render_str(text: &str, scale: u32) -> RgbImage {
        let mut img = RgbImage::from_pixel(64, 16, PAPER);
        let clip = Rect::of_image(&img);
        draw_text(&mut img, 1, 1, text, scale, INK, &clip);
        img
    }

    #[test]
    fn every_printable_glyph_is_distinct_and_fits_five_columns() {
        let chars: Vec<char> = (32u8..=126).map(char::from).collect();
        assert_eq!(chars.len(), GLYPHS.len());
        for (i, &a) in chars.iter().enumerate() {
            assert!(glyph(a).iter().all(|row| *row < 32), "{a:?} wider than 5");
            let lit = glyph(a).iter().map(|r| r.count_ones()).sum::<u32>();
            if a == ' ' {
                assert_eq!(lit, 0);
            } else {
                assert!(lit > 0, "{a:?} is blank");
            }
            for &b in &chars[i + 1..] {
                assert_ne!(glyph(a), glyph(b), "{a:?} and {b:?} share a glyph");
            }
        }
    }

    #[test]
    fn glyph_bits_read_left_to_right() {
        // 'L' is a left bar with a full bottom row.
        for row in 0..GLYPH_H {
            assert!(glyph_pixel('L', 0, row));
            assert!(!glyph_pixel('L', 4, row) || row == GLYPH_H - 1);
        }
        assert!((0..GLYPH_W).all(|c| glyph_pixel('L', c, GLYPH_H - 1)));
        assert!(!glyph_pixel('L', GLYPH_W, 0));
    }

    #[test]
    fn drawn_text_differs_between_characters_and_scales() {
        let a = ink_pixels(&render_str("A", 1));
        let b = ink_pixels(&render_str("B", 1));
        assert!(!a.is_empty() && !b.is_empty());
        assert_ne!(a, b);
        let lit_a = glyph('A').iter().map(|r| r.count_ones()).sum::<u32>() as usize;
        assert_eq!(a.len(), lit_a);
        assert_eq!(ink_pixels(&render_str("A", 2)).len(), lit_a * 4);
    }

    #[test]
    fn unknown_characters_fall_back_to_question_mark() {
        assert_eq!(glyph('\u{e9}'), glyph('?'));
        assert_eq!(glyph('\n'), glyph('?'));
        assert_eq!(glyph('\u{7f}'), glyph('?'));
    }

    #[test]
    fn text_metrics() {
        assert_eq!(text_width("", 3), 0);
        assert_eq!(text_width("a", 1), 5);
        assert_eq!(text_width("ab", 2), 22);
        assert_eq!(text_height(3), 21);
    }

    #[test]
    fn text_is_clipped_and_never_panics() {
        let mut img = RgbImage::from_pixel(20, 10, PAPER);
        let clip = Rect::new(2, 2, 10, 5);
        let long = "W".repeat(10_000);
        draw_text(&mut img, -7, -3, &long, 2, INK, &clip);
        draw_text(&mut img, i64::MAX - 3, i64::MIN + 3, &long, 4, INK, &clip);
        draw_text_vertical(&mut img, 3, 9, &long, 1, INK, &clip);
        draw_text_vertical(&mut img, i64::MIN, i64::MAX, &long, 1, INK, &clip);
        let ink = ink_pixels(&img);
        assert!(!ink.is_empty());
        for (x, y) in ink {
            assert!(clip.contains(i64::from(x), i64::from(y)), "({x},{y})");
        }
    }

    #[test]
    fn vertical_text_reads_bottom_to_top() {
        let mut img = RgbImage::from_pixel(10, 20, PAPER);
        let clip = Rect::of_image(&img);
        draw_text_vertical(&mut img, 1, 19, "L", 1, INK, &clip);
        // The bar of 'L' (left column) becomes the bottom row of the rotated glyph,
        // spanning the glyph's height horizontally.
        for x in 1..1 + GLYPH_H {
            assert_eq!(*img.get_pixel(x, 18), INK, "x={x}");
        }
        assert_eq!(ink_pixels(&img).len(), 11);
    }
}
