//! The online evaluation loop: the episode protocol of the official harness
//! (`SceneSimulator.actor` driven by `HabitatAgent.validate`, spec `lhvln.md` section 4.2), run
//! over many episodes on worker threads, with the agents' decision time measured for APS.

use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::Mutex;
use std::time::{Duration, Instant};

use anyhow::Context;
use serde::Serialize;

use crate::env::{Action, Agent, Env, Pose, Privileged};
use crate::episode::Episode;
use crate::metrics::EpisodeRecord;

/// Where an episode starts.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum StartMode {
    /// The expert trajectory's start pose (deterministic). Episodes without one fall back to a
    /// seeded random start (noted in the record as `"start": "random"`).
    Expert,
    /// The official random start: a random navigable pose from the env, then one `move_forward`
    /// (as `SceneSimulator.__init__` does), seeded per episode from this seed and the episode id.
    Random {
        /// Base seed.
        seed: u64,
    },
}

/// Options of the loop.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EvalOptions {
    /// Global action budget per episode, stops included (`max_step`, 500).
    pub max_steps: usize,
    /// Success radius in metres (`success_dis`, strict `<`).
    pub success_distance: f64,
    /// Start pose choice.
    pub start: StartMode,
}

impl Default for EvalOptions {
    fn default() -> Self {
        EvalOptions {
            max_steps: 500,
            success_distance: 1.0,
            start: StartMode::Expert,
        }
    }
}

/// A stable 64-bit hash (FNV-1a) of a string, for per-episode seeds independent of run order.
pub fn stable_hash(s: &str) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for b in s.as_bytes() {
        h ^= u64::from(*b);
        h = h.wrapping_mul(0x0000_0100_0000_01b3);
    }
    h
}

/// The per-episode seed derived from a base seed and the episode id.
pub fn episode_seed(seed: u64, episode_id: &str) -> u64 {
    seed ^ stable_hash(episode_id).rotate_left(17)
}

fn start_pose(
    env: &mut dyn Env,
    episode: &Episode,
    opts: &EvalOptions,
) -> anyhow::Result<(Pose, &'static str)> {
    match (opts.start, episode.start) {
        (StartMode::Expert, Some(p)) => Ok((p, "expert")),
        (StartMode::Expert, None) => {
            Ok((env.random_start(episode_seed(0, &episode.id))?, "random"))
        }
        (StartMode::Random { seed }, _) => {
            Ok((env.random_start(episode_seed(seed, &episode.id))?, "random"))
        }
    }
}

