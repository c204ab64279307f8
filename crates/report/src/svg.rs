//! Line charts as inline SVG: framed axes with nice ticks (from the `plot` crate), a legend, one
//! palette colour per series, optional vertical markers (stops) and horizontal rules (the
//! success radius). Vector output stays crisp at any zoom and weighs a few kilobytes.

use std::fmt::Write;

use plot::{format_ticks, log_ticks, nice_ticks, Series};

use crate::html::esc;

/// Most points drawn per series (longer series are thinned evenly; the last point is kept).
const MAX_POINTS: usize = 300;
/// Margins around the plot area: left, right, top (title and legend), bottom (x labels).
const MARGIN: (f64, f64, f64, f64) = (50.0, 12.0, 40.0, 32.0);

/// A vertical marker at `x` (e.g. a stop), with an optional dot at `(x, y)`.
#[derive(Debug, Clone, PartialEq)]
pub struct Marker {
    /// Position on the x axis.
    pub x: f64,
    /// Where to put a dot on the line, if anywhere.
    pub y: Option<f64>,
    /// CSS colour.
    pub color: String,
    /// Tooltip text.
    pub label: String,
}

/// One chart.
#[derive(Debug, Clone, Default)]
pub struct LineChart {
    /// Title above the plot.
    pub title: String,
    /// Label of the x axis.
    pub x_label: String,
    /// Label of the y axis.
    pub y_label: String,
    /// The lines, drawn in order.
    pub series: Vec<Series>,
    /// CSS colour of each series; series beyond this list take the palette colour of their
    /// index.
    pub colors: Vec<String>,
    /// Logarithmic y axis (non-positive values are skipped).
    pub log_y: bool,
    /// Start the (linear) y axis at 0 even when every value is above it.
    pub y_from_zero: bool,
    /// A fixed (linear) y range, e.g. `(0, 1)` for rates; values outside it are not expected.
    pub y_fixed: Option<(f64, f64)>,
    /// Vertical markers.
    pub markers: Vec<Marker>,
    /// Horizontal dashed rules `(y, label)`.
    pub rules: Vec<(f64, String)>,
    /// Size in CSS pixels.
    pub width: u32,
    /// Height in CSS pixels.
    pub height: u32,
}

/// The hexadecimal CSS colour of the `i`-th series.
pub fn color(i: usize) -> String {
    let [r, g, b] = plot::style::series_color(i).0;
    format!("#{r:02x}{g:02x}{b:02x}")
}

/// Evenly thinned points (at most [`MAX_POINTS`], first and last kept).
fn thin(points: &[(f64, f64)]) -> Vec<(f64, f64)> {
    if points.len() <= MAX_POINTS {
        return points.to_vec();
    }
    let n = points.len();
    (0..MAX_POINTS)
        .map(|k| points[k * (n - 1) / (MAX_POINTS - 1)])
        .collect()
}

impl LineChart {
    /// The colour of series `i`.
    fn series_color(&self, i: usize) -> String {
        self.colors.get(i).cloned().unwrap_or_else(|| color(i))
    }

    /// A chart of `width x height` CSS pixels.
    pub fn new(title: &str, x_label: &str, y_label: &str, width: u32, height: u32) -> LineChart {
        LineChart {
            title: title.into(),
            x_label: x_label.into(),
            y_label: y_label.into(),
            width,
            height,
            ..Default::default()
        }
    }

    /// Whether any series has a drawable point.
    pub fn has_data(&self) -> bool {
        self.series
            .iter()
            .flat_map(|s| &s.points)
            .any(|&(x, y)| self.usable(x, y))
    }

    fn usable(&self, x: f64, y: f64) -> bool {
        x.is_finite() && y.is_finite() && (!self.log_y || y > 0.0)
    }

