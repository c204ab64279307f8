//! Many episodes through `evaluate`: the same records whatever the parallelism, agents that are
//! not `Send` (one built per worker), and a failing episode stopping the run with its id.

use std::sync::Mutex;

use lhvln::agents::make_agent;
use lhvln::eval::{evaluate, AgentFactory, EvalOptions};
use lhvln::metrics::{compute_buckets, IsrMode};
use lhvln::EvalSummary;
use lhvln::{Action, Agent, Env, Episode, Observation, Pose, Privileged};

use crate::room::{episode, RoomEnv};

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
