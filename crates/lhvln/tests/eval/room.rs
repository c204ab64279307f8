//! The in-test environment: an open rectangular room (geodesic distance is Euclidean, walls
//! block forward moves) with point targets and a straight-line expert, episodes whose expert
//! actions are recorded on it, and an agent that plays a fixed script.

use std::sync::Arc;

use lhvln::{
    Action, Agent, Env, Episode, EpisodeKind, Observation, Pose, Privileged, Robot, Target, Views,
};
use rand::{Rng, SeedableRng};

/// An open room `[0, w] x [0, h]` (x, z); targets are points by category.
pub struct RoomEnv {
    w: f64,
    h: f64,
    targets: Vec<(String, [f64; 2])>,
    stage_targets: Vec<String>,
    pose: Pose,
    pub applied: Vec<Action>,
}

impl RoomEnv {
    pub fn new() -> RoomEnv {
        RoomEnv {
            w: 8.0,
            h: 6.0,
            targets: vec![
                ("bed".into(), [7.0, 5.0]),
                ("towel".into(), [1.0, 1.0]),
                ("towel".into(), [6.5, 1.0]),
                ("desk".into(), [4.0, 3.0]),
            ],
            stage_targets: vec![],
            pose: Pose {
                position: [0.0; 3],
                yaw_deg: 180,
            },
            applied: vec![],
        }
    }

    fn forward_dir(yaw: i32) -> [f64; 2] {
        let t = ((yaw - 180) as f64).to_radians();
        [-t.sin(), -t.cos()]
    }
}

impl Env for RoomEnv {
    fn reset(&mut self, episode: &Episode, start: Pose) -> anyhow::Result<()> {
        self.stage_targets = episode.targets.iter().map(|t| t.category.clone()).collect();
        self.pose = start;
        Ok(())
    }
    fn apply(&mut self, action: Action) -> anyhow::Result<()> {
        assert_ne!(action, Action::Stop, "stop is never a simulator step");
        self.applied.push(action);
        match action {
            Action::TurnLeft => self.pose.yaw_deg = Pose::wrap_yaw(self.pose.yaw_deg + 30),
            Action::TurnRight => self.pose.yaw_deg = Pose::wrap_yaw(self.pose.yaw_deg - 30),
            Action::MoveForward => {
                let d = Self::forward_dir(self.pose.yaw_deg);
                let x = self.pose.position[0] + 0.25 * d[0];
                let z = self.pose.position[2] + 0.25 * d[1];
                if (0.0..=self.w).contains(&x) && (0.0..=self.h).contains(&z) {
                    self.pose.position[0] = x;
                    self.pose.position[2] = z;
                }
            }
            Action::Stop => unreachable!(),
        }
        Ok(())
    }
    fn observe(&mut self) -> anyhow::Result<Observation> {
        let c = [
            (self.pose.position[0] * 30.0) as u8,
            (self.pose.position[2] * 30.0) as u8,
            0,
        ];
        let img = image::RgbImage::from_pixel(2, 2, image::Rgb(c));
        Ok(Observation {
            views: Arc::new(Views {
                left: img.clone(),
                front: img.clone(),
                right: img,
            }),
            pose: self.pose,
        })
    }
    fn pose(&self) -> Pose {
        self.pose
    }
    fn distance_to_target(&mut self, stage: usize) -> anyhow::Result<f64> {
        let cat = &self.stage_targets[stage];
        let [x, _, z] = self.pose.position;
        Ok(self
            .targets
            .iter()
            .filter(|(c, _)| c == cat)
            .map(|(_, p)| ((p[0] - x).powi(2) + (p[1] - z).powi(2)).sqrt())
            .fold(f64::INFINITY, f64::min))
    }
    fn expert_action(&mut self, stage: usize) -> anyhow::Result<Action> {
        if self.distance_to_target(stage)? < 1.0 {
            return Ok(Action::Stop);
        }
        let cat = self.stage_targets[stage].clone();
        let [x, _, z] = self.pose.position;
        let goal = self
            .targets
            .iter()
            .filter(|(c, _)| *c == cat)
            .min_by(|a, b| {
                let da = (a.1[0] - x).hypot(a.1[1] - z);
                let db = (b.1[0] - x).hypot(b.1[1] - z);
                da.total_cmp(&db)
            })
            .unwrap()
            .1;
        let f = Self::forward_dir(self.pose.yaw_deg);
        let (gx, gz) = (goal[0] - x, goal[1] - z);
        // Signed angle from forward to goal; positive = to the left (CCW seen from above, +Y).
        let cross = f[1] * gx - f[0] * gz;
        let dot = f[0] * gx + f[1] * gz;
        let ang = cross.atan2(dot).to_degrees();
        // A dead band slightly wider than half a turn, so that a goal at exactly 15 degrees
        // cannot make the expert alternate left and right forever.
        Ok(if ang > 15.0 + 1e-6 {
            Action::TurnLeft
        } else if ang < -15.0 - 1e-6 {
            Action::TurnRight
        } else {
            Action::MoveForward
        })
    }
    fn random_start(&mut self, seed: u64) -> anyhow::Result<Pose> {
        let mut r = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        Ok(Pose {
            position: [r.random_range(0.5..7.5), 0.0, r.random_range(0.5..5.5)],
            yaw_deg: Pose::wrap_yaw(30 * r.random_range(0..12)),
        })
    }
}

