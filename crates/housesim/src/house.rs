//! Procedural multi-room houses: a binary-space-partition floor plan, rooms typed from the
//! benchmark's room list, doors along a spanning tree of the adjacency graph (plus a few loops),
//! and furniture drawn from the per-room object frequencies, placed where it belongs without
//! cutting the navigable space apart.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::catalog::{physique, Catalog, Physique, Placement, Shape};
use crate::grid::Grid;
use crate::look::{object_look, scale, ObjLook};

/// Size preset of generated houses.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Preset {
    /// 3-5 rooms in about 9 x 7 m.
    Small,
    /// 6-9 rooms in about 15 x 11 m.
    Default,
    /// 3 rooms in about 6.5 x 5 m, large furniture as the only targets, short subtasks and an
    /// expert that stops facing the target: an easier visual task than LH-VLN's, for small
    /// models (the tiny model did not learn it in minutes on the old `hf` init; see the README).
    Studio,
    /// One open room of about 5.5 x 4.5 m holding six pieces of furniture that look nothing
    /// alike ([`ARENA_FURNITURE`]), the studio's task rules, consecutive targets in the same
    /// room: the target is mostly in one of the three views and `stop` has a clear cue. The
    /// quickstart's preset: its 16-minute run lifts the tiny policy just above random (README).
    Arena,
}

impl Preset {
    /// The preset's name as written in configs and on the command line.
    pub fn name(self) -> &'static str {
        match self {
            Preset::Small => "small",
            Preset::Default => "default",
            Preset::Studio => "studio",
            Preset::Arena => "arena",
        }
    }
}

impl std::str::FromStr for Preset {
    type Err = anyhow::Error;
    fn from_str(s: &str) -> anyhow::Result<Preset> {
        match s {
            "small" => Ok(Preset::Small),
            "default" => Ok(Preset::Default),
            "studio" => Ok(Preset::Studio),
            "arena" => Ok(Preset::Arena),
            _ => anyhow::bail!("unknown preset {s:?} (expected small, default, studio or arena)"),
        }
    }
}

/// Geometry constants of the houses.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HouseParams {
    /// Navigation grid cell size (m).
    pub res: f64,
    /// Agent radius (m).
    pub agent_radius: f64,
    /// Ceiling height (m).
    pub ceiling: f64,
    /// Wall thickness (m).
    pub wall: f64,
    /// Door width (m).
    pub door: f64,
    /// House width range (m, x).
    pub width: (f64, f64),
    /// House depth range (m, z).
    pub depth: (f64, f64),
    /// Number of rooms range (inclusive).
    pub rooms: (usize, usize),
    /// Smallest room side (m).
    pub min_side: f64,
    /// When set, every room holds exactly these categories (each once, where it fits) instead
    /// of the benchmark's per-room-type draw: a fixed palette of distinct looks.
    pub furniture: Option<&'static [&'static str]>,
    /// How tasks pick their targets and starts.
    pub tasks: TaskRules,
}

/// How the task generator picks targets and starts in a house.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TaskRules {
    /// Carried items are small objects standing on furniture where possible (LH-VLN's
    /// `Grab`/`Release` pattern); otherwise any target may be carried.
    pub small_carried: bool,
    /// Objects whose footprint (width x depth, m²) is smaller are never targets.
    pub min_target_area: f64,
    /// Least geodesic distance from the start to the first target (m).
    pub min_start_distance: f64,
    /// Least geodesic distance between consecutive targets (m).
    pub min_target_gap: f64,
    /// The expert stops once closer than this (m, geodesic; LH-VLN: 1 m, the success radius).
    pub goal_radius: f64,
    /// The expert turns to face the target before it stops (LH-VLN's does not), so that `stop`
    /// can be told from the front view.
    pub face_target: bool,
    /// Consecutive targets lie in different rooms (LH-VLN's rule; off in one-room houses).
    pub cross_rooms: bool,
}