    /// The chart as one `<svg>` element.
    pub fn render(&self) -> String {
        let (w, h) = (self.width as f64, self.height as f64);
        let mut s = format!(
            r##"<svg class="chart" xmlns="http://www.w3.org/2000/svg" width="{w}" height="{h}" viewBox="0 0 {w} {h}" role="img"><title>{}</title><rect width="{w}" height="{h}" fill="#fff"/><text x="{}" y="14" class="ct">{}</text>"##,
            esc(&self.title),
            MARGIN.0,
            esc(&self.title)
        );
        let pts: Vec<(f64, f64)> = self
            .series
            .iter()
            .flat_map(|s| s.points.iter().copied())
            .filter(|&(x, y)| self.usable(x, y))
            .collect();
        if pts.is_empty() {
            let _ = write!(
                s,
                r##"<text x="{}" y="{}" class="cl">no data</text></svg>"##,
                w / 2.0 - 20.0,
                h / 2.0
            );
            return s;
        }
        let (mut x0, mut x1) = min_max(
            pts.iter()
                .map(|p| p.0)
                .chain(self.markers.iter().map(|m| m.x)),
        );
        if x0 == x1 {
            x0 -= 1.0;
            x1 += 1.0;
        }
        let ys = pts
            .iter()
            .map(|p| p.1)
            .chain(self.rules.iter().map(|r| r.0))
            .chain(self.markers.iter().filter_map(|m| m.y))
            .filter(|&y| !self.log_y || y > 0.0);
        let (mut y0, mut y1) = min_max(ys);
        if self.y_from_zero && !self.log_y && y0 > 0.0 {
            y0 = 0.0;
        }
        if let (Some((a, b)), false) = (self.y_fixed, self.log_y) {
            (y0, y1) = (a.min(y0), b.max(y1));
        }
        let xt = nice_ticks(x0, x1, 6);
        let yt = if self.log_y {
            log_ticks(y0, y1, 6)
        } else {
            nice_ticks(y0, y1, 5)
        };
        let (xa, xb) = (xt[0].min(x0), xt[xt.len() - 1].max(x1));
        let (ya, yb) = match (yt.first(), yt.last()) {
            (Some(&a), Some(&b)) => (a.min(y0), b.max(y1)),
            _ => (y0, y1),
        };
        let (l, r, t, b) = MARGIN;
        let (pw, ph) = (w - l - r, h - t - b);
        let fx = |x: f64| l + (x - xa) / (xb - xa) * pw;
        let tr = |y: f64| if self.log_y { y.log10() } else { y };
        let fy = |y: f64| t + ph - (tr(y) - tr(ya)) / (tr(yb) - tr(ya)).max(1e-300) * ph;

        // Legend.
        let mut lx = l;
        for (i, se) in self.series.iter().enumerate() {
            let _ = write!(
                s,
                r##"<rect x="{lx:.0}" y="23" width="10" height="3" fill="{}"/><text x="{:.0}" y="29" class="cl">{}</text>"##,
                self.series_color(i),
                lx + 13.0,
                esc(&se.name)
            );
            lx += 22.0 + 6.2 * se.name.chars().count() as f64;
        }
        // Grid and ticks.
        for (v, label) in xt.iter().zip(format_ticks(&xt)) {
            let x = fx(*v);
            let _ = write!(
                s,
                r##"<line x1="{x:.1}" y1="{t}" x2="{x:.1}" y2="{:.1}" class="cg"/><text x="{x:.1}" y="{:.1}" class="cl" text-anchor="middle">{label}</text>"##,
                t + ph,
                t + ph + 13.0
            );
        }
        let ylabels = if self.log_y {
            yt.iter().map(|&v| plot::format_tick(v)).collect()
        } else {
            format_ticks(&yt)
        };
        for (v, label) in yt.iter().zip(ylabels) {
            let y = fy(*v);
            let _ = write!(
                s,
                r##"<line x1="{l}" y1="{y:.1}" x2="{:.1}" y2="{y:.1}" class="cg"/><text x="{:.1}" y="{:.1}" class="cl" text-anchor="end">{label}</text>"##,
                l + pw,
                l - 4.0,
                y + 4.0
            );
        }
        let _ = write!(
            s,
            r##"<rect x="{l}" y="{t}" width="{pw}" height="{ph}" class="cf"/><text x="{:.1}" y="{:.1}" class="cl" text-anchor="middle">{}</text><text class="cl" text-anchor="middle" transform="translate(11 {:.1}) rotate(-90)">{}</text>"##,
            l + pw / 2.0,
            h - 3.0,
            esc(&self.x_label),
            t + ph / 2.0,
            esc(&self.y_label)
        );
        for (y, label) in &self.rules {
            let py = fy(*y);
            let _ = write!(
                s,
                r##"<line x1="{l}" y1="{py:.1}" x2="{:.1}" y2="{py:.1}" class="cr"><title>{}</title></line>"##,
                l + pw,
                esc(label)
            );
        }
        // Lines.
        for (i, se) in self.series.iter().enumerate() {
            let usable: Vec<(f64, f64)> = se
                .points
                .iter()
                .copied()
                .filter(|&(x, y)| self.usable(x, y))
                .collect();
            let mut d = String::new();
            for (x, y) in thin(&usable) {
                let _ = write!(d, "{:.1},{:.1} ", fx(x), fy(y));
            }
            let _ = write!(
                s,
                r##"<polyline points="{}" fill="none" stroke="{}" stroke-width="1.6"/>"##,
                d.trim_end(),
                self.series_color(i)
            );
        }
        for m in &self.markers {
            let x = fx(m.x);
            let _ = write!(
                s,
                r##"<line x1="{x:.1}" y1="{t}" x2="{x:.1}" y2="{:.1}" stroke="{}" stroke-dasharray="3 2"><title>{}</title></line>"##,
                t + ph,
                m.color,
                esc(&m.label)
            );
            if let Some(y) = m.y.filter(|&y| !self.log_y || y > 0.0) {
                let _ = write!(
                    s,
                    r##"<circle cx="{x:.1}" cy="{:.1}" r="4" fill="{}"><title>{}</title></circle>"##,
                    fy(y),
                    m.color,
                    esc(&m.label)
                );
            }
        }
        s.push_str("</svg>");
        s
    }
}

