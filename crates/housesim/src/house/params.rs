//! The size presets of generated houses: their geometry and the rules tasks in them follow.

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
