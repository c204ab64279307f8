//! The chart description and the renderer that turns it into an RGB image.

use anyhow::Result;
use image::RgbImage;

use crate::font::{draw_text, draw_text_vertical, text_height, text_width};
use crate::layout::Layout;
use crate::raster::{draw_line, fill_rect, stroke_rect, to_pixel, Rect};
use crate::series::Series;
use crate::style::{series_color, AXIS, BACKGROUND, GRID, LEGEND_BORDER, TEXT};

/// A line chart: a title, axis labels and one or more series.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Chart {
    /// Title drawn centred above the plot (omitted when empty).
    pub title: String,
    /// Label under the x axis (omitted when empty).
    pub x_label: String,
    /// Label left of the y axis, reading bottom to top (omitted when empty).
    pub y_label: String,
    /// The lines to draw, coloured from [`crate::style::PALETTE`] in order.
    pub series: Vec<Series>,
    /// Log-scaled y axis: non-positive y values are skipped and ticks are powers of ten.
    pub log_y: bool,
}

impl Chart {
    /// A chart with the given title and axis labels and no series yet.
    pub fn new(
        title: impl Into<String>,
        x_label: impl Into<String>,
        y_label: impl Into<String>,
    ) -> Self {
        Self {
            title: title.into(),
            x_label: x_label.into(),
            y_label: y_label.into(),
            series: Vec::new(),
            log_y: false,
        }
    }

    /// The chart with `series` appended.
    pub fn with_series(mut self, series: Series) -> Self {
        self.series.push(series);
        self
    }
}

/// Renders `chart` to a `width x height` RGB image.
///
/// Fails (never panics) when no series has a plottable point, or when the image is too
/// small for the margins; see [`Layout::compute`].
pub fn render(chart: &Chart, width: u32, height: u32) -> Result<RgbImage> {
    let layout = Layout::compute(chart, width, height)?;
    let mut img = RgbImage::from_pixel(width, height, BACKGROUND);
    draw_grid(&mut img, &layout);
    let full = Rect::of_image(&img);
    stroke_rect(&mut img, &layout.plot, AXIS, &full);
    draw_ticks(&mut img, &layout);
    for (i, series) in chart.series.iter().enumerate() {
        draw_series(&mut img, &layout, series, i);
    }
    draw_labels(&mut img, &layout, chart);
    if let Some(legend) = layout.legend {
        draw_legend(&mut img, &layout, &legend, chart);
    }
    Ok(img)
}

/// Pixel column of axis-space x position `a`, clamped into the plot area.
fn col(layout: &Layout, a: f64) -> i64 {
    let p = &layout.plot;
    to_pixel(layout.x_pos_to_px(a), p.x, p.right() - 1)
}

/// Pixel row of axis-space y position `a`, clamped into the plot area.
fn row(layout: &Layout, a: f64) -> i64 {
    let p = &layout.plot;
    to_pixel(layout.y_pos_to_px(a), p.y, p.bottom() - 1)
}

/// Light grid lines at every tick, inside the plot area.
fn draw_grid(img: &mut RgbImage, layout: &Layout) {
    let p = layout.plot;
    for &t in &layout.x.ticks {
        fill_rect(img, &Rect::new(col(layout, t), p.y, 1, p.h), GRID, &p);
    }
    for &t in &layout.y.ticks {
        fill_rect(img, &Rect::new(p.x, row(layout, t), p.w, 1), GRID, &p);
    }
}

/// Tick marks outside the frame and their labels.
fn draw_ticks(img: &mut RgbImage, layout: &Layout) {
    let full = Rect::of_image(img);
    let p = layout.plot;
    let s = layout.scale;
    let mark = i64::from(s.div_ceil(2));
    let ch = text_height(s);
    let gap = layout.pad / 2;
    for (&t, label) in layout.x.ticks.iter().zip(&layout.x.labels) {
        let c = col(layout, t);
        fill_rect(
            img,
            &Rect::new(c, p.bottom(), mark, layout.tick_len),
            AXIS,
            &full,
        );
        let lx = c - text_width(label, s) / 2;
        draw_text(
            img,
            lx,
            p.bottom() + layout.tick_len + gap,
            label,
            s,
            TEXT,
            &full,
        );
    }
    // Y labels are right-aligned against the tick marks; the margin may be narrower than
    // an unusually long label, which is then clipped on the left.
    let label_clip = Rect::new(0, 0, p.x - layout.tick_len - gap, full.h);
    for (&t, label) in layout.y.ticks.iter().zip(&layout.y.labels) {
        let r = row(layout, t);
        fill_rect(
            img,
            &Rect::new(p.x - layout.tick_len, r, layout.tick_len, mark),
            AXIS,
            &full,
        );
        let lx = label_clip.right() - text_width(label, s);
        draw_text(img, lx, r - ch / 2, label, s, TEXT, &label_clip);
    }
}

/// One series as connected segments between consecutive plottable points, clipped to the
/// plot area; a lone point becomes a dot.
fn draw_series(img: &mut RgbImage, layout: &Layout, series: &Series, index: usize) {
    let color = series_color(index);
    let clip = layout.plot;
    let pixels: Vec<(i64, i64)> = series
        .points
        .iter()
        .filter_map(|&(x, y)| {
            let ax = layout.x.to_axis(x)?;
            let ay = layout.y.to_axis(y)?;
            Some((col(layout, ax), row(layout, ay)))
        })
        .collect();
    match pixels.as_slice() {
        [] => {}
        [only] => draw_line(img, *only, *only, layout.line_width + 2, color, &clip),
        _ => {
            for pair in pixels.windows(2) {
                draw_line(img, pair[0], pair[1], layout.line_width, color, &clip);
            }
        }
    }
}

/// Title and axis labels, each clipped to its layout box.
fn draw_labels(img: &mut RgbImage, layout: &Layout, chart: &Chart) {
    if let Some(b) = layout.title {
        draw_text(img, b.x, b.y, &chart.title, layout.title_scale, TEXT, &b);
    }
    if let Some(b) = layout.x_label {
        draw_text(img, b.x, b.y, &chart.x_label, layout.scale, TEXT, &b);
    }
    if let Some(b) = layout.y_label {
        draw_text_vertical(img, b.x, b.bottom(), &chart.y_label, layout.scale, TEXT, &b);
    }
}

/// The legend: a framed box with a colour swatch and the name of each series.
fn draw_legend(img: &mut RgbImage, layout: &Layout, legend: &Rect, chart: &Chart) {
    let full = Rect::of_image(img);
    fill_rect(img, legend, BACKGROUND, &full);
    stroke_rect(img, legend, LEGEND_BORDER, &full);
    let inner = legend.inset(1);
    let s = layout.scale;
    let cw = text_width("x", s) + i64::from(s);
    let ch = text_height(s);
    let swatch = 3 * cw;
    for (i, series) in chart.series.iter().enumerate() {
        let y = legend.y + layout.pad + i as i64 * layout.legend_row;
        if y >= inner.bottom() {
            break;
        }
        let x = legend.x + layout.pad;
        let mid = y + ch / 2;
        let color = series_color(i);
        draw_line(
            img,
            (x, mid),
            (x + swatch, mid),
            layout.line_width,
            color,
            &inner,
        );
        draw_text(img, x + swatch + cw, y, &series.name, s, TEXT, &inner);
    }
}
