//! The chart description and the renderer that turns it into an RGB image (plotters' bitmap
//! backend, text in the embedded font of [`crate::fonts`]).

use anyhow::{bail, Context, Result};
use image::RgbImage;
use plotters::coord::ranged1d::{Ranged, ValueFormatter};
use plotters::coord::types::RangedCoordf64;
use plotters::prelude::*;

use crate::fonts::{self, FAMILY};
use crate::series::Series;
use crate::style::{series_color, AXIS, BACKGROUND, GRID, LEGEND_BORDER, TEXT};
use crate::ticks::{format_tick, nice_ticks, pow10};

/// Largest image side [`render`] accepts, in pixels.
pub const MAX_SIDE: u32 = 16_384;
/// Smallest image width [`render`] accepts (room for the margins and a plot area).
pub const MIN_WIDTH: u32 = 120;
/// Smallest image height [`render`] accepts.
pub const MIN_HEIGHT: u32 = 90;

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

    /// Whether `(x, y)` can be drawn: both finite, and `y > 0` on a log axis.
    fn plottable(&self, (x, y): (f64, f64)) -> bool {
        x.is_finite() && y.is_finite() && !(self.log_y && y <= 0.0)
    }

    /// The extent of the plottable points: `(x_min, x_max, y_min, y_max)`.
    fn bounds(&self) -> Option<(f64, f64, f64, f64)> {
        let mut b: Option<(f64, f64, f64, f64)> = None;
        for &(x, y) in self.series.iter().flat_map(|s| s.points.iter()) {
            if !self.plottable((x, y)) {
                continue;
            }
            b = Some(match b {
                None => (x, x, y, y),
                Some((x0, x1, y0, y1)) => (x0.min(x), x1.max(x), y0.min(y), y1.max(y)),
            });
        }
        b
    }
}

/// Renders `chart` to a `width x height` RGB image.
///
/// Fails (never panics) when no series has a plottable point (the message names the chart
/// title), or when the image is smaller than [`MIN_WIDTH`] x [`MIN_HEIGHT`] or larger than
/// [`MAX_SIDE`] on a side.
pub fn render(chart: &Chart, width: u32, height: u32) -> Result<RgbImage> {
    let title = &chart.title;
    if width > MAX_SIDE || height > MAX_SIDE {
        bail!("chart {title:?}: {width}x{height} px exceeds the {MAX_SIDE} px limit per side");
    }
    if width < MIN_WIDTH || height < MIN_HEIGHT {
        bail!(
            "chart {title:?}: {width}x{height} px is too small for its margins \
             (need at least {MIN_WIDTH}x{MIN_HEIGHT})"
        );
    }
    let Some((x0, x1, y0, y1)) = chart.bounds() else {
        let extra = if chart.log_y {
            " (log_y also needs y > 0)"
        } else {
            ""
        };
        bail!("chart {title:?}: no series has a finite point to plot{extra}");
    };
    fonts::register()?;
    let mut buf = vec![0u8; width as usize * height as usize * 3];
    {
        let root = BitMapBackend::with_buffer(&mut buf, (width, height)).into_drawing_area();
        let style = Style::for_size(width, height);
        root.fill(&rgb(BACKGROUND))
            .map_err(|e| anyhow::anyhow!("chart {title:?}: {e}"))?;
        let mut builder = ChartBuilder::on(&root);
        builder
            .margin_top(style.pad)
            .margin_bottom(style.pad)
            .margin_left(style.pad)
            .margin_right(style.text * 2)
            .x_label_area_size(style.text * if chart.x_label.is_empty() { 2 } else { 3 })
            .y_label_area_size(style.text * if chart.y_label.is_empty() { 3 } else { 4 });
        if !title.is_empty() {
            builder.caption(title, (FAMILY, style.title).into_font().color(&rgb(TEXT)));
        }
        let (x0, x1) = nice_range(x0, x1);
        let drawn = if chart.log_y {
            let (lo, hi) = decades(y0, y1);
            builder
                .build_cartesian_2d(x0..x1, (lo..hi).log_scale())
                .map_err(anyhow::Error::from)
                .and_then(|c| draw(c, chart, &style))
        } else {
            let (lo, hi) = nice_range(y0, y1);
            builder
                .build_cartesian_2d(x0..x1, lo..hi)
                .map_err(anyhow::Error::from)
                .and_then(|c| draw(c, chart, &style))
        };
        drawn
            .and_then(|()| root.present().map_err(anyhow::Error::from))
            .with_context(|| format!("chart {title:?}"))?;
    }
    RgbImage::from_raw(width, height, buf).with_context(|| format!("chart {title:?}: the buffer"))
}

