//! Line charts rendered to PNG without system fonts: training-loss curves and the like.
//!
//! A [`Chart`] holds a title, axis labels and [`Series`] of `(x, y)` points; [`render`]
//! draws it into an [`image::RgbImage`] with a white background, light grid, framed axes,
//! nice tick labels, a legend and one palette colour per series, using an embedded 5x7
//! bitmap font ([`font`]). [`save_png`] writes the result atomically. Non-finite points
//! are skipped; with [`Chart::log_y`] non-positive values are skipped too and the y ticks
//! are powers of ten.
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
pub mod font;
pub mod layout;
pub mod raster;
pub mod save;
pub mod series;
pub mod style;
pub mod ticks;

pub use chart::{render, Chart};
pub use layout::{Axis, Layout};
pub use raster::Rect;
pub use save::save_png;
pub use series::{smooth, Series};
pub use ticks::{format_tick, format_ticks, log_ticks, nice_ticks};
