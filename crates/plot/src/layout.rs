//! Chart geometry: margins, the plot rectangle, axis ranges and ticks, and the boxes that
//! hold the title, axis labels and legend. Rendering draws exactly what this computes, so
//! callers (and tests) can map data to pixels the same way the renderer does.

use anyhow::{bail, Result};

use crate::chart::Chart;
use crate::font::{text_height, text_width, ADVANCE};
use crate::raster::Rect;
use crate::ticks::{format_tick, format_ticks, log_tick_exponents, nice_ticks};

/// Smallest plot-area width, in pixels, that a chart may be rendered with.
pub const MIN_PLOT_WIDTH: i64 = 32;
/// Smallest plot-area height, in pixels, that a chart may be rendered with.
pub const MIN_PLOT_HEIGHT: i64 = 24;
/// Largest accepted image side, in pixels.
pub const MAX_SIDE: u32 = 16_384;
/// Most ticks placed on one axis.
const MAX_TICKS: usize = 10;

/// One axis: its range and ticks in axis space (log10 of the value for log axes).
#[derive(Debug, Clone, PartialEq)]
pub struct Axis {
    /// Axis-space value at the low end (left or bottom edge of the plot area).
    pub lo: f64,
    /// Axis-space value at the high end (right or top edge of the plot area).
    pub hi: f64,
    /// Axis-space tick positions, ascending; the first is `lo` and the last `hi`.
    pub ticks: Vec<f64>,
    /// The label printed at each tick (same length as `ticks`).
    pub labels: Vec<String>,
    /// Whether axis space is log10 of the data value.
    pub log: bool,
}

impl Axis {
    /// A linear axis with nice ticks covering `[lo, hi]`.
    fn linear(lo: f64, hi: f64, max_ticks: usize) -> Axis {
        let mut ticks = nice_ticks(lo, hi, max_ticks);
        if ticks.len() < 2 {
            ticks = vec![lo, hi];
        }
        let labels = format_ticks(&ticks);
        Axis {
            lo: ticks[0],
            hi: ticks[ticks.len() - 1],
            ticks,
            labels,
            log: false,
        }
    }

    /// A log10 axis with power-of-ten ticks covering the positive range `[lo, hi]`.
    fn log10(lo: f64, hi: f64, max_ticks: usize) -> Axis {
        let exps = log_tick_exponents(lo, hi, max_ticks);
        let (ticks, labels): (Vec<f64>, Vec<String>) = exps
            .iter()
            .map(|&e| (f64::from(e), format_tick(crate::ticks::pow10(e))))
            .unzip();
        Axis {
            lo: ticks[0],
            hi: ticks[ticks.len() - 1],
            ticks,
            labels,
            log: true,
        }
    }

    /// The axis-space coordinate of data value `v`; `None` if it cannot be plotted
    /// (non-finite, or not positive on a log axis).
    pub fn to_axis(&self, v: f64) -> Option<f64> {
        if !v.is_finite() || (self.log && v <= 0.0) {
            return None;
        }
        Some(if self.log { v.log10() } else { v })
    }

    /// Where axis-space coordinate `a` falls between `lo` (0.0) and `hi` (1.0).
    pub fn fraction(&self, a: f64) -> f64 {
        // Halving first keeps the differences finite for ranges spanning most of f64.
        let span = self.hi * 0.5 - self.lo * 0.5;
        if span > 0.0 {
            (a * 0.5 - self.lo * 0.5) / span
        } else {
            0.5
        }
    }

    /// Width in pixels of the widest tick label at text `scale`.
    fn max_label_width(&self, scale: u32) -> i64 {
        self.labels
            .iter()
            .map(|l| text_width(l, scale))
            .max()
            .unwrap_or(0)
    }
}

