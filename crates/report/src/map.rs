//! The top-down map of an episode as inline SVG: the house drawn by `housesim::topdown` (floors,
//! walls, furniture, the numbered target rings) as a PNG background, with the expert path, the
//! agent path, the start, each stop (green success, red failure) and a cursor the page's script
//! moves to the step under the pointer drawn as vectors on top. Without the simulator (LH-VLN
//! task folders) the paths are drawn on a blank, equally scaled canvas.

use std::fmt::Write;

use housesim::World;

use crate::html::esc;
use crate::images::png_uri;
use crate::replay::Stop;

/// The longer side of a map in CSS pixels.
pub const MAP_SIDE: f64 = 300.0;

/// Colour of the expert path.
pub const EXPERT: &str = "#1f5fd6";
/// Colour of the agent path.
pub const AGENT: &str = "#e0301e";

/// What to draw on a map.
pub struct MapLayers<'a> {
    /// The expert's `(x, z)` path.
    pub expert: &'a [(f64, f64)],
    /// The agent's `(x, z)` path.
    pub agent: &'a [(f64, f64)],
    /// The stops with their `(x, z)` positions.
    pub stops: &'a [(Stop, (f64, f64))],
    /// The targets' `(x, z)` positions (numbered in order).
    pub targets: &'a [(f64, f64)],
}

/// Maps world metres to map pixels.
#[derive(Debug, Clone, Copy)]
pub struct Frame {
    /// Pixels per metre.
    pub scale: f64,
    /// World `(x, z)` of the map's top-left corner.
    pub origin: (f64, f64),
    /// Map width in pixels.
    pub width: f64,
    /// Map height in pixels.
    pub height: f64,
}

impl Frame {
    /// The pixel of world `(x, z)`.
    pub fn px(&self, (x, z): (f64, f64)) -> (f64, f64) {
        (
            (x - self.origin.0) * self.scale,
            (z - self.origin.1) * self.scale,
        )
    }

    /// A frame fitting the points with a 1 m margin (maps without a house).
    pub fn around(points: impl Iterator<Item = (f64, f64)>) -> Frame {
        let (mut x0, mut z0, mut x1, mut z1) = (f64::MAX, f64::MAX, f64::MIN, f64::MIN);
        for (x, z) in points {
            x0 = x0.min(x);
            z0 = z0.min(z);
            x1 = x1.max(x);
            z1 = z1.max(z);
        }
        if x0 > x1 {
            (x0, z0, x1, z1) = (0.0, 0.0, 1.0, 1.0);
        }
        let (w, h) = (x1 - x0 + 2.0, z1 - z0 + 2.0);
        let scale = MAP_SIDE / w.max(h);
        Frame {
            scale,
            origin: (x0 - 1.0, z0 - 1.0),
            width: (w * scale).ceil(),
            height: (h * scale).ceil(),
        }
    }
}

/// The house's frame and its map as a PNG data URI (targets drawn by the simulator's map).
pub fn house_background(world: &World, targets: &[(f64, f64)]) -> anyhow::Result<(Frame, String)> {
    let g = &world.house.grid;
    let (wm, dm) = (g.nx as f64 * g.res, g.nz as f64 * g.res);
    let scale = MAP_SIDE / wm.max(dm);
    let img = housesim::topdown::map(&world.house, scale, &[], targets, None);
    let frame = Frame {
        scale,
        origin: (0.0, 0.0),
        width: img.width() as f64,
        height: img.height() as f64,
    };
    Ok((frame, png_uri(&img)?))
}

fn points(frame: &Frame, path: &[(f64, f64)]) -> String {
    let mut s = String::new();
    for &p in path {
        let (x, y) = frame.px(p);
        let _ = write!(s, "{x:.1},{y:.1} ");
    }
    s.trim_end().to_string()
}

/// The map as one `<svg class="map">`; `background` is a data URI or `None` for a blank canvas.
pub fn map_svg(frame: &Frame, background: Option<&str>, layers: &MapLayers) -> String {
    let (w, h) = (frame.width, frame.height);
    let mut s = format!(
        r##"<svg class="map" xmlns="http://www.w3.org/2000/svg" width="{w}" height="{h}" viewBox="0 0 {w} {h}" data-scale="{:.4}" data-ox="{:.3}" data-oz="{:.3}">"##,
        frame.scale, frame.origin.0, frame.origin.1
    );
    match background {
        Some(uri) => {
            let _ = write!(
                s,
                r##"<image href="{uri}" width="{w}" height="{h}" preserveAspectRatio="none"/>"##
            );
        }
        None => {
            let _ = write!(s, r##"<rect width="{w}" height="{h}" fill="#f3f3f0"/>"##);
        }
    }
    for (i, &t) in layers.targets.iter().enumerate() {
        let (x, y) = frame.px(t);
        let _ = write!(
            s,
            r##"<text x="{:.1}" y="{:.1}" class="tl">{}</text>"##,
            x + 7.0,
            y - 5.0,
            i + 1
        );
    }
    if layers.expert.len() > 1 {
        let _ = write!(
            s,
            r##"<polyline class="expert" points="{}" fill="none" stroke="{EXPERT}" stroke-width="5" stroke-opacity="0.55" stroke-linejoin="round"><title>expert path</title></polyline>"##,
            points(frame, layers.expert)
        );
    }
    if layers.agent.len() > 1 {
        let _ = write!(
            s,
            r##"<polyline class="agent" points="{}" fill="none" stroke="{AGENT}" stroke-width="2" stroke-linejoin="round"><title>agent path</title></polyline>"##,
            points(frame, layers.agent)
        );
    }
    if let Some(&p) = layers.agent.first().or(layers.expert.first()) {
        let (x, y) = frame.px(p);
        let _ = write!(
            s,
            r##"<circle cx="{x:.1}" cy="{y:.1}" r="5" fill="#14c83c" stroke="#000"><title>start</title></circle>"##
        );
    }
    for (k, (stop, p)) in layers.stops.iter().enumerate() {
        let (x, y) = frame.px(*p);
        let fill = if stop.success { "#16a34a" } else { "#dc2626" };
        let _ = write!(
            s,
            r##"<rect x="{:.1}" y="{:.1}" width="9" height="9" fill="{fill}" stroke="#fff"><title>{}</title></rect>"##,
            x - 4.5,
            y - 4.5,
            esc(&format!(
                "stop {} at step {}: subtask {} {} ({:.2} m)",
                k + 1,
                stop.step,
                stop.stage + 1,
                if stop.success { "succeeded" } else { "failed" },
                stop.distance
            ))
        );
    }
    s.push_str(r##"<circle class="cursor" r="6" cx="-20" cy="-20" fill="none" stroke="#000" stroke-width="2"/></svg>"##);
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn frame_and_layers() {
        let f = Frame::around([(1.0, 1.0), (5.0, 3.0)].into_iter());
        assert_eq!(f.px((0.0, 0.0)), (0.0, 0.0));
        assert!((f.width - MAP_SIDE).abs() < 1.0, "{f:?}");
        let stop = Stop {
            step: 4,
            stage: 0,
            distance: 0.5,
            success: true,
        };
        let s = map_svg(
            &f,
            None,
            &MapLayers {
                expert: &[(1.0, 1.0), (5.0, 3.0)],
                agent: &[(1.0, 1.0), (2.0, 2.0)],
                stops: &[(stop, (2.0, 2.0))],
                targets: &[(5.0, 3.0)],
            },
        );
        assert!(s.contains(r#"class="expert""#) && s.contains(r#"class="agent""#));
        assert!(s.contains("subtask 1 succeeded") && s.contains(r#"class="cursor""#));
    }
}
