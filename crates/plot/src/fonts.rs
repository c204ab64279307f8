//! The one font charts are drawn with, built into the crate so that no system font is needed:
//! DejaVu Sans cut to Latin-1 (`fonts/DejaVuSans-subset.ttf`, 49 KB; its licence and how it was
//! cut are in `fonts/LICENSE.txt`), registered with plotters' `ab_glyph` text backend.

use std::sync::OnceLock;

use anyhow::Result;
use plotters::style::FontStyle;

/// The font family name charts ask plotters for.
pub const FAMILY: &str = "sans-serif";

/// The embedded TrueType file.
pub const TTF: &[u8] = include_bytes!("../fonts/DejaVuSans-subset.ttf");

/// Registers [`TTF`] as [`FAMILY`] (once per process); an unreadable font is an error.
pub fn register() -> Result<()> {
    static DONE: OnceLock<bool> = OnceLock::new();
    let ok = *DONE.get_or_init(|| {
        [FontStyle::Normal, FontStyle::Bold]
            .into_iter()
            .all(|style| plotters::style::register_font(FAMILY, style, TTF).is_ok())
    });
    anyhow::ensure!(ok, "the built-in chart font (DejaVu Sans) does not parse");
    Ok(())
}

#[cfg(test)]
mod tests {
    #[test]
    fn the_built_in_font_registers() {
        super::register().unwrap();
        super::register().unwrap();
    }
}
