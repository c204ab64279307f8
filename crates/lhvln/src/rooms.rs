//! The benchmark's room and object vocabulary: the room types of the HM3D scenes LH-VLN ships
//! and, per room type, which object categories occur in what share of its regions
//! (`data/room_objects.json`, counted from the scene lists of the benchmark).
//!
//! It is the benchmark's, not a simulator's: the embedded simulator draws its houses from it,
//! and the method's tiny tokenizer learns its instruction words from it.

/// The embedded `room_objects.json` (schema: `{"rooms": {label: {"regions": n, "objects":
/// {category: fraction}}}}`).
pub const ROOM_OBJECTS_JSON: &str = include_str!("../data/room_objects.json");
