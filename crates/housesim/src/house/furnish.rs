//! The furniture: each room's categories (the benchmark's per-room frequencies, or a fixed
//! palette), placed by kind (by a wall, in a corner, in the middle, on a host) off the door
//! zones, without overlap and without cutting the navigable space apart.

use rand::Rng;
use rand_chacha::ChaCha8Rng;

use super::{House, Object, Rect, Room};
use crate::catalog::{physique, Catalog, Physique, Placement, Shape};
use crate::look::object_look;

impl House {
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

    pub(super) fn furnish(&mut self, rng: &mut ChaCha8Rng) {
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
    use crate::house::{HouseParams, Preset};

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
