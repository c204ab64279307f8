//! One episode through `run_episode`: the official protocol's subtask ends, stop and step
//! counting, the step budget, oracle success, random starts, the recorded trace, and replay
//! without expert actions.

use lhvln::agents::{make_agent, ReplayAgent};
use lhvln::eval::{recorded_trace, run_episode, EvalOptions, StartMode};
use lhvln::metrics::{compute_buckets, IsrMode};
use lhvln::{Action, Env};

use crate::room::{episode, RoomEnv, Script};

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
