//! The simulator's per-step metadata (`success/trial_1/fantasyvln_meta.json`, written by the
//! embedded simulator; the real benchmark has none): per state, the current room and what each
//! view shows. The template annotator reads it.
//!
//! The file is [`lhvln::format::TaskMeta`], the one definition the simulator writes through; a
//! file that does not match it (a renamed or unknown field, another schema) is an error.

use std::collections::HashMap;
use std::path::Path;

use anyhow::{bail, Result};
use lhvln::format::meta::{TaskMeta, ViewMeta};
/// One object visible in a view.
#[derive(Debug, Clone, PartialEq)]
pub struct VisibleObject {
    /// Object category.
    pub category: String,
    /// Region id it stands in, when known.
    pub region: Option<String>,
    /// Room it stands in, when known.
    pub room: Option<String>,
    /// Distance from the agent in metres, when known.
    pub distance: Option<f64>,
}

/// Metadata of one state.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct StepMeta {
    /// Room the agent is in.
    pub room: Option<String>,
    /// Region id the agent is in.
    pub region: Option<String>,
    /// Geodesic distance (m) to the target of the current stage, when known.
    pub distance: Option<f64>,
    /// Visible objects of the left, front and right views.
    pub views: [Vec<VisibleObject>; 3],
}

/// Metadata of one trajectory, by step folder name.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct TrajectoryMeta {
    /// Per folder name.
    pub steps: HashMap<String, StepMeta>,
}

fn visible(view: &ViewMeta, rooms: &HashMap<&str, &str>) -> Vec<VisibleObject> {
    view.objects
        .iter()
        .map(|o| VisibleObject {
            category: o.category.clone(),
            region: Some(o.region.clone()),
            room: rooms.get(o.region.as_str()).map(|r| r.to_string()),
            distance: Some(o.distance),
        })
        .collect()
}

impl TrajectoryMeta {
    /// Reads the metadata file of a trajectory whose step folders are `folders`.
    pub fn load(path: &Path, folders: &[String]) -> Result<TrajectoryMeta> {
        let meta = TaskMeta::read(path)?;
        Self::from_meta(&meta, folders).map_err(|e| e.context(format!("in {}", path.display())))
    }

    /// The per-folder view of a parsed file; errors naming a step whose folder is not one of
    /// `folders`.
    pub fn from_meta(meta: &TaskMeta, folders: &[String]) -> Result<TrajectoryMeta> {
        let rooms: HashMap<&str, &str> = meta
            .rooms
            .iter()
            .map(|r| (r.region.as_str(), r.name.as_str()))
            .collect();
        let mut steps = HashMap::with_capacity(meta.steps.len());
        for (i, s) in meta.steps.iter().enumerate() {
            if !folders.contains(&s.folder) {
                bail!(
                    "field \"steps\"[{i}]: folder {:?} is not a step folder of the trajectory",
                    s.folder
                );
            }
            let room = s.room.clone().or_else(|| {
                s.region
                    .as_deref()
                    .and_then(|r| rooms.get(r).map(|n| n.to_string()))
            });
            steps.insert(
                s.folder.clone(),
                StepMeta {
                    room,
                    region: s.region.clone(),
                    distance: Some(s.distance),
                    views: s.views.in_order().map(|v| visible(v, &rooms)),
                },
            );
        }
        Ok(TrajectoryMeta { steps })
    }

    /// Metadata of a step folder.
    pub fn step(&self, folder: &str) -> Option<&StepMeta> {
        self.steps.get(folder)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const FILE: &str = r#"{"schema": "fantasyvln_meta/1", "scene": "00800-TEEsavR23oF", "robot": "spot",
        "size": 64,
        "rooms": [{"region": "0", "name": "Hall"}, {"region": "2", "name": "Bathroom"}],
        "objects": [{"id": 3, "category": "towel", "region": "2", "center": [1.0, 0.5, 2.0],
                     "height": 0.2}],
        "steps": [{"folder": "-1_stop_for_towel", "stage": 0, "region": "0", "room": "Hall",
                   "distance": 7.5,
                   "views": {"left": {"rooms": [], "objects": []},
                             "front": {"rooms": [{"region": "2", "name": "Bathroom", "pixels": 9}],
                                       "objects": [{"id": 3, "category": "towel", "region": "2",
                                                    "pixels": 812, "distance": 2.41}]},
                             "right": {"rooms": [], "objects": []}}}]}"#;

    #[test]
    fn reads_the_simulator_schema() {
        let folders = vec!["-1_stop_for_towel".to_string()];
        let m = TrajectoryMeta::from_meta(&TaskMeta::from_json(FILE).unwrap(), &folders).unwrap();
        let s = m.step("-1_stop_for_towel").unwrap();
        assert_eq!(s.room.as_deref(), Some("Hall"));
        assert_eq!(s.distance, Some(7.5));
        assert!(s.views[0].is_empty() && s.views[2].is_empty());
        let towel = &s.views[1][0];
        assert_eq!(towel.category, "towel");
        assert_eq!(towel.region.as_deref(), Some("2"));
        assert_eq!(towel.room.as_deref(), Some("Bathroom"));
        assert_eq!(towel.distance, Some(2.41));
        // A step of another trajectory is an error naming the field.
        let e = TrajectoryMeta::from_meta(&TaskMeta::from_json(FILE).unwrap(), &[]).unwrap_err();
        assert!(format!("{e:#}").contains("\"steps\"[0]"), "{e:#}");
    }

    /// A renamed field (what the hand-written reader turned into "nothing notable") is an error
    /// naming it, and so is another schema.
    #[test]
    fn a_renamed_field_is_an_error() {
        // (the field, its new name): the last occurrence is renamed (a view's object, the
        // stage distance, a view's object list).
        for (from, to) in [
            ("\"category\"", "\"name\""),
            ("\"distance\": 7.5", "\"dist\": 7.5"),
            ("\"objects\"", "\"visible\""),
        ] {
            let at = FILE.rfind(from).unwrap();
            let renamed = format!("{}{to}{}", &FILE[..at], &FILE[at + from.len()..]);
            let e = TaskMeta::from_json(&renamed).unwrap_err();
            let field = to.split('"').nth(1).unwrap();
            assert!(format!("{e:#}").contains(field), "{field}: {e:#}");
        }
        let e = TaskMeta::from_json(&FILE.replace("fantasyvln_meta/1", "fantasyvln_meta/2"))
            .unwrap_err();
        assert!(format!("{e:#}").contains("fantasyvln_meta/2"), "{e:#}");
    }
}