/// Sizes that grow with the image: text, title, padding and line width in pixels.
struct Style {
    text: u32,
    title: u32,
    pad: u32,
    line: u32,
}

impl Style {
    fn for_size(width: u32, height: u32) -> Style {
        let side = width.min(height);
        let text = (side / 30).clamp(11, 40);
        Style {
            text,
            title: text * 4 / 3,
            pad: (side / 50).max(4),
            line: (side / 250).clamp(1, 4) + 1,
        }
    }
}

/// The mesh, the series and the legend on a chart whose x axis is linear.
fn draw<'a, Y>(
    mut c: ChartContext<'a, BitMapBackend<'a>, Cartesian2d<RangedCoordf64, Y>>,
    chart: &Chart,
    style: &Style,
) -> Result<()>
where
    Y: Ranged<ValueType = f64> + ValueFormatter<f64>,
{
    let label_font = (FAMILY, style.text).into_font().color(&rgb(TEXT));
    let tick = |v: &f64| format_tick(*v);
    {
        let mut mesh = c.configure_mesh();
        mesh.x_labels(8)
            .y_labels(8)
            .x_label_formatter(&tick)
            .y_label_formatter(&tick)
            .label_style(label_font.clone())
            .axis_desc_style(label_font.clone())
            .axis_style(rgb(AXIS))
            .bold_line_style(rgb(GRID))
            .light_line_style(TRANSPARENT);
        if !chart.x_label.is_empty() {
            mesh.x_desc(chart.x_label.as_str());
        }
        if !chart.y_label.is_empty() {
            mesh.y_desc(chart.y_label.as_str());
        }
        mesh.draw()?;
    }
    let mut named = false;
    for (i, series) in chart.series.iter().enumerate() {
        let color = rgb(series_color(i));
        let points: Vec<(f64, f64)> = series
            .points
            .iter()
            .copied()
            .filter(|&p| chart.plottable(p))
            .collect();
        let line = color.stroke_width(style.line);
        // Segment by segment: plotters joins the segments of a wide polyline with mitres, which
        // shoot far past the points where a noisy curve turns sharply.
        let drawn = if points.len() == 1 {
            c.draw_series(
                points
                    .iter()
                    .map(|&p| Circle::new(p, style.line + 1, color.filled())),
            )?
        } else {
            c.draw_series(
                points
                    .windows(2)
                    .map(|w| PathElement::new(vec![w[0], w[1]], line)),
            )?
        };
        if !series.name.is_empty() {
            named = true;
            let swatch = style.text * 2;
            drawn
                .label(series.name.as_str())
                .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + swatch as i32, y)], line));
        }
    }
    if named {
        c.configure_series_labels()
            .position(SeriesLabelPosition::UpperRight)
            .margin(style.pad)
            .legend_area_size(style.text * 3)
            .label_font(label_font)
            // See-through, so that curves under the legend still show.
            .background_style(rgb(BACKGROUND).mix(0.75))
            .border_style(rgb(LEGEND_BORDER))
            .draw()?;
    }
    Ok(())
}

/// The extent of the nice ticks covering `[lo, hi]` (so both ends carry a label), or a margin
/// either side of a single value.
fn nice_range(lo: f64, hi: f64) -> (f64, f64) {
    let ticks = nice_ticks(lo, hi, 8);
    match (ticks.first(), ticks.last()) {
        (Some(&a), Some(&b)) if a < b => (a, b),
        _ => widen(lo, hi),
    }
}

/// A range of positive width around `[lo, hi]` (a single value gets a margin either side).
fn widen(lo: f64, hi: f64) -> (f64, f64) {
    if hi > lo {
        return (lo, hi);
    }
    let pad = if lo == 0.0 { 1.0 } else { lo.abs() * 0.1 };
    (lo - pad, hi + pad)
}

/// The powers of ten just around the positive range `[lo, hi]`.
fn decades(lo: f64, hi: f64) -> (f64, f64) {
    let lo = pow10(lo.log10().floor() as i32);
    let mut hi = pow10(hi.log10().ceil() as i32);
    if hi <= lo {
        hi = lo * 10.0;
    }
    // A hair wider, so that plotters counts both end decades as ticks.
    (lo * (1.0 - 1e-9), hi * (1.0 + 1e-9))
}

/// A palette colour as plotters' colour type.
fn rgb(c: image::Rgb<u8>) -> RGBColor {
    RGBColor(c.0[0], c.0[1], c.0[2])
}