/// Runs one episode with the exact order of operations of `SceneSimulator.actor`:
///
/// 1. reset at the start pose (random start: plus one `move_forward`); `gt_path[0]` is the
///    distance from there to target 0; the dummy initial `stop` renders the first observation and
///    costs nothing;
/// 2. per action: step the env unless `stop`; `step += 1`; oracle success of the current stage if
///    the distance is < 1 m; on `stop`: success iff distance < 1 m, append the NE entry and the
///    stage's steps, advance the stage (episode done after the last), else append the next
///    stage's distance to `gt_path`; if `step >= max_steps`: append the stage's steps and the
///    current distance (the next stage's after a stop) and end.
///
/// The agent sees the instruction (via `reset`), the three views and its pose, and its own count
/// of stops; never its success. The record's extra fields hold `agent`, `start`, `actions`,
/// `agent_seconds`, `aps`, and what a replay needs to retrace the episode: `start_pose`
/// (`[x, y, z, yaw_deg]` after the random start's forward move) and `action_trace` (the actions
/// taken, one [`Action::id`] digit each, e.g. `"2213"`).
pub fn run_episode(
    env: &mut dyn Env,
    agent: &mut dyn Agent,
    episode: &Episode,
    opts: &EvalOptions,
) -> anyhow::Result<EpisodeRecord> {
    let n = episode.targets.len();
    anyhow::ensure!(n > 0, "episode {:?} has no targets", episode.id);
    let (start, start_kind) = start_pose(env, episode, opts)?;
    env.reset(episode, start)
        .with_context(|| format!("resetting the env for episode {:?}", episode.id))?;
    if start_kind == "random" {
        env.apply(Action::MoveForward)?;
    }
    agent.reset(episode)?;
    let start_pose = env.pose();

    let sd = opts.success_distance;
    let mut successes = vec![false; n];
    let mut oracle = vec![false; n];
    let mut nav_steps: Vec<i64> = Vec::new();
    let mut nav_errors: Vec<f64> = Vec::new();
    let mut stage = 0usize;
    let mut dist = env.distance_to_target(0)?;
    let mut gt_path = vec![dist];
    // The dummy initial stop: render only, step -1 -> 0.
    let mut obs = env.observe()?;
    let mut step: i64 = 0;
    let mut stops = 0usize;
    let mut agent_time = Duration::ZERO;
    let mut trace = String::new();
    let max = opts.max_steps as i64;

    loop {
        let privileged = if agent.wants_privileged() {
            Some(Privileged {
                expert_action: env.expert_action(stage)?,
            })
        } else {
            None
        };
        let t0 = Instant::now();
        let action = agent.act(&obs, stops, privileged)?;
        agent_time += t0.elapsed();
        trace.push(char::from(b'0' + action.id() as u8));

        if action != Action::Stop {
            env.apply(action)?;
        }
        step += 1;
        dist = env.distance_to_target(stage)?;
        if dist < sd {
            oracle[stage] = true;
        }
        let mut done = false;
        if action == Action::Stop {
            stops += 1;
            if dist < sd {
                successes[stage] = true;
            }
            nav_errors.push(dist);
            nav_steps.push(step - nav_steps.iter().sum::<i64>());
            stage += 1;
            if stage >= n {
                done = true;
            } else {
                dist = env.distance_to_target(stage)?;
                gt_path.push(dist);
            }
        }
        if !done && step >= max {
            nav_steps.push(step - nav_steps.iter().sum::<i64>());
            nav_errors.push(dist);
            done = true;
        }
        if done {
            break;
        }
        obs = env.observe()?;
    }

    let secs = agent_time.as_secs_f64();
    let mut extra = agent.episode_notes();
    extra.insert("agent".into(), agent.name().into());
    extra.insert("start".into(), start_kind.into());
    extra.insert("actions".into(), step.into());
    let [x, y, z] = start_pose.position;
    extra.insert(
        "start_pose".into(),
        serde_json::json!([x, y, z, start_pose.yaw_deg]),
    );
    extra.insert("action_trace".into(), trace.into());
    extra.insert("agent_seconds".into(), secs.into());
    if secs > 0.0 {
        extra.insert("aps".into(), (step as f64 / secs).into());
    }
    Ok(EpisodeRecord {
        episode: episode.id.clone(),
        kind: episode.kind,
        robot: episode.robot,
        successes,
        oracle_successes: oracle,
        navigation_steps: nav_steps,
        navigation_errors: nav_errors,
        gt_step: episode.gt_step.iter().map(|&x| i64::from(x)).collect(),
        gt_path,
        extra,
    })
}

/// What a record says about how to retrace its episode: the start pose and the actions taken
/// (the `start_pose` and `action_trace` fields [`run_episode`] writes). `None` when the record
/// has neither (written before they were recorded); a malformed field is an error naming it.
pub fn recorded_trace(r: &EpisodeRecord) -> anyhow::Result<Option<(Pose, Vec<Action>)>> {
    let (Some(pose), Some(trace)) = (r.extra.get("start_pose"), r.extra.get("action_trace")) else {
        return Ok(None);
    };
    let bad = || format!("episode {:?}: field \"start_pose\" = {pose}", r.episode);
    let p = pose.as_array().with_context(bad)?;
    anyhow::ensure!(p.len() == 4, "{}: expected [x, y, z, yaw_deg]", bad());
    let num = |v: &serde_json::Value| v.as_f64().with_context(bad);
    let start = Pose {
        position: [num(&p[0])?, num(&p[1])?, num(&p[2])?],
        yaw_deg: num(&p[3])? as i32,
    };
    let trace = trace.as_str().with_context(|| {
        format!(
            "episode {:?}: field \"action_trace\" = {trace} is not a string",
            r.episode
        )
    })?;
    let actions = trace
        .chars()
        .map(|c| {
            c.to_digit(10)
                .and_then(|d| Action::from_id(d as usize))
                .with_context(|| {
                    format!(
                        "episode {:?}: field \"action_trace\" holds {c:?}, not an action id 0-3",
                        r.episode
                    )
                })
        })
        .collect::<anyhow::Result<Vec<_>>>()?;
    Ok(Some((start, actions)))
}

/// Totals of an evaluation run.
#[derive(Debug, Clone, Default, Serialize)]
pub struct EvalSummary {
    /// Records in episode order.
    #[serde(skip)]
    pub records: Vec<EpisodeRecord>,
    /// Actions executed over all episodes (stops included).
    pub actions: u64,
    /// Seconds spent inside `Agent::act` over all episodes.
    pub agent_seconds: f64,
    /// Wall-clock seconds of the whole run.
    pub wall_seconds: f64,
}

