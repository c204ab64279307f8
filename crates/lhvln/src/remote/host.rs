//! The server side of fvln-env v1, transport-free: [`Host`] maps a request body to a reply body
//! and HTTP status over any [`Env`], keeping the live environments.

use std::collections::HashMap;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::Context;
use serde::Serialize;

use super::wire::{
    encode, ActionReply, DistanceReply, Empty, EnvReq, EpisodeMsg, EpisodesReply, EpisodesReq,
    ErrorMsg, Hello, NdArray, ObserveReply, OkReply, PoseReply, ResetReply, ResetReq, StageReq,
    StartReq, StepReq, ViewsMsg,
};
use crate::env::{Action, Env};
use crate::episode::Episode;

/// Builds a simulator for an episode (on the server).
pub type HostEnvFactory = dyn Fn(&Episode) -> anyhow::Result<Box<dyn Env + Send>> + Send + Sync;
/// Lists the server's episodes of a split (`split`, `step_tasks`).
pub type HostEpisodes = dyn Fn(&str, bool) -> anyhow::Result<Vec<Episode>> + Send + Sync;

struct Slot {
    env: Arc<Mutex<Box<dyn Env + Send>>>,
    used: Instant,
}

/// The server side of fvln-env v1 over any [`Env`]: [`Host::handle`] maps one request body to
/// one reply body and HTTP status; the binary puts it behind a port.
pub struct Host {
    hello: Hello,
    make_env: Box<HostEnvFactory>,
    episodes: Box<HostEpisodes>,
    envs: Mutex<HashMap<u64, Slot>>,
    next: AtomicU64,
    /// Most live environments; past it the least recently used is closed.
    pub max_envs: usize,
    /// An environment unused this long is closed.
    pub idle: Duration,
}

struct Failure {
    status: u16,
    kind: &'static str,
    err: anyhow::Error,
}

fn bad(kind: &'static str, status: u16) -> impl FnOnce(anyhow::Error) -> Failure {
    move |err| Failure { status, kind, err }
}

impl Host {
    /// A host describing itself with `hello`, building envs with `make_env` and listing
    /// episodes with `episodes`.
    pub fn new(hello: Hello, make_env: Box<HostEnvFactory>, episodes: Box<HostEpisodes>) -> Host {
        Host {
            hello,
            make_env,
            episodes,
            envs: Mutex::new(HashMap::new()),
            next: AtomicU64::new(1),
            max_envs: 1024,
            idle: Duration::from_secs(1800),
        }
    }

    /// The `hello` description.
    pub fn hello(&self) -> &Hello {
        &self.hello
    }

    /// Live environments.
    pub fn live(&self) -> usize {
        self.envs.lock().unwrap_or_else(|e| e.into_inner()).len()
    }

    /// Answers one request: `op` is the path's last segment, `body` the msgpack request.
    /// Returns the HTTP status and the msgpack reply (an error reply on failure).
    pub fn handle(&self, op: &str, body: &[u8]) -> (u16, Vec<u8>) {
        match self.dispatch(op, body) {
            Ok(bytes) => (200, bytes),
            Err(f) => (
                f.status,
                encode(&ErrorMsg {
                    ok: false,
                    error: f.kind.into(),
                    message: format!("{:#}", f.err),
                }),
            ),
        }
    }

    fn env(&self, id: u64) -> Result<Arc<Mutex<Box<dyn Env + Send>>>, Failure> {
        let mut envs = self.envs.lock().unwrap_or_else(|e| e.into_inner());
        let slot = envs.get_mut(&id).ok_or_else(|| Failure {
            status: 404,
            kind: "unknown_env",
            err: anyhow::anyhow!(
                "env {id} is unknown: it was closed, or idle for over {} s, or evicted (at most {} live)",
                self.idle.as_secs(),
                self.max_envs
            ),
        })?;
        slot.used = Instant::now();
        Ok(slot.env.clone())
    }

