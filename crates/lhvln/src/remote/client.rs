//! The client side: a [`Client`] of a server and the [`RemoteEnv`] of one episode on it, the
//! [`Env`] the evaluation loop drives.

use std::sync::Arc;
use std::time::Duration;

use anyhow::Context;
use serde::Serialize;

use super::wire::{
    decode_reply, encode, ActionReply, DistanceReply, Empty, EnvReq, EpisodeMsg, EpisodesReply,
    EpisodesReq, Hello, ObserveReply, PoseReply, ResetReply, ResetReq, StageReq, StartReq, StepReq,
};
use super::{MAX_BODY_BYTES, VERSION};
use crate::env::{Action, Env, Observation, Pose, Views};
use crate::episode::Episode;

/// A connection to an fvln-env v1 server (cheap to clone; keep-alive connections are pooled).
#[derive(Clone)]
pub struct Client {
    base: String,
    agent: ureq::Agent,
}

impl Client {
    /// A client of the server at `url` (`http://HOST:PORT`). Nothing is sent yet.
    pub fn new(url: &str) -> anyhow::Result<Client> {
        let base = url.trim_end_matches('/').to_string();
        anyhow::ensure!(
            base.starts_with("http://"),
            "remote env {url:?}: expected http://HOST:PORT"
        );
        let agent: ureq::Agent = ureq::Agent::config_builder()
            .http_status_as_error(false)
            .timeout_global(Some(Duration::from_secs(600)))
            .build()
            .into();
        Ok(Client { base, agent })
    }

    /// The server's address as given.
    pub fn url(&self) -> &str {
        &self.base
    }

    fn call<Q: Serialize, R: serde::de::DeserializeOwned>(
        &self,
        op: &str,
        req: &Q,
    ) -> anyhow::Result<R> {
        let url = format!("{}/v1/{op}", self.base);
        let body = encode(req);
        let mut resp = self
            .agent
            .post(&url)
            .header("content-type", "application/msgpack")
            .send(&body[..])
            .with_context(|| format!("remote env {}: sending {op}", self.base))?;
        let bytes = resp
            .body_mut()
            .with_config()
            .limit(MAX_BODY_BYTES as u64)
            .read_to_vec()
            .with_context(|| format!("remote env {}: reading the reply to {op}", self.base))?;
        decode_reply(&bytes).with_context(|| format!("remote env {}: {op}", self.base))
    }

    /// `hello`: the server's description; a different protocol version is an error.
    pub fn hello(&self) -> anyhow::Result<Hello> {
        #[derive(Serialize)]
        struct Req<'a> {
            v: u32,
            client: &'a str,
        }
        let h: Hello = self.call(
            "hello",
            &Req {
                v: VERSION,
                client: concat!("fantasyvln/", env!("CARGO_PKG_VERSION")),
            },
        )?;
        anyhow::ensure!(
            h.v == VERSION,
            "remote env {} speaks fvln-env v{}, this build v{VERSION}",
            self.base,
            h.v
        );
        Ok(h)
    }

    /// `episodes`: the server's episodes of a split.
    pub fn episodes(&self, split: &str, step_tasks: bool) -> anyhow::Result<Vec<Episode>> {
        let r: EpisodesReply = self.call(
            "episodes",
            &EpisodesReq {
                split: split.into(),
                step_tasks,
            },
        )?;
        Ok(r.episodes.into_iter().map(Episode::from).collect())
    }

    /// An [`Env`] for one episode on this server.
    pub fn env(&self, episode: &Episode) -> RemoteEnv {
        RemoteEnv {
            client: self.clone(),
            episode: EpisodeMsg::from(episode),
            env: None,
            pose: Pose {
                position: [0.0; 3],
                yaw_deg: 180,
            },
        }
    }
}

/// One episode's simulator on a remote server: the [`Env`] the evaluation loop drives.
pub struct RemoteEnv {
    client: Client,
    episode: EpisodeMsg,
    env: Option<u64>,
    pose: Pose,
}

impl RemoteEnv {
    fn id(&self) -> anyhow::Result<u64> {
        self.env
            .context("remote env: reset must come before any other call")
    }
}

impl Drop for RemoteEnv {
    fn drop(&mut self) {
        if let Some(env) = self.env.take() {
            let _: anyhow::Result<Empty> = self.client.call("close", &EnvReq { env });
        }
    }
}

impl Env for RemoteEnv {
    fn reset(&mut self, episode: &Episode, start: Pose) -> anyhow::Result<()> {
        if let Some(env) = self.env.take() {
            let _: anyhow::Result<Empty> = self.client.call("close", &EnvReq { env });
        }
        self.episode = EpisodeMsg::from(episode);
        let r: ResetReply = self.client.call(
            "reset",
            &ResetReq {
                episode: self.episode.clone(),
                start: start.into(),
            },
        )?;
        self.env = Some(r.env);
        self.pose = r.pose.into();
        Ok(())
    }

    fn apply(&mut self, action: Action) -> anyhow::Result<()> {
        let r: PoseReply = self.client.call(
            "step",
            &StepReq {
                env: self.id()?,
                action: action.name().into(),
            },
        )?;
        self.pose = r.pose.into();
        Ok(())
    }

    fn observe(&mut self) -> anyhow::Result<Observation> {
        let r: ObserveReply = self.client.call("observe", &EnvReq { env: self.id()? })?;
        let side = 1 << 14;
        let views = Views {
            left: r.views.left.to_image(side).context("view left")?,
            front: r.views.front.to_image(side).context("view front")?,
            right: r.views.right.to_image(side).context("view right")?,
        };
        self.pose = r.pose.into();
        Ok(Observation {
            views: Arc::new(views),
            pose: self.pose,
        })
    }

    fn pose(&self) -> Pose {
        self.pose
    }

    fn distance_to_target(&mut self, stage: usize) -> anyhow::Result<f64> {
        let r: DistanceReply = self.client.call(
            "distance",
            &StageReq {
                env: self.id()?,
                stage,
            },
        )?;
        Ok(r.distance)
    }

    fn expert_action(&mut self, stage: usize) -> anyhow::Result<Action> {
        let r: ActionReply = self.client.call(
            "expert",
            &StageReq {
                env: self.id()?,
                stage,
            },
        )?;
        Ok(Action::from_name(&r.action)?)
    }

    fn random_start(&mut self, seed: u64) -> anyhow::Result<Pose> {
        let r: PoseReply = self.client.call(
            "start",
            &StartReq {
                episode: self.episode.clone(),
                seed,
            },
        )?;
        Ok(r.pose.into())
    }
}