impl HouseParams {
    /// The parameters of a preset.
    pub fn preset(p: Preset) -> HouseParams {
        let base = HouseParams {
            res: 0.05,
            agent_radius: 0.15,
            ceiling: 2.6,
            wall: 0.1,
            door: 1.0,
            width: (13.0, 17.0),
            depth: (9.5, 12.5),
            rooms: (6, 9),
            min_side: 2.6,
            furniture: None,
            tasks: TaskRules {
                small_carried: true,
                min_target_area: 0.0,
                min_start_distance: 3.0,
                min_target_gap: 2.5,
                goal_radius: crate::expert::GOAL_RADIUS,
                face_target: false,
                cross_rooms: true,
            },
        };
        let studio_tasks = TaskRules {
            small_carried: false,
            min_target_area: 0.25,
            min_start_distance: 2.0,
            min_target_gap: 2.0,
            goal_radius: 0.6,
            face_target: true,
            cross_rooms: true,
        };
        match p {
            Preset::Default => base,
            Preset::Small => HouseParams {
                width: (8.5, 10.5),
                depth: (6.5, 8.0),
                rooms: (3, 5),
                ..base
            },
            Preset::Studio => HouseParams {
                width: (6.0, 7.0),
                depth: (4.5, 5.5),
                rooms: (3, 3),
                tasks: studio_tasks,
                ..base
            },
            Preset::Arena => HouseParams {
                width: (5.0, 6.0),
                depth: (4.0, 5.0),
                rooms: (1, 1),
                furniture: Some(&ARENA_FURNITURE),
                tasks: TaskRules {
                    cross_rooms: false,
                    ..studio_tasks
                },
                ..base
            },
        }
    }
}