fn target(c: &str) -> Target {
    Target {
        category: c.into(),
        region: "0".into(),
        region_name: "Room".into(),
    }
}

/// An episode whose expert actions are recorded by running the env's expert from `start`.
pub fn episode(id: &str, cats: &[&str], start: [f64; 2], yaw: i32) -> Episode {
    let mut ep = Episode {
        id: id.into(),
        kind: EpisodeKind::Lh,
        robot: if id.len().is_multiple_of(2) {
            Robot::Spot
        } else {
            Robot::Stretch
        },
        scene: "00801-test".into(),
        instruction: format!("Go to the {}", cats.join(" then the ")),
        targets: cats.iter().map(|c| target(c)).collect(),
        gt_step: vec![],
        start: Some(Pose {
            position: [start[0], 0.0, start[1]],
            yaw_deg: yaw,
        }),
        expert_actions: None,
        task_dir: None,
    };
    let mut env = RoomEnv::new();
    env.reset(&ep, ep.start.unwrap()).unwrap();
    let mut actions = vec![];
    for stage in 0..cats.len() {
        let mut moves = 0u32;
        loop {
            let a = env.expert_action(stage).unwrap();
            actions.push(a);
            assert!(
                actions.len() < 2000,
                "{id}: the test expert does not reach stage {stage} (pose {:?})",
                env.pose
            );
            if a == Action::Stop {
                break;
            }
            env.apply(a).unwrap();
            moves += 1;
        }
        // The dataset's gt_step convention: #moves + 1 for target 0, #moves after.
        ep.gt_step.push(if stage == 0 { moves + 1 } else { moves });
    }
    ep.expert_actions = Some(actions);
    ep
}

/// Plays a fixed script of actions (then `stop`), recording what it was shown.
pub struct Script {
    actions: Vec<Action>,
    next: usize,
    pub seen_stops: Vec<usize>,
}

impl Script {
    pub fn new(actions: Vec<Action>) -> Script {
        Script {
            actions,
            next: 0,
            seen_stops: vec![],
        }
    }
}

impl Agent for Script {
    fn name(&self) -> String {
        "script".into()
    }
    fn act(
        &mut self,
        _obs: &Observation,
        stops: usize,
        p: Option<Privileged>,
    ) -> anyhow::Result<Action> {
        assert!(p.is_none(), "privileged info only on request");
        self.seen_stops.push(stops);
        let a = self.actions.get(self.next).copied().unwrap_or(Action::Stop);
        self.next += 1;
        Ok(a)
    }
}
