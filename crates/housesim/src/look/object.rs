//! The objects' appearance: a colour, a second colour, a top colour and a side pattern per
//! category (hand-picked for common ones, hashed from the name otherwise).

use super::{hsv, scale, Rgb};
use crate::catalog::fnv1a;

/// Surface pattern of an object category.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ObjPattern {
    /// One colour.
    Solid,
    /// Horizontal stripes.
    HStripes,
    /// Vertical stripes.
    VStripes,
    /// Checkerboard.
    Checker,
    /// A framed panel (outer rim in the second colour).
    Framed,
}

/// The look of an object category.
#[derive(Debug, Clone, Copy)]
pub struct ObjLook {
    /// Main colour.
    pub color: Rgb,
    /// Second colour of the pattern.
    pub color2: Rgb,
    /// Colour of the top face.
    pub top: Rgb,
    /// Side pattern.
    pub pattern: ObjPattern,
}

/// Hand-picked base colours for common categories; others are hashed from the name.
fn base_color(category: &str) -> Option<Rgb> {
    Some(match category {
        "bed" => [236, 236, 250],
        "couch" | "sofa" => [70, 90, 160],
        "armchair" | "sofa chair" => [150, 40, 60],
        "table" | "dining table" | "dinner table" | "coffee table" => [120, 74, 40],
        "desk" | "computer desk" => [60, 60, 66],
        "toilet" | "sink" | "washbasin" | "bathtub" => [250, 250, 250],
        "refrigerator" | "washing machine" | "dishwasher" => [214, 220, 226],
        "plant" | "decorative plant" | "flowerpot" => [40, 150, 50],
        "tv" | "monitor" => [20, 20, 24],
        "mirror" => [190, 214, 230],
        "towel" => [250, 120, 160],
        "book" => [200, 40, 40],
        "lamp" => [250, 230, 120],
        "pool table" => [20, 120, 50],
        "fireplace" => [120, 60, 50],
        "wardrobe" => [150, 100, 60],
        "rug" | "carpet" => [150, 40, 40],
        _ => return None,
    })
}

/// The look of a category (deterministic in the name).
pub fn object_look(category: &str) -> ObjLook {
    let h = fnv1a(category);
    let color = base_color(category).unwrap_or_else(|| {
        let hue = (h % 360) as f64;
        let sat = 0.55 + ((h >> 10) % 40) as f64 / 100.0;
        let val = 0.55 + ((h >> 17) % 40) as f64 / 100.0;
        hsv(hue, sat, val)
    });
    let pattern = match (h >> 24) % 6 {
        0 | 1 => ObjPattern::Solid,
        2 => ObjPattern::HStripes,
        3 => ObjPattern::VStripes,
        4 => ObjPattern::Checker,
        _ => ObjPattern::Framed,
    };
    let pattern = match category {
        "tv" | "monitor" | "mirror" | "picture" | "painting" => ObjPattern::Framed,
        "bed" | "rug" | "carpet" => ObjPattern::HStripes,
        "book" | "couch" | "sofa" => ObjPattern::VStripes,
        _ => pattern,
    };
    let color2 = match pattern {
        ObjPattern::Framed => scale(color, 0.45),
        _ => {
            let hue2 = ((h >> 32) % 360) as f64;
            hsv(hue2, 0.5, 0.9)
        }
    };
    ObjLook {
        color,
        color2,
        top: scale(color, 1.2),
        pattern,
    }
}

impl ObjLook {
    /// Side colour at face coordinates `u` (metres along the face) and `v` in [0, 1] (height).
    #[inline]
    pub fn side(&self, u: f64, v: f64) -> Rgb {
        match self.pattern {
            ObjPattern::Solid => self.color,
            ObjPattern::HStripes => {
                if ((v * 6.0) as i32) % 2 == 0 {
                    self.color
                } else {
                    self.color2
                }
            }
            ObjPattern::VStripes => {
                if ((u * 10.0).floor() as i64).rem_euclid(2) == 0 {
                    self.color
                } else {
                    self.color2
                }
            }
            ObjPattern::Checker => {
                let a = (u * 8.0).floor() as i64 + (v * 4.0) as i64;
                if a.rem_euclid(2) == 0 {
                    self.color
                } else {
                    self.color2
                }
            }
            ObjPattern::Framed => {
                if !(0.12..=0.88).contains(&v) {
                    self.color2
                } else {
                    self.color
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn looks_are_deterministic() {
        let a = object_look("vacuum cleaner");
        let b = object_look("vacuum cleaner");
        assert_eq!(a.color, b.color);
        assert_ne!(object_look("towel").color, object_look("bed").color);
    }
}