/// The arena's furniture: large categories whose colours and patterns differ at a glance.
pub const ARENA_FURNITURE: [&str; 6] = [
    "bed",
    "couch",
    "armchair",
    "wardrobe",
    "refrigerator",
    "plant",
];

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

    /// Room interiors kept free in front of doorways (1 m deep, door width + 0.6 m wide).
    fn door_zones(&self, room: usize) -> Vec<Rect> {
        let mut out = Vec::new();
        for d in &self.doors {
            if d.rooms.0 != room && d.rooms.1 != room {
                continue;
            }
            let o = &d.opening;
            let vertical_wall = o.w() < o.d(); // opening through a wall along z
            let zone = if vertical_wall {
                Rect {
                    x0: o.x0 - 1.0,
                    x1: o.x1 + 1.0,
                    z0: o.z0 - 0.3,
                    z1: o.z1 + 0.3,
                }
            } else {
                Rect {
                    x0: o.x0 - 0.3,
                    x1: o.x1 + 0.3,
                    z0: o.z0 - 1.0,
                    z1: o.z1 + 1.0,
                }
            };
            out.push(zone);
        }
        out
    }

    fn furnish(&mut self, rng: &mut ChaCha8Rng) {
        let catalog = Catalog::embedded();
        for r in 0..self.rooms.len() {
            let room = self.rooms[r].clone();
            let Some(rt) = catalog.room(&room.label) else {
                continue;
            };
            let zones = self.door_zones(r);
            let area = room.interior.area();
            let mut budget = ((area / 1.6).round() as usize).clamp(4, 18);
            let mut chosen: Vec<&str> = Vec::new();
            if let Some(palette) = self.params.furniture {
                chosen.extend(palette.iter().copied());
                budget = palette.len();
            } else {
                for (i, (cat, p)) in rt.objects.iter().enumerate() {
                    // The most frequent category always appears; others by their frequency.
                    if i == 0 || rng.random::<f64>() < *p {
                        chosen.push(cat);
                    }
                }
            }
            // Large furniture first so that small items find hosts.
            chosen.sort_by(|a, b| {
                let (pa, pb) = (physique(a), physique(b));
                let ka = (pa.placement == Placement::OnTop, -(pa.width * pa.depth));
                let kb = (pb.placement == Placement::OnTop, -(pb.width * pb.depth));
                ka.partial_cmp(&kb).unwrap_or(std::cmp::Ordering::Equal)
            });
            let mut placed = 0;
            for cat in chosen {
                if placed >= budget {
                    break;
                }
                if self.place(rng, &room, &zones, cat) {
                    placed += 1;
                }
            }
        }
    }

    /// Tries to place one object of `cat` in `room`; returns whether it was placed.
    fn place(&mut self, rng: &mut ChaCha8Rng, room: &Room, zones: &[Rect], cat: &str) -> bool {
        let phys = physique(cat);
        let it = room.interior;
        for _attempt in 0..24 {
            let cand = match phys.placement {
                Placement::Wall => wall_spot(rng, &it, &phys, 0.0),
                Placement::Hanging => wall_spot(rng, &it, &phys, 0.0),
                Placement::Corner => corner_spot(rng, &it, &phys),
                Placement::Center => center_spot(rng, &it, &phys, 0.85),
                Placement::Floor => center_spot(rng, &it, &phys, 0.5),
                Placement::Ceiling => {
                    let (cx, cz) = it.center();
                    let r = 0.5 * phys.width;
                    Some(Rect {
                        x0: cx - r,
                        x1: cx + r,
                        z0: cz - r,
                        z1: cz + r,
                    })
                }
                Placement::OnTop => self.host_spot(rng, room.id, &phys),
            };
            let Some(foot) = cand else {
                continue;
            };
            let (z0, z1, blocks) = match phys.placement {
                Placement::Hanging | Placement::Ceiling => {
                    (phys.lift, phys.lift + phys.height, false)
                }
                Placement::Floor => (0.0, phys.height, false),
                Placement::OnTop => {
                    let base = self.host_top(room.id, &foot).unwrap_or(0.0);
                    (base, base + phys.height, base == 0.0)
                }
                _ => (0.0, phys.height, true),
            };
            let obj = Object {
                id: self.objects.len(),
                category: cat.to_string(),
                room: room.id,
                shape: phys.shape,
                foot,
                z0,
                z1,
                blocks,
                look: object_look(cat),
                snap: None,
            };
            if !self.fits(&obj, zones, phys.placement) {
                continue;
            }
            if obj.blocks {
                let saved = self.grid.clone();
                let o2 = obj.clone();
                let bbox = [foot.x0, foot.z0, foot.x1, foot.z1];
                self.grid
                    .stamp_solid(bbox, self.params.agent_radius, |x, z| {
                        o2.footprint_distance(x, z)
                    });
                // Reject objects that cut off part of the navigable space.
                if self.grid.stray_cells() > 30 {
                    self.grid = saved;
                    continue;
                }
            }
            self.objects.push(obj);
            return true;
        }
        false
    }

    /// Whether `obj` fits: no overlap with objects of the same layer, off the door zones.
    fn fits(&self, obj: &Object, zones: &[Rect], placement: Placement) -> bool {
        let grow = |r: &Rect, m: f64| r.shrink(-m);
        match placement {
            Placement::OnTop if !obj.blocks => {
                // On a host: only avoid other items on the same host.
                !self.objects.iter().any(|o| {
                    o.room == obj.room
                        && !o.blocks
                        && o.z0 > 0.0
                        && o.foot.overlaps(&grow(&obj.foot, 0.05))
                })
            }
            Placement::Hanging => {
                !zones.iter().any(|z| z.overlaps(&obj.foot))
                    && !self.objects.iter().any(|o| {
                        !o.blocks
                            && o.z0 > 0.5
                            && o.z1 < 2.2
                            && o.foot.overlaps(&grow(&obj.foot, 0.1))
                    })
                    && !self.objects.iter().any(|o| {
                        o.blocks && o.z1 > obj.z0 && o.foot.overlaps(&grow(&obj.foot, 0.02))
                    })
            }
            Placement::Floor | Placement::Ceiling => !self
                .objects
                .iter()
                .any(|o| o.room == obj.room && o.z0 == obj.z0 && o.z1 == obj.z1 && !o.blocks),
            _ => {
                !zones.iter().any(|z| z.overlaps(&obj.foot))
                    && !self
                        .objects
                        .iter()
                        .any(|o| o.blocks && o.foot.overlaps(&grow(&obj.foot, 0.08)))
                    && !self.objects.iter().any(|o| {
                        // Do not cover hanging items with tall furniture.
                        !o.blocks
                            && o.z0 > 0.3
                            && o.z0 < obj.z1
                            && o.foot.overlaps(&grow(&obj.foot, 0.02))
                    })
            }
        }
    }

    fn hosts(&self, room: usize, phys: &Physique) -> Vec<usize> {
        self.objects
            .iter()
            .filter(|o| {
                o.room == room
                    && o.blocks
                    && o.shape == Shape::Box
                    && o.z1 >= 0.4
                    && o.z1 <= 1.2
                    && o.foot.w() >= phys.width + 0.05
                    && o.foot.d() >= phys.depth + 0.05
            })
            .map(|o| o.id)
            .collect()
    }

    fn host_spot(&self, rng: &mut ChaCha8Rng, room: usize, phys: &Physique) -> Option<Rect> {
        let hosts = self.hosts(room, phys);
        if hosts.is_empty() {
            // No furniture to put it on: a small blocking item on the floor by a wall.
            let it = self.rooms[room].interior;
            return wall_spot(rng, &it, phys, 0.0);
        }
        let h = &self.objects[hosts[rng.random_range(0..hosts.len())]];
        let x0 = rng.random_range(h.foot.x0..=h.foot.x1 - phys.width);
        let z0 = rng.random_range(h.foot.z0..=h.foot.z1 - phys.depth);
        Some(Rect {
            x0,
            z0,
            x1: x0 + phys.width,
            z1: z0 + phys.depth,
        })
    }

    fn host_top(&self, room: usize, foot: &Rect) -> Option<f64> {
        self.objects
            .iter()
            .find(|o| {
                o.room == room
                    && o.blocks
                    && o.shape == Shape::Box
                    && o.z1 <= 1.2
                    && o.foot.x0 <= foot.x0
                    && o.foot.x1 >= foot.x1
                    && o.foot.z0 <= foot.z0
                    && o.foot.z1 >= foot.z1
            })
            .map(|o| o.z1)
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

fn carve(grid: &mut Grid, r: &Rect, room: u8) {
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
fn split_plan(rng: &mut ChaCha8Rng, house: Rect, n: usize, min_side: f64) -> Vec<Rect> {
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
fn assign_labels(rng: &mut ChaCha8Rng, rects: &[Rect]) -> Vec<String> {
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
fn make_doors(rng: &mut ChaCha8Rng, rooms: &[Room], p: &HouseParams) -> Vec<Door> {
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
fn door_fixtures(doors: &[Door], p: &HouseParams) -> Vec<Object> {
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

fn wall_spot(rng: &mut ChaCha8Rng, it: &Rect, ph: &Physique, gap: f64) -> Option<Rect> {
    let side = rng.random_range(0..4);
    let (w, d) = (ph.width, ph.depth);
    // Sides 0 and 1 are the walls at min and max z; 2 and 3 the same with the axes swapped.
    let swapped = side >= 2;
    let orient = |r: Rect| if swapped { r.swap_axes() } else { r };
    let room = orient(*it);
    let along = room.w();
    if along < w + 0.1 || room.d() < d + 0.6 {
        return None;
    }
    let t = rng.random_range(0.05..=along - w - 0.05);
    let (z0, z1) = if side % 2 == 0 {
        (room.z0 + gap, room.z0 + gap + d)
    } else {
        (room.z1 - gap - d, room.z1 - gap)
    };
    Some(orient(Rect {
        x0: room.x0 + t,
        x1: room.x0 + t + w,
        z0,
        z1,
    }))
}

fn corner_spot(rng: &mut ChaCha8Rng, it: &Rect, ph: &Physique) -> Option<Rect> {
    let (w, d) = (ph.width, ph.depth);
    if it.w() < w + 0.8 || it.d() < d + 0.8 {
        return None;
    }
    let off = 0.04;
    // Corner 0 is at min x and min z; odd corners at max x, corners 2 and 3 at max z.
    let corner = rng.random_range(0..4);
    let (x0, x1) = if corner % 2 == 0 {
        (it.x0 + off, it.x0 + off + w)
    } else {
        (it.x1 - off - w, it.x1 - off)
    };
    let (z0, z1) = if corner < 2 {
        (it.z0 + off, it.z0 + off + d)
    } else {
        (it.z1 - off - d, it.z1 - off)
    };
    Some(Rect { x0, x1, z0, z1 })
}

fn center_spot(rng: &mut ChaCha8Rng, it: &Rect, ph: &Physique, margin: f64) -> Option<Rect> {
    let (mut w, mut d) = (ph.width, ph.depth);
    if rng.random::<bool>() {
        std::mem::swap(&mut w, &mut d);
    }
    let (lx, hx) = (it.x0 + margin, it.x1 - margin - w);
    let (lz, hz) = (it.z0 + margin, it.z1 - margin - d);
    if hx < lx || hz < lz {
        return None;
    }
    // Bias towards the middle of the room.
    let x0 = 0.5 * (rng.random_range(lx..=hx) + 0.5 * (lx + hx));
    let z0 = 0.5 * (rng.random_range(lz..=hz) + 0.5 * (lz + hz));
    Some(Rect {
        x0,
        z0,
        x1: x0 + w,
        z1: z0 + d,
    })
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

    #[test]
    fn objects_sit_in_their_rooms() {
        let h = House::generate(HouseParams::preset(Preset::Default), 7);
        for o in &h.objects {
            let (cx, cz) = o.foot.center();
            assert!(
                h.rooms[o.room].rect.contains(cx, cz),
                "{} outside room",
                o.category
            );
            assert!(o.z1 <= h.params.ceiling + 1e-9);
        }
    }
}