/// The full geometry of a rendered chart.
#[derive(Debug, Clone, PartialEq)]
pub struct Layout {
    /// Image width in pixels.
    pub width: u32,
    /// Image height in pixels.
    pub height: u32,
    /// Font scale of tick labels, axis labels and legend text.
    pub scale: u32,
    /// Font scale of the title.
    pub title_scale: u32,
    /// Series line thickness in pixels.
    pub line_width: u32,
    /// Inner padding unit in pixels.
    pub pad: i64,
    /// Length of the tick marks outside the plot frame, in pixels.
    pub tick_len: i64,
    /// The plot area; its outermost rows and columns carry the frame.
    pub plot: Rect,
    /// The horizontal axis.
    pub x: Axis,
    /// The vertical axis (log10 space when the chart has `log_y`).
    pub y: Axis,
    /// Visible box of the title text, if there is a title.
    pub title: Option<Rect>,
    /// Visible box of the x-axis label text, if there is one.
    pub x_label: Option<Rect>,
    /// Visible box of the (vertical, bottom-to-top) y-axis label, if there is one.
    pub y_label: Option<Rect>,
    /// The legend box (inside the plot area, top right), if any series has a name.
    pub legend: Option<Rect>,
    /// Height of one legend row in pixels.
    pub legend_row: i64,
}

/// `(x_min, x_max, y_min, y_max)` over all plottable points, or `None` if there are none.
fn data_bounds(chart: &Chart) -> Option<(f64, f64, f64, f64)> {
    let mut b: Option<(f64, f64, f64, f64)> = None;
    let points = chart.series.iter().flat_map(|s| s.points.iter());
    for &(x, y) in points {
        if !(x.is_finite() && y.is_finite()) || (chart.log_y && y <= 0.0) {
            continue;
        }
        b = Some(match b {
            None => (x, x, y, y),
            Some((x0, x1, y0, y1)) => (x0.min(x), x1.max(x), y0.min(y), y1.max(y)),
        });
    }
    b
}

/// Centres a text box of width `tw` on column `center`, keeping it inside
/// `[pad, width - pad)`; returns the visible part (left edge = where the text starts).
fn centred_box(center: i64, tw: i64, y: i64, h: i64, width: i64, pad: i64) -> Rect {
    let x0 = (center - tw / 2).min(width - pad - tw).max(pad);
    Rect::new(x0, y, tw.min(width - pad - x0).max(0), h)
}

