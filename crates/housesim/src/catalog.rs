//! The vocabulary of the embedded houses: room types and per-room object category frequencies of
//! the real benchmark ([`lhvln::rooms`], counted from the HM3D scenes LH-VLN ships), and
//! the physical shape, size and placement rule of every object category.

use std::collections::BTreeMap;
use std::sync::OnceLock;

use anyhow::Context;

/// The benchmark's `room_objects.json` ([`lhvln::rooms::ROOM_OBJECTS_JSON`]), the source the
/// embedded houses draw from.
pub use lhvln::rooms::ROOM_OBJECTS_JSON;

/// One room type of the benchmark with its object frequencies.
#[derive(Debug, Clone)]
pub struct RoomType {
    /// Room label as in `"Region k: <label>"`, e.g. `"Living room"`.
    pub label: String,
    /// Number of labelled HM3D regions of this type (its prior weight).
    pub regions: u32,
    /// `(category, fraction of regions containing it)`, most frequent first.
    pub objects: Vec<(String, f64)>,
}

/// The parsed room/object catalog.
#[derive(Debug, Clone)]
pub struct Catalog {
    /// Room types in file order.
    pub rooms: Vec<RoomType>,
}

#[derive(serde::Deserialize)]
struct RawFile {
    rooms: BTreeMap<String, RawRoom>,
}

#[derive(serde::Deserialize)]
struct RawRoom {
    regions: u32,
    objects: serde_json::Map<String, serde_json::Value>,
}

impl Catalog {
    /// Parses a catalog from JSON text in the `room_objects.json` schema.
    pub fn parse(text: &str) -> anyhow::Result<Catalog> {
        let raw: RawFile = serde_json::from_str(text).context("room_objects.json: invalid JSON")?;
        let mut rooms = Vec::new();
        for (label, r) in raw.rooms {
            let mut objects = Vec::new();
            for (cat, v) in r.objects {
                let p = v.as_f64().with_context(|| {
                    format!("room_objects.json: rooms.{label:?}.objects.{cat:?} is not a number")
                })?;
                objects.push((cat, p));
            }
            objects.sort_by(|a, b| b.1.total_cmp(&a.1).then_with(|| a.0.cmp(&b.0)));
            rooms.push(RoomType {
                label,
                regions: r.regions,
                objects,
            });
        }
        Ok(Catalog { rooms })
    }

    /// The embedded catalog (parsed once).
    pub fn embedded() -> &'static Catalog {
        static CAT: OnceLock<Catalog> = OnceLock::new();
        CAT.get_or_init(|| Catalog::parse(ROOM_OBJECTS_JSON).expect("embedded room_objects.json"))
    }

    /// The room type with this label.
    pub fn room(&self, label: &str) -> Option<&RoomType> {
        self.rooms.iter().find(|r| r.label == label)
    }
}

/// 2-D footprint shape of an object (extruded between its bottom and top heights).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Shape {
    /// Axis-aligned box.
    Box,
    /// Vertical cylinder.
    Cylinder,
}

/// Where an object of a category goes in its room.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Placement {
    /// Standing against a wall (cabinets, beds, couches); blocks navigation.
    Wall,
    /// Free-standing away from walls (tables); blocks navigation.
    Center,
    /// In a room corner (lamps, plants); blocks navigation.
    Corner,
    /// Flat on the floor (rugs, mats); does not block.
    Floor,
    /// Mounted on a wall at eye height (pictures, mirrors, tvs); does not block.
    Hanging,
    /// Hanging from the ceiling (chandeliers); does not block.
    Ceiling,
    /// A small item on top of furniture of the same room (books, towels); falls back to the
    /// floor next to a wall when no host fits.
    OnTop,
}

/// Physical description of a category: shape, size and placement.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Physique {
    /// Footprint shape.
    pub shape: Shape,
    /// Placement rule.
    pub placement: Placement,
    /// Size along the wall (or x) in metres (diameter for cylinders).
    pub width: f64,
    /// Size away from the wall (or z) in metres.
    pub depth: f64,
    /// Height in metres (for `Hanging`/`Ceiling`: the vertical extent).
    pub height: f64,
    /// Bottom height above the floor for `Hanging`/`Ceiling`; 0 otherwise.
    pub lift: f64,
}

impl Physique {
    const fn new(shape: Shape, placement: Placement, w: f64, d: f64, h: f64, lift: f64) -> Self {
        Physique {
            shape,
            placement,
            width: w,
            depth: d,
            height: h,
            lift,
        }
    }

