//! The doorways: a random spanning tree over the rooms that share a wall (plus a few loops),
//! each a door through the shared stretch, and the frames that make them read as doors.

use rand::Rng;
use rand_chacha::ChaCha8Rng;

use super::{snap01, Door, HouseParams, Object, Rect, Room};
use crate::catalog::Shape;
use crate::look::{scale, ObjLook};

/// A door through the wall rooms `ra` and `rb` share, when they touch and the shared stretch
/// fits a door with clearance; `None` otherwise. Walls at constant z are the walls at constant
/// x with the axes swapped.
fn shared_wall_door(rng: &mut ChaCha8Rng, ra: Rect, rb: Rect, p: &HouseParams) -> Option<Rect> {
    if let Some(x) = touching_side((ra.x0, ra.x1), (rb.x0, rb.x1)) {
        door_in_wall(rng, x, (ra.z0.max(rb.z0), ra.z1.min(rb.z1)), p)
    } else if let Some(z) = touching_side((ra.z0, ra.z1), (rb.z0, rb.z1)) {
        door_in_wall(rng, z, (ra.x0.max(rb.x0), ra.x1.min(rb.x1)), p).map(Rect::swap_axes)
    } else {
        None
    }
}

/// Where spans `a` and `b` of one axis meet end to start (either way round), if they do.
fn touching_side(a: (f64, f64), b: (f64, f64)) -> Option<f64> {
    let eps = 1e-6;
    if (a.1 - b.0).abs() < eps {
        Some(a.1)
    } else if (b.1 - a.0).abs() < eps {
        Some(a.0)
    } else {
        None
    }
}

/// A door across the wall at `x = wall`, centred at a random snapped point of the shared
/// stretch `(s0, s1)` along z, 0.4 from its ends; `None` when the stretch is too short.
fn door_in_wall(
    rng: &mut ChaCha8Rng,
    wall: f64,
    (s0, s1): (f64, f64),
    p: &HouseParams,
) -> Option<Rect> {
    if s1 - s0 < p.door + 0.8 {
        return None;
    }
    let c = snap01(rng.random_range(s0 + 0.4 + p.door / 2.0..=s1 - 0.4 - p.door / 2.0));
    let half = 0.5 * p.wall + 0.01;
    Some(Rect {
        x0: wall - half,
        x1: wall + half,
        z0: c - p.door / 2.0,
        z1: c + p.door / 2.0,
    })
}

/// Doors: a random spanning tree over adjacent rooms plus a few extra loops.
pub(super) fn make_doors(rng: &mut ChaCha8Rng, rooms: &[Room], p: &HouseParams) -> Vec<Door> {
    let mut cands: Vec<(usize, usize, Rect)> = Vec::new();
    for a in 0..rooms.len() {
        for b in a + 1..rooms.len() {
            if let Some(door) = shared_wall_door(rng, rooms[a].rect, rooms[b].rect, p) {
                cands.push((a, b, door));
            }
        }
    }
    // Random order Kruskal.
    for i in (1..cands.len()).rev() {
        let j = rng.random_range(0..=i);
        cands.swap(i, j);
    }
    let mut parent: Vec<usize> = (0..rooms.len()).collect();
    fn find(p: &mut [usize], x: usize) -> usize {
        let mut r = x;
        while p[r] != r {
            r = p[r];
        }
        p[x] = r;
        r
    }
    let mut doors = Vec::new();
    let mut extra = Vec::new();
    for (a, b, rect) in cands {
        let (fa, fb) = (find(&mut parent, a), find(&mut parent, b));
        if fa != fb {
            parent[fa] = fb;
            doors.push(Door {
                rooms: (a, b),
                opening: rect,
            });
        } else {
            extra.push((a, b, rect));
        }
    }
    for (a, b, rect) in extra {
        if rng.random::<f64>() < 0.25 {
            doors.push(Door {
                rooms: (a, b),
                opening: rect,
            });
        }
    }
    doors
}

/// Door lintels and frame posts (brown wood) so that doorways read as doors.
pub(super) fn door_fixtures(doors: &[Door], p: &HouseParams) -> Vec<Object> {
    let frame = [112, 72, 40];
    let look = ObjLook {
        color: frame,
        color2: scale(frame, 0.7),
        top: scale(frame, 1.1),
        pattern: crate::look::ObjPattern::Solid,
    };
    let mut out = Vec::new();
    let mut push = |foot: Rect, z0: f64, z1: f64| {
        out.push(Object {
            id: out.len(),
            category: "door frame".into(),
            room: usize::MAX,
            shape: Shape::Box,
            foot,
            z0,
            z1,
            blocks: false,
            look,
            snap: None,
        })
    };
    for d in doors {
        // The frame of a door through a wall at constant x; through a wall at constant z it is
        // the same with the axes swapped.
        let across_x = d.opening.w() < d.opening.d();
        let orient = |r: Rect| if across_x { r } else { r.swap_axes() };
        let o = orient(d.opening);
        let (lip, post) = (0.03, 0.07);
        let lintel = Rect {
            x0: o.x0 - lip,
            x1: o.x1 + lip,
            ..o
        };
        push(orient(lintel), 2.05, p.ceiling);
        for (z0, z1) in [(o.z0 - post, o.z0), (o.z1, o.z1 + post)] {
            push(orient(Rect { z0, z1, ..lintel }), 0.0, 2.05);
        }
    }
    out
}