fn min_max(v: impl Iterator<Item = f64>) -> (f64, f64) {
    v.fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), x| {
        (a.min(x), b.max(x))
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn renders_lines_legend_markers_and_no_data() {
        let mut c = LineChart::new("loss", "iteration", "loss", 400, 200);
        c.series.push(Series::new(
            "total",
            vec![(1.0, 2.0), (2.0, 1.0), (3.0, 0.5)],
        ));
        c.series
            .push(Series::new("t_cot", vec![(1.0, f64::NAN), (2.0, 1.5)]));
        c.markers.push(Marker {
            x: 2.0,
            y: Some(1.0),
            color: "#0a0".into(),
            label: "stop <1>".into(),
        });
        c.rules.push((1.0, "1 m".into()));
        let s = c.render();
        assert!(s.starts_with("<svg") && s.ends_with("</svg>"));
        assert_eq!(s.matches("<polyline").count(), 2);
        assert!(s.contains("stop &lt;1&gt;") && s.contains(&color(1)));
        assert!(c.has_data());

        let mut log = LineChart::new("lr", "it", "lr", 300, 150);
        log.log_y = true;
        log.series
            .push(Series::new("lr", vec![(1.0, 0.0), (2.0, -1.0)]));
        assert!(!log.has_data());
        assert!(log.render().contains("no data"));
    }

    #[test]
    fn long_series_are_thinned() {
        let pts: Vec<(f64, f64)> = (0..5000).map(|i| (i as f64, (i as f64).sqrt())).collect();
        let t = thin(&pts);
        assert_eq!(t.len(), MAX_POINTS);
        assert_eq!(t[0], pts[0]);
        assert_eq!(*t.last().unwrap(), *pts.last().unwrap());
    }
}
