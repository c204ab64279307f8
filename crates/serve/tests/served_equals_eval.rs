//! The same checkpoint served and run as `eval`'s agent chooses the same actions on the same
//! observations: one observation per action over the WebSocket, history and stops kept by the
//! session, through stops (sampled decoding makes the policy stop now and then) and a reset.

use std::net::SocketAddr;
use std::path::Path;
use std::sync::Arc;

use anyhow::Result;
use candle_core::Device;
use futures_util::{SinkExt, StreamExt};
use image::RgbImage;
use lhvln::{Action, Agent, Episode, Observation, Pose, Views};
use rand::{Rng, SeedableRng};
use serve::openpi::{observation, pack, unpack, StepReply};
use tokio_tungstenite::tungstenite::Message;
use umcot::navmodel::{ModelSpec, NavModel};
use umcot::policy::{PolicyAgent, PolicyOptions};

fn checkpoint(dir: &Path) -> Result<()> {
    let spec = ModelSpec {
        image_side: 56,
        ..ModelSpec::tiny(3)
    };
    NavModel::new(&spec, &Device::Cpu)?.save(dir)
}

fn episode(id: &str, instruction: &str) -> Episode {
    Episode {
        id: id.into(),
        kind: lhvln::EpisodeKind::Lh,
        robot: lhvln::Robot::Spot,
        scene: "00001-x".into(),
        instruction: instruction.into(),
        targets: vec![],
        gt_step: vec![],
        start: None,
        expert_actions: None,
        task_dir: None,
    }
}

/// A sequence of observations: a few base frames, varied per step.
fn frames(n: usize, seed: u64) -> Vec<Arc<Views>> {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    (0..n)
        .map(|_| {
            let mut f = || {
                let (r, g, b): (u8, u8, u8) = (rng.random(), rng.random(), rng.random());
                RgbImage::from_fn(56, 56, |x, y| {
                    image::Rgb([r.wrapping_add(x as u8), g.wrapping_add(y as u8), b])
                })
            };
            Arc::new(Views {
                left: f(),
                front: f(),
                right: f(),
            })
        })
        .collect()
}

/// What `eval`'s loop does with the agent: reset, then one `act` per observation with the
/// agent's own stop count.
fn eval_actions(agent: &mut PolicyAgent, ep: &Episode, obs: &[Arc<Views>]) -> Result<Vec<Action>> {
    agent.reset(ep)?;
    let mut stops = 0;
    let mut out = Vec::new();
    for v in obs {
        let o = Observation {
            views: v.clone(),
            pose: Pose {
                position: [0.0; 3],
                yaw_deg: 180,
            },
        };
        let a = agent.act(&o, stops, None)?;
        if a == Action::Stop {
            stops += 1;
        }
        out.push(a);
    }
    Ok(out)
}

async fn served_actions(
    addr: SocketAddr,
    ep: &Episode,
    obs: &[Arc<Views>],
) -> Result<(Vec<Action>, usize)> {
    let (mut ws, _) = tokio_tungstenite::connect_async(format!("ws://{addr}")).await?;
    ws.next().await.unwrap()?; // metadata
    let mut out = Vec::new();
    let mut calls = 0;
    for (k, v) in obs.iter().enumerate() {
        let o = observation(&ep.instruction, v, Some(&ep.id), k == 0, None);
        ws.send(Message::Binary(pack(&o).into())).await?;
        let r = match ws.next().await.unwrap()? {
            Message::Binary(b) => StepReply::from_msgpack(&unpack(&b)?)?,
            other => anyhow::bail!("step {k}: {other:?}"),
        };
        assert!((1..=5).contains(&r.actions.len()), "{r:?}");
        if let Some(i) = r.actions.iter().position(|&a| a == Action::Stop) {
            assert_eq!(i + 1, r.actions.len(), "a stop ends the plan: {r:?}");
        }
        calls += usize::from(r.model_call);
        out.push(r.actions[0]);
    }
    Ok((out, calls))
}

#[test]
fn served_actions_equal_eval_actions() -> Result<()> {
    let tmp = tempfile::tempdir()?;
    let dir = tmp.path().join("model");
    checkpoint(&dir)?;
    for opts in [
        PolicyOptions {
            temperature: 1.5,
            seed: 7,
            ..Default::default()
        },
        PolicyOptions::default(),
    ] {
        let mut agent = PolicyAgent::load(&dir, opts)?;
        let episodes = [
            (
                episode("ep-1", "Go to the sofa in the living room"),
                frames(24, 1),
            ),
            (
                episode("ep-2", "Find the towel in the bathroom, then the bed"),
                frames(12, 2),
            ),
        ];
        let expected: Vec<Vec<Action>> = episodes
            .iter()
            .map(|(ep, obs)| eval_actions(&mut agent, ep, obs))
            .collect::<Result<_>>()?;
        drop(agent);
        if opts.temperature > 0.0 {
            assert!(
                expected[0].contains(&Action::Stop)
                    && expected[0].iter().any(|&a| a != Action::Stop),
                "the sampled run should mix stops and moves to test the history rule: {:?}",
                expected[0]
            );
        }
        let engine = serve::Engine::start(
            {
                let dir = dir.clone();
                move || serve::FantasyPolicy::load(&dir, opts)
            },
            serve::Limits::default(),
        )?;
        let server = serve::spawn("127.0.0.1:0", engine, Default::default())?;
        let rt = tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()?;
        for ((ep, obs), want) in episodes.iter().zip(&expected) {
            let (got, calls) = rt.block_on(served_actions(server.addr, ep, obs))?;
            assert_eq!(
                &got, want,
                "episode {} (temperature {})",
                ep.id, opts.temperature
            );
            assert!(calls >= 1 && calls <= obs.len());
        }
        // The same episode again in the same session after a reset: the same actions.
        let (ep, obs) = &episodes[0];
        let (got, _) = rt.block_on(served_actions(server.addr, ep, obs))?;
        assert_eq!(&got, &expected[0], "after reset");
        server.stop()?;
    }
    Ok(())
}
