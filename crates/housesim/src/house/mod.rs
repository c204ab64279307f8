//! Procedural multi-room houses: a binary-space-partition floor plan, rooms typed from the
//! benchmark's room list, doors along a spanning tree of the adjacency graph (plus a few loops),
//! and furniture drawn from the per-room object frequencies, placed where it belongs without
//! cutting the navigable space apart.
//!
//! The files: `params` (the presets: geometry and task rules), `plan` (the floor plan: the
//! rooms' rectangles and labels), `doors` (the doorways and their frames) and `furnish` (the
//! furniture and where it may stand); this one holds the house's parts, the generation that
//! runs them in order and the snapping of objects to the navigable space.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::catalog::{physique, Shape};
use crate::grid::Grid;
use crate::look::ObjLook;

mod doors;
mod furnish;
mod params;
mod plan;

use doors::{door_fixtures, make_doors};
use plan::{assign_labels, carve, split_plan};

pub use params::{HouseParams, Preset, TaskRules, ARENA_FURNITURE};

/// An axis-aligned rectangle `[x0, x1] x [z0, z1]` in metres.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Rect {
    /// Min x.
    pub x0: f64,
    /// Min z.
    pub z0: f64,
    /// Max x.
    pub x1: f64,
    /// Max z.
    pub z1: f64,
}

impl Rect {
    /// The same rectangle with x and z exchanged.
    fn swap_axes(self) -> Rect {
        Rect {
            x0: self.z0,
            x1: self.z1,
            z0: self.x0,
            z1: self.x1,
        }
    }
    /// Width along x.
    pub fn w(&self) -> f64 {
        self.x1 - self.x0
    }
    /// Depth along z.
    pub fn d(&self) -> f64 {
        self.z1 - self.z0
    }
    /// Area.
    pub fn area(&self) -> f64 {
        self.w() * self.d()
    }
    /// Shrinks by `m` on every side.
    pub fn shrink(&self, m: f64) -> Rect {
        Rect {
            x0: self.x0 + m,
            z0: self.z0 + m,
            x1: self.x1 - m,
            z1: self.z1 - m,
        }
    }
    /// Whether two rectangles overlap (open intervals).
    pub fn overlaps(&self, o: &Rect) -> bool {
        self.x0 < o.x1 && o.x0 < self.x1 && self.z0 < o.z1 && o.z0 < self.z1
    }
    /// Whether `(x, z)` is inside (closed).
    pub fn contains(&self, x: f64, z: f64) -> bool {
        x >= self.x0 && x <= self.x1 && z >= self.z0 && z <= self.z1
    }
    /// Centre.
    pub fn center(&self) -> (f64, f64) {
        (0.5 * (self.x0 + self.x1), 0.5 * (self.z0 + self.z1))
    }
}

/// One room (a region of the scene).
#[derive(Debug, Clone)]
pub struct Room {
    /// Region index (its id string is the decimal index).
    pub id: usize,
    /// Room label, e.g. `"Kitchen"`.
    pub label: String,
    /// Floor-plan cell of the room (wall centre lines).
    pub rect: Rect,
    /// Free interior (inside the walls).
    pub interior: Rect,
}

/// A doorway between two rooms.
#[derive(Debug, Clone)]
pub struct Door {
    /// The two room indices.
    pub rooms: (usize, usize),
    /// The carved opening (through the wall).
    pub opening: Rect,
}

/// A placed object (or a fixture such as a door frame).
#[derive(Debug, Clone)]
pub struct Object {
    /// Index in [`House::objects`] (fixtures: index in [`House::fixtures`]).
    pub id: usize,
    /// Category name.
    pub category: String,
    /// Room index.
    pub room: usize,
    /// Footprint shape.
    pub shape: Shape,
    /// Footprint bounding box (the cylinder's is its circumscribed square).
    pub foot: Rect,
    /// Bottom height (m).
    pub z0: f64,
    /// Top height (m).
    pub z1: f64,
    /// Whether it blocks navigation.
    pub blocks: bool,
    /// Appearance.
    pub look: ObjLook,
    /// Navigable grid cell (linear index) the object's centre snaps to, when it can be a target.
    pub snap: Option<usize>,
}

impl Object {
    /// Signed 2-D distance from `(x, z)` to the footprint (negative inside).
    pub fn footprint_distance(&self, x: f64, z: f64) -> f64 {
        let (cx, cz) = self.foot.center();
        match self.shape {
            Shape::Cylinder => ((x - cx).powi(2) + (z - cz).powi(2)).sqrt() - 0.5 * self.foot.w(),
            Shape::Box => {
                let dx = (x - cx).abs() - 0.5 * self.foot.w();
                let dz = (z - cz).abs() - 0.5 * self.foot.d();
                let out = (dx.max(0.0).powi(2) + dz.max(0.0).powi(2)).sqrt();
                out + dx.max(dz).min(0.0)
            }
        }
    }
}

/// A generated house.
#[derive(Debug, Clone)]
pub struct House {
    /// Geometry constants.
    pub params: HouseParams,
    /// Rooms (regions), index = region id.
    pub rooms: Vec<Room>,
    /// Doorways.
    pub doors: Vec<Door>,
    /// Objects (potential targets).
    pub objects: Vec<Object>,
    /// Door frames and lintels (rendered, never targets).
    pub fixtures: Vec<Object>,
    /// The navigation grid.
    pub grid: Grid,
}

/// Margin between the raster border and the house's outer walls (m).
const MARGIN: f64 = 0.2;

fn snap01(v: f64) -> f64 {
    (v * 10.0).round() / 10.0
}

