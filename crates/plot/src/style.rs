//! The fixed colours of a chart: background, grid, axes, text and the series palette.

use image::Rgb;

/// Image background.
pub const BACKGROUND: Rgb<u8> = Rgb([255, 255, 255]);
/// Grid lines at every tick inside the plot area.
pub const GRID: Rgb<u8> = Rgb([228, 228, 228]);
/// Plot frame and tick marks.
pub const AXIS: Rgb<u8> = Rgb([70, 70, 70]);
/// Title, axis labels, tick labels and legend names.
pub const TEXT: Rgb<u8> = Rgb([25, 25, 25]);
/// Legend box outline.
pub const LEGEND_BORDER: Rgb<u8> = Rgb([170, 170, 170]);

/// Series colours, used in order and repeated after the eighth series.
pub const PALETTE: [Rgb<u8>; 8] = [
    Rgb([0, 114, 178]),   // blue
    Rgb([213, 94, 0]),    // vermilion
    Rgb([0, 158, 115]),   // green
    Rgb([204, 121, 167]), // mauve
    Rgb([230, 159, 0]),   // amber
    Rgb([86, 180, 233]),  // sky
    Rgb([140, 60, 40]),   // brown
    Rgb([100, 70, 160]),  // violet
];

/// The colour of the `index`-th series.
pub fn series_color(index: usize) -> Rgb<u8> {
    PALETTE[index % PALETTE.len()]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn palette_is_distinct_from_itself_and_the_chrome() {
        let chrome = [BACKGROUND, GRID, AXIS, TEXT, LEGEND_BORDER];
        for (i, a) in PALETTE.iter().enumerate() {
            assert!(!chrome.contains(a), "{a:?}");
            assert!(!PALETTE[i + 1..].contains(a), "{a:?} repeated");
        }
        assert_eq!(series_color(0), series_color(8));
        assert_ne!(series_color(0), series_color(1));
    }
}