    fn dispatch(&self, op: &str, body: &[u8]) -> Result<Vec<u8>, Failure> {
        fn req<T: serde::de::DeserializeOwned>(body: &[u8], op: &str) -> Result<T, Failure> {
            rmp_serde::from_slice(body)
                .with_context(|| format!("the {op} request is not a valid msgpack map"))
                .map_err(bad("bad_request", 400))
        }
        fn ok<T: Serialize>(body: T) -> Result<Vec<u8>, Failure> {
            Ok(encode(&OkReply { ok: true, body }))
        }
        let with_env = |id: u64, f: &mut dyn FnMut(&mut dyn Env) -> anyhow::Result<Vec<u8>>| {
            let env = self.env(id)?;
            let mut env = env.lock().unwrap_or_else(|e| e.into_inner());
            f(env.as_mut()).map_err(bad("env_error", 500))
        };
        match op {
            "hello" => ok(self.hello.clone()),
            "episodes" => {
                let r: EpisodesReq = req(body, op)?;
                let eps = (self.episodes)(&r.split, r.step_tasks).map_err(bad("bad_request", 400))?;
                ok(EpisodesReply {
                    episodes: eps.iter().map(EpisodeMsg::from).collect(),
                })
            }
            "start" => {
                let r: StartReq = req(body, op)?;
                let ep = Episode::from(r.episode);
                let mut env = (self.make_env)(&ep).map_err(bad("env_error", 500))?;
                let pose = env.random_start(r.seed).map_err(bad("env_error", 500))?;
                ok(PoseReply { pose: pose.into() })
            }
            "reset" => {
                let r: ResetReq = req(body, op)?;
                let ep = Episode::from(r.episode);
                let mut env = (self.make_env)(&ep).map_err(bad("env_error", 500))?;
                env.reset(&ep, r.start.into()).map_err(bad("env_error", 500))?;
                let pose = env.pose();
                let id = self.next.fetch_add(1, Ordering::Relaxed);
                let mut envs = self.envs.lock().unwrap_or_else(|e| e.into_inner());
                let now = Instant::now();
                envs.retain(|_, s| now.duration_since(s.used) < self.idle);
                while envs.len() >= self.max_envs.max(1) {
                    let oldest = envs.iter().min_by_key(|(_, s)| s.used).map(|(k, _)| *k);
                    match oldest {
                        Some(k) => envs.remove(&k),
                        None => break,
                    };
                }
                envs.insert(
                    id,
                    Slot {
                        env: Arc::new(Mutex::new(env)),
                        used: now,
                    },
                );
                ok(ResetReply {
                    env: id,
                    pose: pose.into(),
                })
            }
            "step" => {
                let r: StepReq = req(body, op)?;
                let action = Action::from_name(&r.action)
                    .map_err(anyhow::Error::from)
                    .map_err(bad("bad_request", 400))?;
                if action == Action::Stop {
                    return Err(Failure {
                        status: 400,
                        kind: "bad_request",
                        err: anyhow::anyhow!("stop is not a simulator step (the loop keeps it)"),
                    });
                }
                with_env(r.env, &mut |env| {
                    env.apply(action)?;
                    Ok(encode(&OkReply {
                        ok: true,
                        body: PoseReply {
                            pose: env.pose().into(),
                        },
                    }))
                })
            }
            "observe" => {
                let r: EnvReq = req(body, op)?;
                with_env(r.env, &mut |env| {
                    let o = env.observe()?;
                    Ok(encode(&OkReply {
                        ok: true,
                        body: ObserveReply {
                            views: ViewsMsg {
                                left: NdArray::from_image(&o.views.left),
                                front: NdArray::from_image(&o.views.front),
                                right: NdArray::from_image(&o.views.right),
                            },
                            pose: o.pose.into(),
                        },
                    }))
                })
            }
            "distance" => {
                let r: StageReq = req(body, op)?;
                with_env(r.env, &mut |env| {
                    let distance = env.distance_to_target(r.stage)?;
                    Ok(encode(&OkReply {
                        ok: true,
                        body: DistanceReply { distance },
                    }))
                })
            }
            "expert" => {
                let r: StageReq = req(body, op)?;
                with_env(r.env, &mut |env| {
                    let a = env.expert_action(r.stage)?;
                    Ok(encode(&OkReply {
                        ok: true,
                        body: ActionReply {
                            action: a.name().into(),
                        },
                    }))
                })
            }
            "close" => {
                let r: EnvReq = req(body, op)?;
                self.envs
                    .lock()
                    .unwrap_or_else(|e| e.into_inner())
                    .remove(&r.env);
                ok(Empty {})
            }
            other => Err(Failure {
                status: 404,
                kind: "unknown_op",
                err: anyhow::anyhow!(
                    "unknown op {other:?} (expected hello, episodes, start, reset, step, observe, distance, expert or close)"
                ),
            }),
        }
    }
}

/// The action names in id order, as `hello` lists them.
pub fn action_names() -> Vec<String> {
    Action::ALL.iter().map(|a| a.name().to_string()).collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::remote::wire::decode_reply;
    use crate::remote::{Sensors, VERSION};

    #[test]
    fn error_replies_name_kind_and_message() {
        let host = Host::new(
            Hello {
                v: VERSION,
                server: "t".into(),
                simulator: "none".into(),
                actions: action_names(),
                action_space: HashMap::new(),
                sensors: Sensors {
                    views: vec![],
                    size: 1,
                },
                success_distance: 1.0,
                max_steps: 500,
            },
            Box::new(|_| anyhow::bail!("no simulator here")),
            Box::new(|_, _| Ok(vec![])),
        );
        let (st, body) = host.handle("observe", &encode(&EnvReq { env: 9 }));
        assert_eq!(st, 404);
        let e = decode_reply::<Empty>(&body).unwrap_err().to_string();
        assert!(e.starts_with("unknown_env: env 9 is unknown"), "{e}");
        let (st, body) = host.handle("fly", b"");
        assert_eq!(st, 404);
        assert!(decode_reply::<Empty>(&body)
            .unwrap_err()
            .to_string()
            .contains("unknown op"));
        let (st, body) = host.handle("step", b"\x01\x02");
        assert_eq!(st, 400);
        assert!(decode_reply::<Empty>(&body)
            .unwrap_err()
            .to_string()
            .starts_with("bad_request"));
        let (st, body) = host.handle("hello", &encode(&Empty {}));
        assert_eq!(st, 200);
        assert_eq!(decode_reply::<Hello>(&body).unwrap().v, VERSION);
    }
}