impl House {
    /// Generates the house of `seed` with the given parameters (a pure function of both).
    pub fn generate(params: HouseParams, seed: u64) -> House {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let width = snap01(rng.random_range(params.width.0..=params.width.1));
        let depth = snap01(rng.random_range(params.depth.0..=params.depth.1));
        let n_rooms = rng.random_range(params.rooms.0..=params.rooms.1);
        let rects = split_plan(
            &mut rng,
            Rect {
                x0: MARGIN,
                z0: MARGIN,
                x1: MARGIN + width,
                z1: MARGIN + depth,
            },
            n_rooms,
            params.min_side,
        );
        let labels = assign_labels(&mut rng, &rects);
        let nx = ((width + 2.0 * MARGIN) / params.res).ceil() as usize;
        let nz = ((depth + 2.0 * MARGIN) / params.res).ceil() as usize;
        let mut grid = Grid::new(params.res, nx, nz);
        let rooms: Vec<Room> = rects
            .iter()
            .zip(labels)
            .enumerate()
            .map(|(id, (r, label))| Room {
                id,
                label,
                rect: *r,
                interior: r.shrink(0.5 * params.wall),
            })
            .collect();
        for room in &rooms {
            carve(&mut grid, &room.interior, room.id as u8);
        }
        let doors = make_doors(&mut rng, &rooms, &params);
        for d in &doors {
            // Each half of the opening belongs to the room on its side.
            for j in 0..grid.nz {
                for i in 0..grid.nx {
                    let (cx, cz) = grid.center(i, j);
                    if d.opening.contains(cx, cz) {
                        let k = grid.idx(i, j);
                        grid.wall[k] = false;
                        grid.solid[k] = false;
                        let (a, b) = d.rooms;
                        let ra = &rooms[a].rect;
                        grid.room[k] = if ra.contains(cx, cz) {
                            a as u8
                        } else {
                            b as u8
                        };
                    }
                }
            }
        }
        grid.erode(params.agent_radius);
        let fixtures = door_fixtures(&doors, &params);
        let mut house = House {
            params,
            rooms,
            doors,
            objects: Vec::new(),
            fixtures,
            grid,
        };
        house.furnish(&mut rng);
        house.grid.keep_largest_component();
        house.grid.compute_clearance();
        house.snap_objects();
        house
    }

    /// Snaps every object's centre to the nearest navigable cell of its room (within 2.5 m).
    fn snap_objects(&mut self) {
        let g = &self.grid;
        let max_r = (2.5 / g.res) as isize;
        for o in &mut self.objects {
            let (cx, cz) = o.foot.center();
            let Some((ci, cj)) = g.cell(cx, cz) else {
                continue;
            };
            let mut best: Option<(f64, usize)> = None;
            for r in 0..=max_r {
                // Search rings outward; stop after the ring beyond the first hit.
                for dj in -r..=r {
                    for di in -r..=r {
                        if di.abs() != r && dj.abs() != r {
                            continue;
                        }
                        let (i, j) = (ci as isize + di, cj as isize + dj);
                        if i < 0 || j < 0 || i >= g.nx as isize || j >= g.nz as isize {
                            continue;
                        }
                        let k = g.idx(i as usize, j as usize);
                        if g.nav[k] && g.room[k] == o.room as u8 {
                            let (x, z) = g.center_of(k);
                            let d = (x - cx).powi(2) + (z - cz).powi(2);
                            if best.is_none_or(|(bd, bk)| d < bd || (d == bd && k < bk)) {
                                best = Some((d, k));
                            }
                        }
                    }
                }
                if let Some((bd, _)) = best {
                    if (r as f64 * g.res).powi(2) > bd + 2.0 * g.res * g.res {
                        break;
                    }
                }
            }
            o.snap = best.map(|(_, k)| k);
        }
    }

    /// The room index at world point `(x, z)`, if any.
    pub fn room_at(&self, x: f64, z: f64) -> Option<usize> {
        let r = self.grid.room_at(x, z);
        (r != crate::grid::NO_ROOM).then_some(r as usize)
    }

    /// Objects that can be navigation targets (they snap to the navigable space).
    /// Objects smaller than the preset's `min_target_area` are left out.
    pub fn targetable(&self) -> impl Iterator<Item = &Object> {
        let min_area = self.params.tasks.min_target_area;
        self.objects.iter().filter(move |o| {
            let p = physique(&o.category);
            o.snap.is_some() && p.width * p.depth >= min_area
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn houses_are_deterministic_and_connected() {
        for seed in 0..4 {
            let p = HouseParams::preset(if seed % 2 == 0 {
                Preset::Default
            } else {
                Preset::Small
            });
            let a = House::generate(p, seed);
            let b = House::generate(p, seed);
            assert_eq!(a.grid.nav, b.grid.nav);
            assert_eq!(a.objects.len(), b.objects.len());
            assert!(a.rooms.len() >= 3);
            assert!(a.doors.len() + 1 >= a.rooms.len());
            assert_eq!(
                a.grid.components().1.len(),
                1,
                "seed {seed}: navigable space is split"
            );
            // Every room has navigable floor.
            for r in &a.rooms {
                let cells = (0..a.grid.nav.len())
                    .filter(|&k| a.grid.nav[k] && a.grid.room[k] == r.id as u8)
                    .count();
                assert!(
                    cells > 100,
                    "seed {seed}: room {} ({}) has {cells} navigable cells",
                    r.id,
                    r.label
                );
            }
            assert!(
                a.targetable().count() >= 2 * a.rooms.len(),
                "seed {seed}: few targets"
            );
        }
    }
}
