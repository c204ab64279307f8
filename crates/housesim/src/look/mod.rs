//! Appearance: per-room-type wall and floor textures (precomputed 64x64 tiles) and per-category
//! object colours and surface patterns, so that rooms and objects can be told apart from pixels.
//!
//! The files: `room` (room styles and their wall and floor textures), `object` (object looks);
//! this one holds the texture type and the colour helpers both use.

mod object;
mod room;

pub use object::{object_look, ObjLook, ObjPattern};
pub use room::{floor_texture, room_style, wall_texture, FloorPattern, RoomStyle, WallPattern};

/// Texture side in texels (a power of two so lookups are masks).
pub const TEX: usize = 64;
/// Texels per metre of floor (the floor tile repeats every `TEX / FLOOR_TPM` metres).
pub const FLOOR_TPM: f64 = 32.0;
/// Texels per metre along a wall.
pub const WALL_TPM: f64 = 32.0;

/// An RGB colour.
pub type Rgb = [u8; 3];

/// A square RGB texture of `TEX x TEX` texels, row-major (a fixed-size array, so that masked
/// lookups need no bounds check).
#[derive(Debug, Clone)]
pub struct Texture {
    /// `TEX * TEX` texels.
    pub texels: Box<[Rgb; TEX * TEX]>,
}

impl Texture {
    fn from_fn(f: impl Fn(usize, usize) -> Rgb) -> Texture {
        let mut texels = Box::new([[0u8; 3]; TEX * TEX]);
        for v in 0..TEX {
            for u in 0..TEX {
                texels[v * TEX + u] = f(u, v);
            }
        }
        Texture { texels }
    }

    /// The texel at `(u, v)`, wrapped.
    #[inline(always)]
    pub fn at(&self, u: usize, v: usize) -> Rgb {
        self.texels[(v & (TEX - 1)) * TEX + (u & (TEX - 1))]
    }
}

/// Integer hash noise in [0, 1) for texel coordinates.
#[inline]
fn noise(u: usize, v: usize, salt: u64) -> f64 {
    let mut x = (u as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15)
        ^ (v as u64).wrapping_mul(0xC2B2_AE3D_27D4_EB4F)
        ^ salt;
    x ^= x >> 31;
    x = x.wrapping_mul(0xBF58_476D_1CE4_E5B9);
    x ^= x >> 29;
    (x >> 11) as f64 / (1u64 << 53) as f64
}

/// Scales a colour's brightness.
pub fn scale(c: Rgb, f: f64) -> Rgb {
    [
        (c[0] as f64 * f).round().clamp(0.0, 255.0) as u8,
        (c[1] as f64 * f).round().clamp(0.0, 255.0) as u8,
        (c[2] as f64 * f).round().clamp(0.0, 255.0) as u8,
    ]
}

/// HSV (h in degrees, s and v in [0,1]) to RGB.
pub fn hsv(h: f64, s: f64, v: f64) -> Rgb {
    let c = v * s;
    let hp = (h.rem_euclid(360.0)) / 60.0;
    let x = c * (1.0 - (hp % 2.0 - 1.0).abs());
    let (r, g, b) = match hp as u32 {
        0 => (c, x, 0.0),
        1 => (x, c, 0.0),
        2 => (0.0, c, x),
        3 => (0.0, x, c),
        4 => (x, 0.0, c),
        _ => (c, 0.0, x),
    };
    let m = v - c;
    [
        ((r + m) * 255.0).round() as u8,
        ((g + m) * 255.0).round() as u8,
        ((b + m) * 255.0).round() as u8,
    ]
}

fn jitter(c: Rgb, n: f64, amount: f64) -> Rgb {
    scale(c, 1.0 + (n - 0.5) * amount)
}
