//! The embedded simulator's side file `success/trial_1/fantasyvln_meta.json` ([`TaskMeta`]):
//! what the real data lacks (the room of every state, what each view shows), for the template
//! annotator. One definition for the writer (the simulator) and the reader (the method): an
//! unknown, renamed or missing field is an error on reading, never silence.

use std::path::Path;

use anyhow::{ensure, Context};
use serde::{Deserialize, Serialize};

/// Schema tag of [`TaskMeta`].
pub const META_SCHEMA: &str = "fantasyvln_meta/1";

/// `success/trial_1/fantasyvln_meta.json`.
///
/// ```text
/// { "schema": "fantasyvln_meta/1", "scene": "00012-...", "robot": "spot", "size": 366,
///   "rooms":   [ {"region": "0", "name": "Living room"}, ... ],            // every region
///   "objects": [ {"id": 3, "category": "towel", "region": "2",
///                 "center": [x, y, z], "height": 0.2}, ... ],              // every object
///   "steps": [                                                             // one per step folder, in order
///     { "folder": "-1_stop_for_towel", "stage": 0, "region": "4", "room": "Hall",
///       "distance": 7.31,                                                  // geodesic m to the stage target
///       "views": { "left":  {"rooms":   [{"region": "4", "name": "Hall", "pixels": 51234}],
///                            "objects": [{"id": 3, "category": "towel", "region": "2",
///                                         "pixels": 812, "distance": 2.41}]},
///                  "front": {...}, "right": {...} } } ] }
/// ```
/// The simulator lists objects and rooms per view when they cover at least
/// `max(20, size^2/2000)` pixels, most pixels first; `distance` of an object is the nearest
/// depth at which it is seen (m).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TaskMeta {
    /// [`META_SCHEMA`].
    pub schema: String,
    /// Scene id.
    pub scene: String,
    /// `spot` or `stretch`.
    pub robot: crate::Robot,
    /// View size (pixels).
    pub size: u32,
    /// Every region of the house.
    pub rooms: Vec<RoomMeta>,
    /// Every object of the house.
    pub objects: Vec<ObjectMeta>,
    /// One entry per step folder, in folder order.
    pub steps: Vec<StepMeta>,
}

/// A region of the house.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RoomMeta {
    /// Region id string.
    pub region: String,
    /// Room label.
    pub name: String,
}

/// An object of the house.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ObjectMeta {
    /// Object index.
    pub id: usize,
    /// Category.
    pub category: String,
    /// Region id string.
    pub region: String,
    /// Footprint centre `[x, y, z]` (y = bottom height).
    pub center: [f64; 3],
    /// Vertical extent (m).
    pub height: f64,
}

/// One step folder's metadata.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StepMeta {
    /// Folder name.
    pub folder: String,
    /// Subtask index.
    pub stage: usize,
    /// Region id the agent stands in (`null` outside every room).
    pub region: Option<String>,
    /// Its room label.
    pub room: Option<String>,
    /// Geodesic distance (m) to the stage's target.
    pub distance: f64,
    /// What each view shows.
    pub views: ViewsMeta,
}

/// Per-view visibility.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ViewsMeta {
    /// `left.png`.
    pub left: ViewMeta,
    /// `front.png`.
    pub front: ViewMeta,
    /// `right.png`.
    pub right: ViewMeta,
}

impl ViewsMeta {
    /// The views in left, front, right order.
    pub fn in_order(&self) -> [&ViewMeta; 3] {
        [&self.left, &self.front, &self.right]
    }
}

/// What one view shows.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ViewMeta {
    /// Rooms (walls and floor), most pixels first.
    pub rooms: Vec<RoomVis>,
    /// Objects, most pixels first.
    pub objects: Vec<ObjectVis>,
}

/// A room seen in a view.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RoomVis {
    /// Region id.
    pub region: String,
    /// Room label.
    pub name: String,
    /// Pixels covered.
    pub pixels: u32,
}

/// An object seen in a view.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ObjectVis {
    /// Object index.
    pub id: usize,
    /// Category.
    pub category: String,
    /// Region id.
    pub region: String,
    /// Pixels covered.
    pub pixels: u32,
    /// Nearest depth (m) at which it is seen.
    pub distance: f64,
}

impl TaskMeta {
    /// Parses the file's text; errors on another schema tag or any field that is not this
    /// type's.
    pub fn from_json(text: &str) -> anyhow::Result<TaskMeta> {
        let meta: TaskMeta = serde_json::from_str(text)?;
        ensure!(
            meta.schema == META_SCHEMA,
            "schema {:?} is not {META_SCHEMA:?}",
            meta.schema
        );
        Ok(meta)
    }

    /// Reads a `fantasyvln_meta.json`.
    pub fn read(path: &Path) -> anyhow::Result<TaskMeta> {
        let text =
            std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
        TaskMeta::from_json(&text).with_context(|| format!("parsing {}", path.display()))
    }
}
