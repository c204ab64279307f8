//! The contract between the evaluation loop, environments and agents.
//!
//! The loop (see `eval`) owns the LH-VLN episode protocol: the dummy initial `stop`, the global
//! budget, stage bookkeeping and the metric record. An [`Env`] only moves the agent, renders the
//! three views and measures geodesic distance; an [`Agent`] only maps observations to actions.

use std::sync::Arc;

use image::RgbImage;

/// One discrete LH-VLN action (ids as `label_index` of the official `utils/agent.py`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Action {
    /// Ends the current subtask; no simulator step.
    Stop = 0,
    /// Rotate +30 degrees about +Y (counter-clockwise seen from above).
    TurnLeft = 1,
    /// Move 0.25 m forward, sliding along obstacles.
    MoveForward = 2,
    /// Rotate -30 degrees about +Y.
    TurnRight = 3,
}

impl Action {
    /// All actions in id order.
    pub const ALL: [Action; 4] = [
        Action::Stop,
        Action::TurnLeft,
        Action::MoveForward,
        Action::TurnRight,
    ];

    /// The numeric id (0 stop, 1 turn_left, 2 move_forward, 3 turn_right).
    pub fn id(self) -> usize {
        self as usize
    }

    /// The action for a numeric id.
    pub fn from_id(id: usize) -> Option<Action> {
        Action::ALL.get(id).copied()
    }

    /// The name used in step folder names and `trial_k.action` lists.
    pub fn name(self) -> &'static str {
        match self {
            Action::Stop => "stop",
            Action::TurnLeft => "turn_left",
            Action::MoveForward => "move_forward",
            Action::TurnRight => "turn_right",
        }
    }

    /// Parses a dataset action name; unknown names are an error naming the value.
    pub fn from_name(name: &str) -> Result<Action, UnknownAction> {
        Action::ALL
            .into_iter()
            .find(|a| a.name() == name)
            .ok_or_else(|| UnknownAction(name.to_string()))
    }
}

impl std::fmt::Display for Action {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// An action name that is none of `stop`, `turn_left`, `move_forward`, `turn_right`.
#[derive(Debug, Clone, thiserror::Error)]
#[error("unknown action name {0:?} (expected stop, turn_left, move_forward or turn_right)")]
pub struct UnknownAction(pub String);

/// Agent pose in Habitat world coordinates (Y up) with the NavGen yaw convention.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Pose {
    /// Position `[x, y, z]` in metres, Y up (as stored in `trial_k.pos`).
    pub position: [f64; 3],
    /// Heading in degrees in (-180, 180]; 180 is the identity rotation, `turn_left` adds 30.
    /// The world rotation about +Y is `radians(yaw_deg - 180)`.
    pub yaw_deg: i32,
}

impl Pose {
    /// Wraps a heading in degrees into (-180, 180].
    pub fn wrap_yaw(deg: i32) -> i32 {
        let mut d = deg.rem_euclid(360);
        if d > 180 {
            d -= 360;
        }
        d
    }

    /// The pose in the "standard" frame given to models: `[x, y, z, heading]` with x forward,
    /// y left, z up and heading in radians, CCW positive (spec `lhvln.md` section 2.9).
    pub fn standard(&self) -> [f64; 4] {
        let [x, y, z] = self.position;
        let heading = ((self.yaw_deg - 180) as f64).to_radians();
        let heading = heading.sin().atan2(heading.cos());
        [-z, -x, y, heading]
    }
}

/// The three RGB views of one step, in the official order.
#[derive(Debug, Clone)]
pub struct Views {
    /// Camera at yaw +60 degrees (to the agent's left).
    pub left: RgbImage,
    /// Camera at yaw 0.
    pub front: RgbImage,
    /// Camera at yaw -60 degrees.
    pub right: RgbImage,
}

/// What an agent receives after every action: the current views and its pose.
#[derive(Debug, Clone)]
pub struct Observation {
    /// The three current views (shared, so agents may keep history cheaply).
    pub views: Arc<Views>,
    /// The agent's current pose.
    pub pose: Pose,
}

/// A simulator that can host LH-VLN episodes (the embedded houses, or a remote Habitat).
pub trait Env {
    /// Places the agent at `start` in the episode's scene and sets the targets, one per stage.
    fn reset(&mut self, episode: &crate::Episode, start: Pose) -> anyhow::Result<()>;
    /// Executes a motion action (`Stop` is never passed: it is not a simulator step).
    fn apply(&mut self, action: Action) -> anyhow::Result<()>;
    /// Renders the three views at the current pose.
    fn observe(&mut self) -> anyhow::Result<Observation>;
    /// The current pose.
    fn pose(&self) -> Pose;
    /// Geodesic distance in metres from the agent to the nearest instance of stage `stage`'s
    /// target (`f64::INFINITY` if unreachable).
    fn distance_to_target(&mut self, stage: usize) -> anyhow::Result<f64>;
    /// The greedy geodesic follower's next action towards stage `stage`'s target (goal radius
    /// 1 m: `Stop` once within it).
    fn expert_action(&mut self, stage: usize) -> anyhow::Result<Action>;
    /// A random navigable start pose (the official harness's unseeded random start, seeded here).
    fn random_start(&mut self, seed: u64) -> anyhow::Result<Pose>;
}

/// Privileged information the loop hands only to agents that ask for it (the oracle).
#[derive(Debug, Clone, Copy)]
pub struct Privileged {
    /// The expert's next action at the current state.
    pub expert_action: Action,
}

/// A navigation policy.
pub trait Agent {
    /// A short name for reports (`random`, `oracle`, ...).
    fn name(&self) -> String;
    /// Called once per episode before the first observation. Conforming agents use only the
    /// instruction; `episode` also carries the expert trajectory for the `replay` agent. The
    /// default does nothing, for agents that keep no per-episode state.
    fn reset(&mut self, _episode: &crate::Episode) -> anyhow::Result<()> {
        Ok(())
    }
    /// Whether the loop should compute [`Privileged`] information each step (costs time).
    fn wants_privileged(&self) -> bool {
        false
    }
    /// The next action. `stops_so_far` is the number of `stop`s this agent has emitted in the
    /// episode (the agent can count them itself; success is never revealed).
    fn act(
        &mut self,
        obs: &Observation,
        stops_so_far: usize,
        privileged: Option<Privileged>,
    ) -> anyhow::Result<Action>;
    /// Extra fields the agent wants in its episode record (e.g. parse failures); default none.
    fn episode_notes(&mut self) -> serde_json::Map<String, serde_json::Value> {
        serde_json::Map::new()
    }
}
