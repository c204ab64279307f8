//! The evaluation loop on a small in-test environment (an open rectangular room: geodesic
//! distance is Euclidean, walls block forward moves), checking the official protocol.

use std::sync::{Arc, Mutex};

use lhvln::agents::{make_agent, ReplayAgent};
use lhvln::eval::{evaluate, recorded_trace, run_episode, AgentFactory, EvalOptions, StartMode};
use lhvln::metrics::{compute_buckets, IsrMode};
use lhvln::EvalSummary;
use lhvln::{
    Action, Agent, Env, Episode, EpisodeKind, Observation, Pose, Privileged, Robot, Target, Views,
};
use rand::{Rng, SeedableRng};

/// An open room `[0, w] x [0, h]` (x, z); targets are points by category.
struct RoomEnv {
    w: f64,
    h: f64,
    targets: Vec<(String, [f64; 2])>,
    stage_targets: Vec<String>,
    pose: Pose,
    applied: Vec<Action>,
}

impl RoomEnv {
    fn new() -> RoomEnv {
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
fn episode(id: &str, cats: &[&str], start: [f64; 2], yaw: i32) -> Episode {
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
struct Script {
    actions: Vec<Action>,
    next: usize,
    seen_stops: Vec<usize>,
}

impl Script {
    fn new(actions: Vec<Action>) -> Script {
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

use Action::*;

#[test]
fn oracle_and_replay_succeed_on_every_subtask() {
    let ep = episode("ep_a", &["bed", "towel", "desk"], [2.0, 2.0], 180);
    let opts = EvalOptions::default();
    for name in ["oracle", "replay"] {
        let mut env = RoomEnv::new();
        let mut agent = make_agent(name, 0).unwrap();
        let r = run_episode(&mut env, agent.as_mut(), &ep, &opts).unwrap();
        assert_eq!(r.successes, vec![true; 3], "{name}");
        assert_eq!(r.oracle_successes, vec![true; 3], "{name}");
        assert_eq!(r.navigation_errors.len(), 3);
        assert!(r.navigation_errors.iter().all(|&e| e < 1.0));
        assert_eq!(r.gt_path.len(), 3);
        // Stage 0 counts its stop and equals gt_step; later stages count their stop on top.
        let g = &ep.gt_step;
        assert_eq!(
            r.navigation_steps,
            vec![i64::from(g[0]), i64::from(g[1]) + 1, i64::from(g[2]) + 1]
        );
        assert_eq!(r.extra["agent"], name);
        assert_eq!(r.extra["start"], "expert");
        let b = compute_buckets(&[r], IsrMode::Micro);
        assert_eq!(b["result"].sr, 1.0);
        assert_eq!(b["result"].csr, 1.0);
    }
}

#[test]
fn immediate_stops_end_each_subtask_and_count_as_steps() {
    let ep = episode("ep_b", &["bed", "towel"], [2.0, 2.0], 180);
    let mut env = RoomEnv::new();
    let mut agent = Script::new(vec![]);
    let r = run_episode(&mut env, &mut agent, &ep, &EvalOptions::default()).unwrap();
    assert!(env.applied.is_empty());
    assert_eq!(r.successes, vec![false, false]);
    assert_eq!(r.navigation_steps, vec![1, 1]);
    let d_bed = (5.0f64).hypot(3.0);
    let d_towel = (1.0f64).hypot(1.0);
    assert_eq!(r.navigation_errors, vec![d_bed, d_towel]);
    assert_eq!(r.gt_path, vec![d_bed, d_towel]);
    assert_eq!(r.extra["actions"], 2);
    // The agent counts only its own stops.
    assert_eq!(agent.seen_stops, vec![0, 1]);
}

#[test]
fn budget_counts_stops_and_adds_the_final_entries() {
    let ep = episode("ep_c", &["bed", "towel"], [2.0, 2.0], 180);
    // Forward until the budget: one stage attempted, the NE entry at exhaustion.
    let mut env = RoomEnv::new();
    let mut fwd = make_agent("forward", 0).unwrap();
    let r = run_episode(&mut env, fwd.as_mut(), &ep, &EvalOptions::default()).unwrap();
    assert_eq!(r.navigation_steps, vec![500]);
    assert_eq!(env.applied.len(), 500);
    assert_eq!(r.navigation_errors.len(), 1);
    assert_eq!(r.gt_path.len(), 1);
    assert_eq!(r.successes, vec![false, false]);

    // A stop exactly at the budget on a non-final stage: a 0-step entry and the next stage's
    // distance, as `actor` does.
    let opts = EvalOptions {
        max_steps: 3,
        ..EvalOptions::default()
    };
    let mut env = RoomEnv::new();
    let mut agent = Script::new(vec![TurnLeft, TurnLeft, Stop, MoveForward]);
    let r = run_episode(&mut env, &mut agent, &ep, &opts).unwrap();
    let d_bed = (5.0f64).hypot(3.0);
    let d_towel = (1.0f64).hypot(1.0);
    assert_eq!(r.navigation_steps, vec![3, 0]);
    assert_eq!(r.navigation_errors, vec![d_bed, d_towel]);
    assert_eq!(r.gt_path, vec![d_bed, d_towel]);
    assert_eq!(r.extra["actions"], 3);

    // A final stop exactly at the budget ends normally (no extra entries).
    let mut env = RoomEnv::new();
    let mut agent = Script::new(vec![TurnLeft, Stop, Stop]);
    let r = run_episode(&mut env, &mut agent, &ep, &opts).unwrap();
    assert_eq!(r.navigation_steps, vec![2, 1]);
    assert_eq!(r.navigation_errors.len(), 2);
}

#[test]
fn oracle_success_is_tracked_after_every_action() {
    // Start 1.5 m from the desk facing it (-z at yaw 180): two forwards reach 1.0 m (not < 1),
    // a third reaches 0.75 m, then turn around and walk away before stopping.
    let ep = episode("ep_d", &["desk"], [4.0, 4.5], 180);
    let mut env = RoomEnv::new();
    let mut agent = Script::new(vec![
        MoveForward,
        MoveForward,
        MoveForward,
        TurnLeft,
        TurnLeft,
        TurnLeft,
        TurnLeft,
        TurnLeft,
        TurnLeft,
        MoveForward,
        MoveForward,
        MoveForward,
        Stop,
    ]);
    let r = run_episode(&mut env, &mut agent, &ep, &EvalOptions::default()).unwrap();
    assert_eq!(r.oracle_successes, vec![true]);
    assert_eq!(r.successes, vec![false]);
    assert!(
        (r.navigation_errors[0] - 1.5).abs() < 1e-9,
        "{:?}",
        r.navigation_errors
    );
    assert_eq!(r.navigation_steps, vec![13]);
    let b = compute_buckets(&[r], IsrMode::Micro);
    assert_eq!((b["result"].sr, b["result"].osr), (0.0, 1.0));
}

#[test]
fn random_start_takes_one_forward_and_is_seeded() {
    let ep = episode("ep_e", &["bed"], [2.0, 2.0], 180);
    let opts = EvalOptions {
        start: StartMode::Random { seed: 7 },
        ..EvalOptions::default()
    };
    let run = || {
        let mut env = RoomEnv::new();
        let mut agent = make_agent("random", 3).unwrap();
        let r = run_episode(&mut env, agent.as_mut(), &ep, &opts).unwrap();
        (r, env.applied[0])
    };
    let (a, first) = run();
    let (b, _) = run();
    assert_eq!(first, MoveForward);
    assert_eq!(a.extra["start"], "random");
    assert_eq!(a.successes, b.successes);
    assert_eq!(a.navigation_steps, b.navigation_steps);
    assert_eq!(a.navigation_errors, b.navigation_errors);
    assert_eq!(a.gt_path, b.gt_path);
}

/// The record's `start_pose` and `action_trace` retrace the episode: replayed on a fresh env they
/// give the same moves and the same distance at the end (a random start, so the pose is the one
/// after the start's forward move).
#[test]
fn recorded_trace_retraces_the_episode() {
    let ep = episode("ep_t", &["bed", "towel"], [2.0, 2.0], 180);
    let opts = EvalOptions {
        start: StartMode::Random { seed: 5 },
        max_steps: 40,
        ..EvalOptions::default()
    };
    let mut env = RoomEnv::new();
    let mut agent = make_agent("random", 9).unwrap();
    let r = run_episode(&mut env, agent.as_mut(), &ep, &opts).unwrap();
    let (start, actions) = recorded_trace(&r)
        .unwrap()
        .expect("the loop records a trace");
    assert_eq!(actions.len() as i64, r.extra["actions"].as_i64().unwrap());
    let mut again = RoomEnv::new();
    again.reset(&ep, start).unwrap();
    let mut stage = 0;
    for &a in &actions {
        if a == Stop {
            stage += 1;
        } else {
            again.apply(a).unwrap();
        }
    }
    assert_eq!(
        again.applied,
        env.applied[1..],
        "moves after the start's forward"
    );
    let last = stage.min(ep.targets.len() - 1);
    assert_eq!(
        again.distance_to_target(last).unwrap(),
        *r.navigation_errors.last().unwrap()
    );

    let mut old = r.clone();
    old.extra.remove("action_trace");
    assert!(recorded_trace(&old).unwrap().is_none());
    let mut bad = r.clone();
    bad.extra.insert("action_trace".into(), "21x".into());
    let e = format!("{:#}", recorded_trace(&bad).unwrap_err());
    assert!(e.contains("action_trace") && e.contains("'x'"), "{e}");
}

#[test]
fn replay_without_expert_actions_is_an_error() {
    let mut ep = episode("ep_f", &["bed"], [2.0, 2.0], 180);
    ep.expert_actions = None;
    let mut env = RoomEnv::new();
    let mut agent = ReplayAgent::default();
    let e = format!(
        "{:#}",
        run_episode(&mut env, &mut agent, &ep, &EvalOptions::default()).unwrap_err()
    );
    assert!(e.contains("ep_f") && e.contains("expert actions"), "{e}");
    assert!(make_agent("smart", 0).is_err());
}

#[test]
fn evaluate_is_deterministic_across_parallelism() {
    let starts = [
        [1.0, 5.0],
        [3.0, 1.0],
        [7.0, 2.0],
        [2.5, 3.5],
        [6.0, 4.0],
        [0.5, 0.5],
    ];
    let eps: Vec<Episode> = starts
        .iter()
        .enumerate()
        .map(|(i, s)| {
            let cats: &[&str] = if i % 2 == 0 {
                &["bed", "towel"]
            } else {
                &["desk", "bed", "towel"]
            };
            episode(
                &format!("ep_{i}"),
                cats,
                *s,
                Pose::wrap_yaw(180 + 30 * i as i32),
            )
        })
        .collect();
    let opts = EvalOptions::default();
    let make_env = |_: &Episode| -> anyhow::Result<Box<dyn Env>> { Ok(Box::new(RoomEnv::new())) };
    for agent in ["oracle", "random"] {
        let make_agent = || make_agent(agent, 5);
        let seen = Mutex::new(vec![]);
        let on = |r: &lhvln::EpisodeRecord| {
            seen.lock().unwrap().push(r.episode.clone());
            Ok(())
        };
        let bar = indicatif::ProgressBar::hidden();
        let seq = evaluate(&eps, &make_env, &make_agent, &opts, 1, Some(&bar), &on).unwrap();
        let par = evaluate(&eps, &make_env, &make_agent, &opts, 3, None, &on).unwrap();
        assert_eq!(bar.position(), 6);
        assert_eq!(seen.lock().unwrap().len(), 12);
        assert_eq!(seq.records.len(), 6);
        for (a, b) in seq.records.iter().zip(&par.records) {
            assert_eq!(a.episode, b.episode);
            assert_eq!(a.successes, b.successes);
            assert_eq!(a.navigation_steps, b.navigation_steps);
            assert_eq!(a.navigation_errors, b.navigation_errors);
        }
        assert!(seq.actions > 0 && seq.aps() > 0.0);
        let m = compute_buckets(&seq.records, IsrMode::Micro);
        if agent == "oracle" {
            assert_eq!(m["result"].sr, 1.0);
            assert_eq!(m["result"].isr, 1.0);
        } else {
            assert!(m["result"].sr < 0.5);
        }
    }
}

/// An agent that is not `Send` (it holds an `Rc`), as a model agent holding device state may be.
struct NotSend {
    inner: Box<dyn Agent>,
    _rc: std::rc::Rc<()>,
}

impl Agent for NotSend {
    fn name(&self) -> String {
        "not-send".into()
    }
    fn reset(&mut self, episode: &Episode) -> anyhow::Result<()> {
        self.inner.reset(episode)
    }
    fn wants_privileged(&self) -> bool {
        true
    }
    fn act(
        &mut self,
        obs: &Observation,
        stops: usize,
        p: Option<Privileged>,
    ) -> anyhow::Result<Action> {
        self.inner.act(obs, stops, p)
    }
}

#[test]
fn agents_need_not_be_send_and_are_built_once_per_worker() {
    let eps: Vec<Episode> = (0..5)
        .map(|i| {
            episode(
                &format!("ns_{i}"),
                &["bed", "desk"],
                [1.0 + i as f64, 1.5],
                180,
            )
        })
        .collect();
    let built = std::sync::atomic::AtomicUsize::new(0);
    let make = || -> anyhow::Result<Box<dyn Agent>> {
        built.fetch_add(1, std::sync::atomic::Ordering::SeqCst);
        Ok(Box::new(NotSend {
            inner: make_agent("oracle", 0)?,
            _rc: std::rc::Rc::new(()),
        }))
    };
    for jobs in [1, 2] {
        built.store(0, std::sync::atomic::Ordering::SeqCst);
        let s = evaluate_in_rooms(&eps, &make, jobs).unwrap();
        assert!(
            built.load(std::sync::atomic::Ordering::SeqCst) <= jobs,
            "one agent per worker"
        );
        let ids: Vec<&str> = s.records.iter().map(|r| r.episode.as_str()).collect();
        assert_eq!(
            ids,
            ["ns_0", "ns_1", "ns_2", "ns_3", "ns_4"],
            "records in episode order"
        );
        assert!(s.records.iter().all(|r| r.successes == [true, true]));
        assert!(s.records.iter().all(|r| r.extra["agent"] == "not-send"));
    }
}

#[test]
fn a_failing_episode_stops_the_run_with_its_id() {
    let mut eps: Vec<Episode> = (0..4)
        .map(|i| episode(&format!("f_{i}"), &["bed"], [2.0, 2.0], 180))
        .collect();
    eps[2].expert_actions = None;
    let make = || make_agent("replay", 0);
    for jobs in [1, 3] {
        let e = evaluate_in_rooms(&eps, &make, jobs).unwrap_err();
        let e = format!("{e:#}");
        assert!(e.contains("f_2") && e.contains("expert actions"), "{e}");
    }
}

/// [`evaluate`] of `eps` in fresh [`RoomEnv`]s over `jobs` workers, with default options, no
/// progress bar and records dropped.
fn evaluate_in_rooms(
    eps: &[Episode],
    make_agent: &AgentFactory<'_>,
    jobs: usize,
) -> anyhow::Result<EvalSummary> {
    let make_env = |_: &Episode| -> anyhow::Result<Box<dyn Env>> { Ok(Box::new(RoomEnv::new())) };
    let on = |_: &lhvln::EpisodeRecord| Ok(());
    evaluate(
        eps,
        &make_env,
        make_agent,
        &EvalOptions::default(),
        jobs,
        None,
        &on,
    )
}