impl Layout {
    /// Computes the layout of `chart` on a `width x height` image.
    ///
    /// Fails if no series has a plottable point (the message names the chart title), or
    /// if the image is too small for the margins (or larger than [`MAX_SIDE`]).
    pub fn compute(chart: &Chart, width: u32, height: u32) -> Result<Layout> {
        let title = &chart.title;
        if width > MAX_SIDE || height > MAX_SIDE {
            bail!("chart {title:?}: {width}x{height} px exceeds the {MAX_SIDE} px limit per side");
        }
        let Some((x_min, x_max, y_min, y_max)) = data_bounds(chart) else {
            let extra = if chart.log_y {
                " (log_y also needs y > 0)"
            } else {
                ""
            };
            bail!("chart {title:?}: no series has a finite point to plot{extra}");
        };

        let (w, h) = (i64::from(width), i64::from(height));
        let scale = (width.min(height) / 250).clamp(1, 4);
        let title_scale = scale + 1;
        let s = i64::from(scale);
        let pad = 4 * s;
        let ch = text_height(scale);
        let cw = i64::from(ADVANCE) * s;
        let tick_len = 3 * s;

        let title_h = if title.is_empty() {
            0
        } else {
            text_height(title_scale) + pad
        };
        let top = (pad + title_h + pad).max(ch / 2 + pad);
        let x_label_h = if chart.x_label.is_empty() {
            0
        } else {
            ch + pad
        };
        let bottom = tick_len + pad / 2 + ch + pad + x_label_h;
        let plot_h = h - top - bottom;
        let too_small = |pw: i64, ph: i64| {
            anyhow::anyhow!(
                "chart {title:?}: {width}x{height} px is too small for its margins \
                 (plot area would be {pw}x{ph} px, need at least \
                 {MIN_PLOT_WIDTH}x{MIN_PLOT_HEIGHT})"
            )
        };
        if plot_h < MIN_PLOT_HEIGHT {
            return Err(too_small(w, plot_h.max(0)));
        }

        // Y ticks need only the plot height; their labels then size the left margin.
        let make_y = |n: usize| {
            if chart.log_y {
                Axis::log10(y_min, y_max, n)
            } else {
                Axis::linear(y_min, y_max, n)
            }
        };
        let mut y = make_y(2);
        for n in (2..=MAX_TICKS).rev() {
            let axis = make_y(n);
            let intervals = (axis.ticks.len() - 1).max(1) as f64;
            if (plot_h - 1) as f64 / intervals >= 2.5 * ch as f64 {
                y = axis;
                break;
            }
        }
        let y_tick_w = y.max_label_width(scale).min(w / 3);
        let y_label_w = if chart.y_label.is_empty() {
            0
        } else {
            ch + pad
        };
        let left = pad + y_label_w + y_tick_w + pad / 2 + tick_len;
        let right = pad + 3 * cw;
        let plot_w = w - left - right;
        if plot_w < MIN_PLOT_WIDTH {
            return Err(too_small(plot_w.max(0), plot_h));
        }
        let plot = Rect::new(left, top, plot_w, plot_h);

        // X ticks: as many as fit without neighbouring labels touching.
        let mut x = Axis::linear(x_min, x_max, 2);
        for n in (2..=MAX_TICKS).rev() {
            let axis = Axis::linear(x_min, x_max, n);
            let intervals = (axis.ticks.len() - 1).max(1) as f64;
            let needed = (axis.max_label_width(scale) + 2 * cw) as f64;
            if (plot_w - 1) as f64 / intervals >= needed {
                x = axis;
                break;
            }
        }

        let title_box = (!title.is_empty()).then(|| {
            let tw = text_width(title, title_scale);
            centred_box(w / 2, tw, pad, text_height(title_scale), w, pad)
        });
        let x_label_box = (!chart.x_label.is_empty()).then(|| {
            let tw = text_width(&chart.x_label, scale);
            let y0 = plot.bottom() + tick_len + pad / 2 + ch + pad;
            centred_box(plot.x + plot.w / 2, tw, y0, ch, w, pad)
        });
        let y_label_box = (!chart.y_label.is_empty()).then(|| {
            // Same centring, along the vertical; the text reads bottom to top.
            let len = text_width(&chart.y_label, scale);
            let along = centred_box(plot.y + plot.h / 2, len, 0, 0, h, pad);
            Rect::new(pad, along.x, ch, along.w)
        });

        let legend_row = ch + 3 * s;
        let legend = chart
            .series
            .iter()
            .any(|se| !se.name.is_empty())
            .then(|| {
                let n = chart.series.len() as i64;
                let names = chart
                    .series
                    .iter()
                    .map(|se| text_width(&se.name, scale))
                    .max()
                    .unwrap_or(0);
                let bw = (pad + 3 * cw + cw + names + pad).min(plot.w - 2 * pad);
                let bh = (pad + n * legend_row - 3 * s + pad).min(plot.h - 2 * pad);
                let r = Rect::new(plot.right() - pad - bw, plot.y + pad, bw, bh);
                (bw >= 2 * pad + 3 * cw && bh >= 2 * pad + ch).then_some(r)
            })
            .flatten();

        Ok(Layout {
            width,
            height,
            scale,
            title_scale,
            line_width: scale.max(2),
            pad,
            tick_len,
            plot,
            x,
            y,
            title: title_box,
            x_label: x_label_box,
            y_label: y_label_box,
            legend,
            legend_row,
        })
    }

    /// Column (fractional) of axis-space x coordinate `a`.
    pub fn x_pos_to_px(&self, a: f64) -> f64 {
        self.plot.x as f64 + self.x.fraction(a) * (self.plot.w - 1) as f64
    }

    /// Row (fractional) of axis-space y coordinate `a`; larger values are higher up.
    pub fn y_pos_to_px(&self, a: f64) -> f64 {
        self.plot.y as f64 + (1.0 - self.y.fraction(a)) * (self.plot.h - 1) as f64
    }

    /// Column (fractional) of data x value `x`, or `None` if it is not finite.
    pub fn x_to_px(&self, x: f64) -> Option<f64> {
        self.x.to_axis(x).map(|a| self.x_pos_to_px(a))
    }

    /// Row (fractional) of data y value `y`, or `None` if it cannot be plotted.
    pub fn y_to_px(&self, y: f64) -> Option<f64> {
        self.y.to_axis(y).map(|a| self.y_pos_to_px(a))
    }
}
