//! The floor plan: the house rectangle cut into rooms (binary space partition), the rooms'
//! labels, and their interiors carved into the grid.

use rand::Rng;
use rand_chacha::ChaCha8Rng;

use super::{snap01, Rect};
use crate::grid::Grid;

pub(super) fn carve(grid: &mut Grid, r: &Rect, room: u8) {
    for j in 0..grid.nz {
        for i in 0..grid.nx {
            let (cx, cz) = grid.center(i, j);
            if cx > r.x0 && cx < r.x1 && cz > r.z0 && cz < r.z1 {
                let k = grid.idx(i, j);
                grid.wall[k] = false;
                grid.solid[k] = false;
                grid.room[k] = room;
            }
        }
    }
}

/// Binary space partition of the house rectangle into `n` rooms.
pub(super) fn split_plan(rng: &mut ChaCha8Rng, house: Rect, n: usize, min_side: f64) -> Vec<Rect> {
    let mut rects = vec![house];
    while rects.len() < n {
        // Split the largest splittable rectangle across its longer side.
        let mut order: Vec<usize> = (0..rects.len()).collect();
        order.sort_by(|&a, &b| rects[b].area().total_cmp(&rects[a].area()).then(a.cmp(&b)));
        let Some(&k) = order
            .iter()
            .find(|&&k| rects[k].w().max(rects[k].d()) >= 2.0 * min_side)
        else {
            break;
        };
        // A cut along z is one along x with the axes swapped.
        let along_x = rects[k].w() >= rects[k].d();
        let orient = |r: Rect| if along_x { r } else { r.swap_axes() };
        let r = orient(rects[k]);
        let len = r.w();
        let lo = min_side.max(0.35 * len);
        let hi = (len - min_side).min(0.65 * len);
        let cut = snap01(rng.random_range(lo.min(hi)..=hi.max(lo)));
        let (a, b) = (
            orient(Rect {
                x1: r.x0 + cut,
                ..r
            }),
            orient(Rect {
                x0: r.x0 + cut,
                ..r
            }),
        );
        rects[k] = a;
        rects.push(b);
    }
    rects
}

/// Assigns room labels: the largest room is the living room; a kitchen, a bedroom and a
/// bathroom (the smallest room) come next; the rest are drawn from the other benchmark types.
pub(super) fn assign_labels(rng: &mut ChaCha8Rng, rects: &[Rect]) -> Vec<String> {
    let n = rects.len();
    let mut order: Vec<usize> = (0..n).collect();
    order.sort_by(|&a, &b| rects[b].area().total_cmp(&rects[a].area()).then(a.cmp(&b)));
    let mut labels = vec![String::new(); n];
    labels[order[0]] = "Living room".into();
    if n >= 2 {
        labels[order[n - 1]] = "Bathroom".into();
    }
    let mut rest: Vec<usize> = order[1..n.saturating_sub(1).max(1)].to_vec();
    // Shuffle the middle rooms so kitchens and bedrooms land on varied sizes.
    for i in (1..rest.len()).rev() {
        let j = rng.random_range(0..=i);
        rest.swap(i, j);
    }
    let required = ["Kitchen", "Bedroom"];
    let extra: [(&str, f64); 8] = [
        ("Bedroom", 3.0),
        ("Office", 2.0),
        ("Dining room", 1.5),
        ("Hall", 1.5),
        ("Bathroom", 1.0),
        ("Laundry room", 1.0),
        ("Garage", 0.8),
        ("Rec room", 0.8),
    ];
    let total: f64 = extra.iter().map(|e| e.1).sum();
    for (i, &r) in rest.iter().enumerate() {
        labels[r] = if i < required.len() {
            required[i].to_string()
        } else {
            let mut x = rng.random::<f64>() * total;
            let mut pick = extra[0].0;
            for (name, w) in extra {
                if x < w {
                    pick = name;
                    break;
                }
                x -= w;
            }
            pick.to_string()
        };
    }
    labels
}
