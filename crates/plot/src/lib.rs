//! Line charts rendered to PNG without system fonts: training-loss curves and the like.
//!
//! A [`Chart`] holds a title, axis labels and [`Series`] of `(x, y)` points; [`render`]
//! draws it with plotters' bitmap backend into an [`image::RgbImage`]: a white background,
//! light grid, framed axes, tick labels ([`format_tick`]), a legend and one palette colour per
//! series, the text in an embedded TrueType font ([`fonts`]). [`save_png`] writes the result
//! atomically. Non-finite points are skipped; with [`Chart::log_y`] non-positive values are
//! skipped too and the y axis is logarithmic. The tick helpers ([`nice_ticks`], [`log_ticks`],
//! [`format_ticks`]) also serve the report's SVG charts.
//!
//! ```
//! use plot::{render, smooth, Chart, Series};
//!
//! let loss: Vec<f64> = (0..200).map(|i| 2.0 / (1.0 + i as f64 * 0.05)).collect();
//! let raw = Series::from_values("loss", &loss);
//! let avg = Series::new("loss (avg 20)", smooth(&raw.points, 20));
//! let chart = Chart::new("training", "step", "loss")
//!     .with_series(raw)
//!     .with_series(avg);
//! let img = render(&chart, 640, 400).unwrap();
//! assert_eq!(img.dimensions(), (640, 400));
//! ```

#![warn(missing_docs)]

pub mod chart;
pub mod fonts;
pub mod save;
pub mod series;
pub mod style;
pub mod ticks;

pub use chart::{render, Chart};
pub use save::save_png;
pub use series::{smooth, Series};
pub use ticks::{format_tick, format_ticks, log_ticks, nice_ticks};
