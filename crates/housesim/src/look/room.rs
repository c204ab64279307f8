//! The rooms' appearance: the hand-designed style of each benchmark room type (a hashed one for
//! other labels) and its precomputed wall and floor textures.

use super::{hsv, jitter, noise, scale, Rgb, Texture, TEX};
use crate::catalog::fnv1a;

/// Floor patterns.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FloorPattern {
    /// Wooden planks with staggered joints.
    Planks,
    /// Two-colour checkerboard tiles.
    Checker,
    /// Small square tiles with grout lines.
    SmallTiles,
    /// Large tiles with thin grout.
    LargeTiles,
    /// Speckled carpet.
    Carpet,
    /// Concrete with speckles and expansion joints.
    Concrete,
}

/// Wall patterns (the texture's v axis spans floor to ceiling).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum WallPattern {
    /// Plain paint with faint noise.
    Plain,
    /// Vertical wallpaper stripes.
    Stripes,
    /// Dotted wallpaper.
    Dots,
    /// Ceramic tiles up to the ceiling.
    Tiles,
    /// A darker wooden wainscot below a chair rail.
    Wainscot,
    /// Bricks.
    Bricks,
    /// Broad horizontal bands.
    Bands,
}

/// The style of one room type.
#[derive(Debug, Clone, Copy)]
pub struct RoomStyle {
    /// Main wall colour.
    pub wall: Rgb,
    /// Secondary wall colour (stripes, dots, grout, wainscot).
    pub wall2: Rgb,
    /// Wall pattern.
    pub wall_pattern: WallPattern,
    /// Main floor colour.
    pub floor: Rgb,
    /// Secondary floor colour.
    pub floor2: Rgb,
    /// Floor pattern.
    pub floor_pattern: FloorPattern,
}

/// The hand-designed style of each benchmark room type; unknown labels get a hashed style.
pub fn room_style(label: &str) -> RoomStyle {
    use FloorPattern as F;
    use WallPattern as W;
    let s = |wall, wall2, wp, floor, floor2, fp| RoomStyle {
        wall,
        wall2,
        wall_pattern: wp,
        floor,
        floor2,
        floor_pattern: fp,
    };
    match label {
        "Living room" => s(
            [226, 206, 170],
            [206, 182, 140],
            W::Stripes,
            [168, 112, 62],
            [128, 80, 40],
            F::Planks,
        ),
        "Dining room" => s(
            [176, 58, 52],
            [112, 62, 34],
            W::Wainscot,
            [96, 58, 34],
            [70, 40, 22],
            F::Planks,
        ),
        "Office" => s(
            [150, 170, 196],
            [120, 138, 164],
            W::Plain,
            [92, 96, 108],
            [74, 78, 90],
            F::Carpet,
        ),
        "Kitchen" => s(
            [240, 240, 232],
            [150, 170, 180],
            W::Tiles,
            [236, 236, 236],
            [40, 40, 46],
            F::Checker,
        ),
        "Bedroom" => s(
            [206, 176, 220],
            [238, 214, 240],
            W::Dots,
            [220, 196, 160],
            [196, 170, 136],
            F::Carpet,
        ),
        "Bathroom" => s(
            [110, 196, 204],
            [228, 246, 248],
            W::Tiles,
            [232, 236, 240],
            [80, 120, 170],
            F::SmallTiles,
        ),
        "Hall" => s(
            [236, 222, 140],
            [180, 150, 80],
            W::Bands,
            [186, 92, 56],
            [150, 70, 40],
            F::LargeTiles,
        ),
        "Laundry room" => s(
            [170, 214, 150],
            [140, 186, 120],
            W::Plain,
            [150, 150, 150],
            [120, 120, 120],
            F::Concrete,
        ),
        "Garage" => s(
            [150, 150, 146],
            [110, 110, 106],
            W::Bricks,
            [96, 96, 98],
            [70, 70, 74],
            F::Concrete,
        ),
        "Rec room" => s(
            [232, 136, 52],
            [200, 96, 30],
            W::Stripes,
            [40, 124, 70],
            [28, 96, 52],
            F::Carpet,
        ),
        _ => {
            let h = fnv1a(label);
            let wall = hsv((h % 360) as f64, 0.35, 0.8);
            let floor = hsv(((h >> 9) % 360) as f64, 0.4, 0.5);
            s(
                wall,
                scale(wall, 0.8),
                W::Plain,
                floor,
                scale(floor, 0.8),
                F::LargeTiles,
            )
        }
    }
}

