//! Replays a record's actions in the embedded simulator with the evaluation loop's stage
//! bookkeeping: the pose, stage and geodesic distance to the current target at every state, the
//! outcome of every stop, and the three views at the states the page shows. The replay is
//! checked against the record (each stop's distance and success), so a page never shows a path
//! the evaluation did not take without saying so.

use std::collections::{BTreeMap, BTreeSet};
use std::sync::Arc;

use housesim::{HouseEnv, World};
use lhvln::{Action, Env, Episode, EpisodeRecord, Pose, Views};

/// The success radius of the evaluation (metres, strict `<`).
pub const SUCCESS_DISTANCE: f64 = 1.0;

/// One state of the replay (state `i` is the observation before action `i`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct State {
    /// World x (metres).
    pub x: f64,
    /// World z (metres).
    pub z: f64,
    /// Heading in degrees (the dataset's yaw convention).
    pub yaw_deg: i32,
    /// The subtask being attempted.
    pub stage: usize,
    /// Geodesic distance to that subtask's target (metres).
    pub distance: f64,
}

/// One `stop` and how it ended its subtask.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Stop {
    /// Index of the stop action (the state it was taken at).
    pub step: usize,
    /// The subtask it ended.
    pub stage: usize,
    /// Distance to that subtask's target at the stop.
    pub distance: f64,
    /// Within the success radius.
    pub success: bool,
}

/// A replayed episode.
#[derive(Debug, Clone)]
pub struct Trace {
    /// `actions.len() + 1` states.
    pub states: Vec<State>,
    /// The actions replayed.
    pub actions: Vec<Action>,
    /// Every stop, in order.
    pub stops: Vec<Stop>,
    /// The views at the states asked for.
    pub views: BTreeMap<usize, Views>,
    /// Where the replay disagrees with the record, if it does.
    pub mismatch: Option<String>,
}

/// Replays `actions` from `start` in `world`, rendering the views of the states in `render` at
/// `view_px` pixels, and checks the stops against `record`.
pub fn replay(
    world: Arc<World>,
    episode: &Episode,
    record: &EpisodeRecord,
    start: Pose,
    actions: &[Action],
    render: &BTreeSet<usize>,
    view_px: u32,
) -> anyhow::Result<Trace> {
    let n = episode.targets.len();
    anyhow::ensure!(n > 0, "episode {:?} has no targets", episode.id);
    let mut env = HouseEnv::new(world, view_px);
    env.reset(episode, start)?;
    let mut stage = 0usize;
    let state = |env: &mut HouseEnv, stage: usize| -> anyhow::Result<State> {
        let p = env.pose();
        Ok(State {
            x: p.position[0],
            z: p.position[2],
            yaw_deg: p.yaw_deg,
            stage,
            distance: env.distance_to_target(stage)?,
        })
    };
    let mut states = vec![state(&mut env, 0)?];
    let mut views = BTreeMap::new();
    let mut stops = Vec::new();
    for (i, &a) in actions.iter().enumerate() {
        if render.contains(&i) {
            views.insert(i, (*env.observe()?.views).clone());
        }
        if a == Action::Stop {
            let d = env.distance_to_target(stage)?;
            stops.push(Stop {
                step: i,
                stage,
                distance: d,
                success: d < SUCCESS_DISTANCE,
            });
            stage = (stage + 1).min(n - 1);
        } else {
            env.apply(a)?;
        }
        states.push(state(&mut env, stage)?);
    }
    if render.contains(&actions.len()) {
        views.insert(actions.len(), (*env.observe()?.views).clone());
    }
    let mismatch = check(record, &stops);
    Ok(Trace {
        states,
        actions: actions.to_vec(),
        stops,
        views,
        mismatch,
    })
}

/// Where the replayed stops disagree with the record's NE entries and successes.
fn check(record: &EpisodeRecord, stops: &[Stop]) -> Option<String> {
    for (k, s) in stops.iter().enumerate() {
        let Some(&ne) = record.navigation_errors.get(k) else {
            return Some(format!("stop {} has no NE entry in the record", k + 1));
        };
        let same =
            (ne - s.distance).abs() <= 1e-6 || (ne.is_infinite() && s.distance.is_infinite());
        if !same {
            return Some(format!(
                "stop {} (step {}): the replay measures {:.3} m, the record {:.3} m",
                k + 1,
                s.step,
                s.distance,
                ne
            ));
        }
        if record.successes.get(s.stage).copied() != Some(s.success) {
            return Some(format!(
                "stop {} (step {}): success differs from the record",
                k + 1,
                s.step
            ));
        }
    }
    None
}