    /// Whether objects of this kind block navigation (and so shape the navigation grid).
    pub fn blocks(&self) -> bool {
        matches!(
            self.placement,
            Placement::Wall | Placement::Center | Placement::Corner | Placement::OnTop
        )
    }
}

/// A stable 64-bit FNV-1a hash of a string (used for per-category looks and seeds).
pub use lhvln::fnv1a;

/// The physique of a category: exact entries for common furniture, keyword rules otherwise.
pub fn physique(category: &str) -> Physique {
    use Placement::*;
    use Shape::*;
    let c = category;
    let has = |k: &str| c.contains(k);
    // Exact entries first.
    let exact = match c {
        "bed" => Some(Physique::new(Box, Wall, 1.6, 2.0, 0.55, 0.0)),
        "couch" | "sofa" => Some(Physique::new(Box, Wall, 2.0, 0.9, 0.85, 0.0)),
        "armchair" | "sofa chair" => Some(Physique::new(Box, Corner, 0.85, 0.85, 0.9, 0.0)),
        "table" | "dining table" | "dinner table" => {
            Some(Physique::new(Box, Center, 1.4, 0.9, 0.76, 0.0))
        }
        "coffee table" => Some(Physique::new(Box, Center, 1.0, 0.6, 0.45, 0.0)),
        "pool table" => Some(Physique::new(Box, Center, 2.2, 1.2, 0.8, 0.0)),
        "kitchen island" => Some(Physique::new(Box, Center, 1.8, 0.9, 0.92, 0.0)),
        "side table" | "nightstand" | "bed table" => {
            Some(Physique::new(Box, Corner, 0.5, 0.45, 0.55, 0.0))
        }
        "desk" | "computer desk" => Some(Physique::new(Box, Wall, 1.3, 0.7, 0.76, 0.0)),
        "toilet" => Some(Physique::new(Box, Wall, 0.42, 0.7, 0.78, 0.0)),
        "bathtub" => Some(Physique::new(Box, Wall, 1.7, 0.75, 0.58, 0.0)),
        "shower cabin" => Some(Physique::new(Box, Corner, 0.9, 0.9, 2.1, 0.0)),
        "sink" | "washbasin" | "sink cabinet" => {
            Some(Physique::new(Box, Wall, 0.65, 0.5, 0.88, 0.0))
        }
        "refrigerator" => Some(Physique::new(Box, Wall, 0.75, 0.7, 1.85, 0.0)),
        "mini fridge" => Some(Physique::new(Box, Wall, 0.5, 0.5, 0.85, 0.0)),
        "washing machine" | "washer-dryer" | "clothes dryer" | "dishwasher" => {
            Some(Physique::new(Box, Wall, 0.6, 0.6, 0.85, 0.0))
        }
        "oven" | "stove" | "oven and stove" => Some(Physique::new(Box, Wall, 0.6, 0.6, 0.9, 0.0)),
        "wardrobe" => Some(Physique::new(Box, Wall, 1.2, 0.6, 2.0, 0.0)),
        "fireplace" => Some(Physique::new(Box, Wall, 1.4, 0.45, 1.1, 0.0)),
        "garage door" => Some(Physique::new(Box, Hanging, 2.4, 0.06, 2.0, 0.05)),
        "tv" | "monitor" => Some(Physique::new(Box, Hanging, 1.1, 0.06, 0.65, 1.0)),
        "mirror" => Some(Physique::new(Box, Hanging, 0.6, 0.04, 0.9, 1.0)),
        "clock" | "dartboard" => Some(Physique::new(Cylinder, Hanging, 0.4, 0.4, 0.4, 1.6)),
        "chandelier" => Some(Physique::new(Cylinder, Ceiling, 0.7, 0.7, 0.5, 1.95)),
        "fan" => Some(Physique::new(Cylinder, Ceiling, 1.0, 1.0, 0.15, 2.3)),
        "plant" | "decorative plant" | "flowerpot" => {
            Some(Physique::new(Cylinder, Corner, 0.5, 0.5, 1.1, 0.0))
        }
        "lamp" => Some(Physique::new(Cylinder, Corner, 0.35, 0.35, 1.6, 0.0)),
        "trashcan" | "trash can" | "bin" | "bucket" => {
            Some(Physique::new(Cylinder, Corner, 0.35, 0.35, 0.45, 0.0))
        }
        "exercise ball" => Some(Physique::new(Cylinder, Corner, 0.6, 0.6, 0.6, 0.0)),
        "bicycle" => Some(Physique::new(Box, Wall, 1.7, 0.3, 1.0, 0.0)),
        "vacuum cleaner" => Some(Physique::new(Cylinder, Corner, 0.35, 0.35, 0.9, 0.0)),
        "ladder" | "ironing board" => Some(Physique::new(Box, Wall, 0.5, 0.15, 1.8, 0.0)),
        "radiator" | "heater" => Some(Physique::new(Box, Wall, 1.0, 0.12, 0.6, 0.0)),
        _ => None,
    };
    if let Some(p) = exact {
        return p;
    }
    if has("rug") || has("carpet") || has("mat") {
        return Physique::new(Box, Floor, 2.0, 1.4, 0.01, 0.0);
    }
    if has("picture")
        || has("painting")
        || has("poster")
        || has("board")
        || has("blinds")
        || has("frame")
    {
        return Physique::new(Box, Hanging, 0.8, 0.04, 0.6, 1.25);
    }
    if has("vent") || has("alarm") || has("electric box") || has("dispenser") || has("towel bar") {
        return Physique::new(Box, Hanging, 0.35, 0.08, 0.3, 1.5);
    }
    if has("handrail") || has("banister") || has("railing") || has("parapet") {
        return Physique::new(Box, Hanging, 1.8, 0.06, 0.08, 0.9);
    }
    if has("chair") || has("stool") || has("pouffe") {
        return Physique::new(Box, Corner, 0.5, 0.5, 0.9, 0.0);
    }
    if has("cabinet") || has("shelf") || has("drawers") || has("dresser") || has("rack") {
        return Physique::new(Box, Wall, 1.0, 0.45, 1.1, 0.0);
    }
    if has("counter") {
        return Physique::new(Box, Wall, 1.6, 0.6, 0.9, 0.0);
    }
    if has("table") || has("desk") {
        return Physique::new(Box, Center, 1.2, 0.7, 0.75, 0.0);
    }
    if has("equipment") || has("machine") || has("cart") || has("tool box") {
        return Physique::new(Box, Wall, 0.9, 0.6, 1.0, 0.0);
    }
    if has("lamp") {
        return Physique::new(Cylinder, OnTop, 0.25, 0.25, 0.45, 0.0);
    }
    if has("pipe")
        || has("hose")
        || has("motor")
        || has("opener")
        || has("shower")
        || has("tap")
        || has("faucet")
    {
        return Physique::new(Cylinder, Hanging, 0.2, 0.2, 0.45, 1.2);
    }
    if has("vase") || has("bottle") || has("can") || has("candle") || has("kettle") {
        return Physique::new(Cylinder, OnTop, 0.2, 0.2, 0.35, 0.0);
    }
    // Everything else: a small item on top of furniture, its size varied by the name.
    let h = fnv1a(c);
    let w = 0.25 + (h % 16) as f64 * 0.01;
    let d = 0.22 + ((h >> 4) % 12) as f64 * 0.01;
    let ht = 0.15 + ((h >> 8) % 20) as f64 * 0.01;
    let shape = if (h >> 12).is_multiple_of(3) {
        Cylinder
    } else {
        Box
    };
    Physique::new(shape, OnTop, w, d, ht, 0.0)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn embedded_catalog_has_the_benchmark_rooms() {
        let cat = Catalog::embedded();
        assert!(cat.rooms.len() >= 8, "{} room types", cat.rooms.len());
        let bath = cat.room("Bathroom").unwrap();
        assert!(bath.objects.iter().any(|(c, _)| c == "towel"));
        let mut all: Vec<&str> = cat
            .rooms
            .iter()
            .flat_map(|r| r.objects.iter().map(|(c, _)| c.as_str()))
            .collect();
        all.sort();
        all.dedup();
        assert!(all.len() >= 20);
    }

    #[test]
    fn physiques_are_sane() {
        for r in &Catalog::embedded().rooms {
            for (c, _) in &r.objects {
                let p = physique(c);
                assert!(p.width > 0.0 && p.depth > 0.0 && p.height > 0.0, "{c}");
                assert!(p.lift + p.height <= 2.6, "{c} sticks through the ceiling");
            }
        }
        assert_eq!(physique("bed").placement, Placement::Wall);
        assert_eq!(physique("towel").placement, Placement::OnTop);
    }

    #[test]
    fn bad_catalog_is_an_error() {
        let err =
            Catalog::parse(r#"{"rooms": {"Hall": {"regions": 1, "objects": {"lamp": "x"}}}}"#)
                .unwrap_err();
        assert!(format!("{err:#}").contains("lamp"));
    }
}
