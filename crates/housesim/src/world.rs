//! A simulated house ready for episodes: the house, its renderer and a cache of geodesic
//! distance fields per target (category, region).

use std::collections::HashMap;
use std::sync::{Arc, Mutex};

use anyhow::bail;
use image::RgbImage;
use lhvln::{Robot, Views};

use crate::geodesic::DistanceField;
use crate::house::{House, Object};
use crate::motion::AgentState;
use crate::render::{Camera, Renderer, Visibility};

/// View yaw offsets (degrees) of `left`, `front`, `right`.
pub const VIEW_OFFSETS_DEG: [f64; 3] = [60.0, 0.0, -60.0];

/// A house with its renderer and distance-field cache.
pub struct World {
    /// The house.
    pub house: House,
    /// Its renderer.
    pub renderer: Renderer,
    fields: Mutex<HashMap<(String, String), Arc<DistanceField>>>,
}

impl World {
    /// Wraps a house.
    pub fn new(house: House) -> World {
        let renderer = Renderer::new(&house);
        World {
            house,
            renderer,
            fields: Mutex::new(HashMap::new()),
        }
    }

    /// The reachable instances of `category` in region `region` (those that snapped to a
    /// navigable cell); an unknown target is an error naming it.
    fn reachable_instances(&self, category: &str, region: &str) -> anyhow::Result<Vec<&Object>> {
        let found: Vec<&Object> = self
            .house
            .objects
            .iter()
            .filter(|o| o.category == category && o.room.to_string() == region)
            .filter(|o| o.snap.is_some())
            .collect();
        if found.is_empty() {
            bail!(
                "target {category:?} in region {region:?}: no such reachable object in this house ({} rooms)",
                self.house.rooms.len()
            );
        }
        Ok(found)
    }

    /// Navigable cells the instances of `category` in region `region` snap to; an unknown
    /// target is an error naming it.
    pub fn target_cells(&self, category: &str, region: &str) -> anyhow::Result<Vec<usize>> {
        let found = self.reachable_instances(category, region)?;
        Ok(found.iter().filter_map(|o| o.snap).collect())
    }

    /// The (cached) distance field of a target.
    pub fn field(&self, category: &str, region: &str) -> anyhow::Result<Arc<DistanceField>> {
        let key = (category.to_string(), region.to_string());
        if let Some(f) = self.fields.lock().expect("field cache").get(&key) {
            return Ok(f.clone());
        }
        let cells = self.target_cells(category, region)?;
        let f = Arc::new(DistanceField::compute(&self.house.grid, &cells));
        self.fields
            .lock()
            .expect("field cache")
            .insert(key, f.clone());
        Ok(f)
    }

    /// How the expert ends a subtask at (`category`, `region`), as the house's task rules say.
    pub fn finish(&self, category: &str, region: &str) -> anyhow::Result<crate::expert::Finish> {
        let rules = self.house.params.tasks;
        let face = if rules.face_target {
            let found = self.reachable_instances(category, region)?;
            found.iter().map(|o| o.foot.center()).collect()
        } else {
            Vec::new()
        };
        Ok(crate::expert::Finish {
            radius: rules.goal_radius,
            face,
        })
    }

    /// Geodesic distance from a state to the target of `field`.
    pub fn distance(&self, field: &DistanceField, s: &AgentState) -> f64 {
        field.at(&self.house.grid, s.x, s.z)
    }

    /// Renders the three views at `s` for `robot` at `size x size`; with `vis`, also what each
    /// view shows.
    pub fn views(
        &self,
        s: &AgentState,
        robot: Robot,
        size: u32,
        vis: Option<&mut [Visibility; 3]>,
    ) -> Views {
        let mut imgs = [
            RgbImage::new(size, size),
            RgbImage::new(size, size),
            RgbImage::new(size, size),
        ];
        let mut vis = vis;
        for (k, img) in imgs.iter_mut().enumerate() {
            let cam = Camera {
                x: s.x,
                z: s.z,
                height: robot.camera_height(),
                theta: s.heading() + VIEW_OFFSETS_DEG[k].to_radians(),
            };
            let v = vis.as_deref_mut().map(|v| &mut v[k]);
            self.renderer.render(&cam, img, v);
        }
        let [left, front, right] = imgs;
        Views { left, front, right }
    }
}