/// The floor texture of a style (tile repeats every 2 m).
pub fn floor_texture(st: &RoomStyle) -> Texture {
    let (a, b) = (st.floor, st.floor2);
    match st.floor_pattern {
        FloorPattern::Planks => Texture::from_fn(|u, v| {
            // Planks 8 texels (25 cm) wide along u, joints staggered per plank.
            let plank = u / 8;
            let off = (plank * 23) % TEX;
            let along = (v + off) % TEX;
            if u % 8 == 0 || along.is_multiple_of(32) {
                b
            } else {
                let grain = ((along as f64 * 0.7 + plank as f64 * 1.3).sin() * 0.5 + 0.5) * 0.25;
                jitter(scale(a, 0.9 + grain), noise(plank, along / 4, 7), 0.12)
            }
        }),
        FloorPattern::Checker => Texture::from_fn(|u, v| {
            if ((u / 16) + (v / 16)) % 2 == 0 {
                jitter(a, noise(u, v, 3), 0.05)
            } else {
                jitter(b, noise(u, v, 3), 0.1)
            }
        }),
        FloorPattern::SmallTiles => Texture::from_fn(|u, v| {
            if u % 8 == 0 || v % 8 == 0 {
                b
            } else {
                jitter(a, noise(u / 8, v / 8, 5), 0.08)
            }
        }),
        FloorPattern::LargeTiles => Texture::from_fn(|u, v| {
            if u % 32 == 0 || v % 32 == 0 {
                scale(b, 0.7)
            } else {
                jitter(
                    if ((u / 32) + (v / 32)) % 2 == 0 { a } else { b },
                    noise(u, v, 11),
                    0.1,
                )
            }
        }),
        FloorPattern::Carpet => Texture::from_fn(|u, v| {
            let n = noise(u, v, 13);
            if n > 0.8 {
                b
            } else {
                jitter(a, n, 0.15)
            }
        }),
        FloorPattern::Concrete => Texture::from_fn(|u, v| {
            if u == 0 || v == 0 {
                scale(b, 0.8)
            } else {
                let n = noise(u, v, 17);
                if n > 0.93 {
                    b
                } else {
                    jitter(a, noise(u / 4, v / 4, 19), 0.1)
                }
            }
        }),
    }
}

/// The wall texture of a style: u along the wall (2 m repeat), v from the floor (texel 0) to the
/// ceiling (texel `TEX - 1`).
pub fn wall_texture(st: &RoomStyle) -> Texture {
    let (a, b) = (st.wall, st.wall2);
    // Skirting board along the floor, common to all.
    let skirting = scale(a, 0.55);
    let tex = |f: &dyn Fn(usize, usize) -> Rgb| {
        Texture::from_fn(|u, v| if v < 3 { skirting } else { f(u, v) })
    };
    match st.wall_pattern {
        WallPattern::Plain => tex(&|u, v| jitter(a, noise(u / 2, v / 2, 23), 0.05)),
        WallPattern::Stripes => tex(&|u, _| if (u / 6) % 2 == 0 { a } else { b }),
        WallPattern::Dots => tex(&|u, v| {
            let (du, dv) = ((u % 8) as i32 - 4, (v % 8) as i32 - 4);
            if du * du + dv * dv <= 3 {
                b
            } else {
                a
            }
        }),
        WallPattern::Tiles => tex(&|u, v| {
            if u % 6 == 0 || v % 6 == 0 {
                scale(b, 0.9)
            } else {
                jitter(a, noise(u / 6, v / 6, 29), 0.06)
            }
        }),
        WallPattern::Wainscot => tex(&|u, v| {
            if v < 22 {
                if u % 10 == 0 {
                    scale(b, 0.7)
                } else {
                    jitter(b, noise(u, v / 3, 31), 0.1)
                }
            } else if v < 24 {
                scale(b, 0.6)
            } else {
                a
            }
        }),
        WallPattern::Bricks => tex(&|u, v| {
            let row = v / 4;
            let uu = u + if row % 2 == 0 { 0 } else { 4 };
            if v % 4 == 0 || uu % 8 == 0 {
                b
            } else {
                jitter(a, noise(uu / 8, row, 37), 0.14)
            }
        }),
        WallPattern::Bands => tex(&|_, v| {
            if (v / 8) % 2 == 0 || v > 48 {
                a
            } else {
                b
            }
        }),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn room_types_look_different() {
        let labels = [
            "Living room",
            "Dining room",
            "Office",
            "Kitchen",
            "Bedroom",
            "Bathroom",
            "Hall",
            "Laundry room",
            "Garage",
            "Rec room",
        ];
        for (i, a) in labels.iter().enumerate() {
            for b in &labels[i + 1..] {
                let (sa, sb) = (room_style(a), room_style(b));
                let differs = sa.wall != sb.wall || sa.floor != sb.floor;
                assert!(differs, "{a} and {b} share wall and floor colours");
            }
        }
        let t = floor_texture(&room_style("Kitchen"));
        assert_eq!(t.texels.len(), TEX * TEX);
        assert_ne!(t.at(0, 0), t.at(20, 4));
    }
}