impl EvalSummary {
    /// Adds another run's records and totals to these (draws of a seeded agent pooled).
    pub fn absorb(&mut self, other: EvalSummary) {
        self.records.extend(other.records);
        self.actions += other.actions;
        self.agent_seconds += other.agent_seconds;
        self.wall_seconds += other.wall_seconds;
    }

    /// Actions executed per second of agent decision time (0 when no time was measured).
    pub fn aps(&self) -> f64 {
        if self.agent_seconds > 0.0 {
            self.actions as f64 / self.agent_seconds
        } else {
            0.0
        }
    }
}

/// Builds an env for an episode (the embedded simulator rebuilds it from the scene id). Called
/// on the worker thread that runs the episode, so the env need not be `Send`.
pub type EnvFactory<'a> = dyn Fn(&Episode) -> anyhow::Result<Box<dyn Env>> + Sync + 'a;
/// Builds one agent per worker thread; the agent is reused for every episode that worker runs
/// (`Agent::reset` is called before each, as the official harness reuses its model). Called on
/// the worker thread, so the agent need not be `Send` (a model holding GPU state is fine).
pub type AgentFactory<'a> = dyn Fn() -> anyhow::Result<Box<dyn Agent>> + Sync + 'a;

/// Runs every episode over `jobs` worker threads (the calling thread alone when `jobs <= 1`):
/// a fresh env per episode as the official harness does, one agent per worker. `on_record` is
/// called once per finished episode, serialised (append it to the results file there);
/// `progress` is advanced per episode. Records come back in episode order; the first error
/// stops the workers and is returned.
pub fn evaluate(
    episodes: &[Episode],
    make_env: &EnvFactory<'_>,
    make_agent: &AgentFactory<'_>,
    opts: &EvalOptions,
    jobs: usize,
    progress: Option<&indicatif::ProgressBar>,
    on_record: &(dyn Fn(&EpisodeRecord) -> anyhow::Result<()> + Sync),
) -> anyhow::Result<EvalSummary> {
    let t0 = Instant::now();
    let jobs = jobs.clamp(1, episodes.len().max(1));
    let next = AtomicUsize::new(0);
    let failed = AtomicBool::new(false);
    let slots: Mutex<Vec<Option<EpisodeRecord>>> = Mutex::new(vec![None; episodes.len()]);
    let worker = || -> anyhow::Result<()> {
        let mut agent: Option<Box<dyn Agent>> = None;
        while !failed.load(Ordering::Relaxed) {
            let i = next.fetch_add(1, Ordering::Relaxed);
            let Some(ep) = episodes.get(i) else {
                break;
            };
            let r = (|| {
                if agent.is_none() {
                    agent = Some(make_agent().context("building the agent")?);
                }
                let agent = agent.as_mut().expect("built above");
                let mut env = make_env(ep)
                    .with_context(|| format!("building the env for episode {:?}", ep.id))?;
                let rec = run_episode(env.as_mut(), agent.as_mut(), ep, opts)
                    .with_context(|| format!("episode {:?}", ep.id))?;
                let mut slots = slots.lock().unwrap_or_else(|e| e.into_inner());
                on_record(&rec)?;
                if let Some(p) = progress {
                    p.inc(1);
                }
                slots[i] = Some(rec);
                Ok(())
            })();
            if r.is_err() {
                failed.store(true, Ordering::Relaxed);
                return r;
            }
        }
        Ok(())
    };
    if jobs == 1 {
        worker()?;
    } else {
        std::thread::scope(|s| {
            let handles: Vec<_> = (0..jobs).map(|_| s.spawn(worker)).collect();
            let mut first_err = None;
            for h in handles {
                let r = h.join().unwrap_or_else(|p| std::panic::resume_unwind(p));
                if let (Err(e), None) = (r, &first_err) {
                    first_err = Some(e);
                }
            }
            first_err.map_or(Ok(()), Err)
        })?;
    }
    let records: Vec<EpisodeRecord> = slots
        .into_inner()
        .unwrap_or_else(|e| e.into_inner())
        .into_iter()
        .map(|r| r.expect("every episode ran"))
        .collect();
    let actions = records
        .iter()
        .map(|r| r.extra.get("actions").and_then(|v| v.as_u64()).unwrap_or(0))
        .sum();
    let agent_seconds = records
        .iter()
        .map(|r| {
            r.extra
                .get("agent_seconds")
                .and_then(|v| v.as_f64())
                .unwrap_or(0.0)
        })
        .sum();
    Ok(EvalSummary {
        records,
        actions,
        agent_seconds,
        wall_seconds: t0.elapsed().as_secs_f64(),
    })
}
