//! The remote-env protocol "fvln-env v1": an LH-VLN simulator in another process (the embedded
//! houses behind `fantasyvln sim serve`, habitat-sim behind `tools/habitat_env/`) driven by the
//! evaluation loop in this one.
//!
//! Transport: HTTP/1.1 keep-alive, one `POST /v1/<op>` per message, request and response bodies
//! msgpack maps (`Content-Type: application/msgpack`); `GET /healthz` answers `ok`. Every reply
//! carries `ok`; a failure is `{ok: false, error, message}` (`error` a short kind such as
//! `bad_request`, `unknown_env`, `env_error`) with an HTTP status of 4xx/5xx. Images are RGB
//! `uint8` arrays `HxWx3` in openpi's numpy encoding (`{__ndarray__: true, data, dtype: "|u1",
//! shape}`), so they arrive bit-exact. Poses are `{position: [x, y, z], yaw_deg}` in Habitat world
//! coordinates with the NavGen heading (180 = identity rotation, see [`Pose`]).
//!
//! Messages (request -> reply fields besides `ok`):
//!
//! | op | request | reply |
//! |---|---|---|
//! | `hello` | `v`, `client` | `v`, `server`, `simulator`, `actions`, `action_space`, `sensors {views, size}`, `success_distance`, `max_steps` |
//! | `episodes` | `split` (`train`/`val`/`test`/`all`), `step_tasks` | `episodes: [EPISODE]` |
//! | `start` | `episode: EPISODE`, `seed` | `pose` (the simulator's start: for Habitat, LH-VLN's seeded navmesh draw) |
//! | `reset` | `episode: EPISODE`, `start: POSE` | `env` (id of the server-side instance), `pose` |
//! | `step` | `env`, `action` (`move_forward`/`turn_left`/`turn_right`) | `pose` |
//! | `observe` | `env` | `views {left, front, right}`, `pose` |
//! | `distance` | `env`, `stage` | `distance` (geodesic metres to the nearest target instance; `inf` if unreachable) |
//! | `expert` | `env`, `stage` | `action` (the greedy follower's next action, goal radius 1 m) |
//! | `close` | `env` | — |
//!
//! `EPISODE = {id, kind, robot, scene, instruction, targets: [{category, region, region_name}],
//! gt_step, start: POSE | nil}`. The LH-VLN episode protocol (dummy initial stop, stages,
//! successes, the 500-action budget) stays in the loop here ([`crate::eval`]): the server only
//! moves, renders and measures, exactly the [`Env`] contract, so a remote run and an in-process
//! run of the same simulator give identical records.

use std::collections::HashMap;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::Context;
use image::RgbImage;
use serde::{Deserialize, Serialize};

use crate::env::{Action, Env, Observation, Pose, Views};
use crate::episode::{Episode, EpisodeKind, Robot, Target};

/// The protocol version this crate speaks.
pub const VERSION: u32 = 1;

/// Largest request or reply body either side accepts (three 2048x2048 RGB views fit).
pub const MAX_BODY_BYTES: usize = 64 << 20;

/// An array in openpi's numpy encoding (`msgpack_numpy.pack_array`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct NdArray {
    /// Always `true`: marks the map as an array.
    #[serde(rename = "__ndarray__")]
    pub ndarray: bool,
    /// The raw bytes, C order.
    #[serde(with = "serde_bytes")]
    pub data: Vec<u8>,
    /// numpy's `dtype.str`, `"|u1"` for the images here.
    pub dtype: String,
    /// The shape, `[H, W, 3]` for an image.
    pub shape: Vec<usize>,
}

impl NdArray {
    /// An RGB image as a `HxWx3` `uint8` array.
    pub fn from_image(img: &RgbImage) -> NdArray {
        NdArray {
            ndarray: true,
            data: img.as_raw().clone(),
            dtype: "|u1".into(),
            shape: vec![img.height() as usize, img.width() as usize, 3],
        }
    }

    /// The image of a `HxWx3` `uint8` array (sides at most `max_side`); anything else is an
    /// error naming what was received.
    pub fn to_image(&self, max_side: usize) -> anyhow::Result<RgbImage> {
        anyhow::ensure!(
            matches!(self.dtype.as_str(), "|u1" | "<u1" | ">u1" | "u1" | "uint8"),
            "image dtype {:?} is not uint8 (\"|u1\")",
            self.dtype
        );
        let [h, w, c] = self.shape[..] else {
            anyhow::bail!("image shape {:?} is not [H, W, 3]", self.shape);
        };
        anyhow::ensure!(c == 3, "image shape {:?} is not [H, W, 3]", self.shape);
        anyhow::ensure!(
            (1..=max_side).contains(&h) && (1..=max_side).contains(&w),
            "image of {w}x{h} pixels: each side must be 1..={max_side}"
        );
        anyhow::ensure!(
            self.data.len() == h * w * 3,
            "image data holds {} bytes, shape {:?} needs {}",
            self.data.len(),
            self.shape,
            h * w * 3
        );
        RgbImage::from_raw(w as u32, h as u32, self.data.clone()).context("image buffer")
    }
}

/// A pose on the wire.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct PoseMsg {
    /// `[x, y, z]` metres, Y up.
    pub position: [f64; 3],
    /// NavGen heading in degrees (180 = identity rotation).
    pub yaw_deg: i32,
}

impl From<Pose> for PoseMsg {
    fn from(p: Pose) -> Self {
        PoseMsg {
            position: p.position,
            yaw_deg: p.yaw_deg,
        }
    }
}

impl From<PoseMsg> for Pose {
    fn from(p: PoseMsg) -> Self {
        Pose {
            position: p.position,
            yaw_deg: p.yaw_deg,
        }
    }
}

/// A target on the wire.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TargetMsg {
    /// Object category.
    pub category: String,
    /// Region id.
    pub region: String,
    /// Region label.
    #[serde(default)]
    pub region_name: String,
}

/// An episode on the wire (what a simulator needs; the expert's actions stay home).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpisodeMsg {
    /// Episode id.
    pub id: String,
    /// `lh` or `step`.
    pub kind: EpisodeKind,
    /// `spot` or `stretch`.
    pub robot: Robot,
    /// Scene id.
    pub scene: String,
    /// Instruction.
    pub instruction: String,
    /// One target per stage.
    pub targets: Vec<TargetMsg>,
    /// Expert steps per stage.
    #[serde(default)]
    pub gt_step: Vec<u32>,
    /// The expert's start pose, if known.
    #[serde(default)]
    pub start: Option<PoseMsg>,
}

impl From<&Episode> for EpisodeMsg {
    fn from(e: &Episode) -> Self {
        EpisodeMsg {
            id: e.id.clone(),
            kind: e.kind,
            robot: e.robot,
            scene: e.scene.clone(),
            instruction: e.instruction.clone(),
            targets: e
                .targets
                .iter()
                .map(|t| TargetMsg {
                    category: t.category.clone(),
                    region: t.region.clone(),
                    region_name: t.region_name.clone(),
                })
                .collect(),
            gt_step: e.gt_step.clone(),
            start: e.start.map(PoseMsg::from),
        }
    }
}

impl From<EpisodeMsg> for Episode {
    fn from(e: EpisodeMsg) -> Self {
        Episode {
            id: e.id,
            kind: e.kind,
            robot: e.robot,
            scene: e.scene,
            instruction: e.instruction,
            targets: e
                .targets
                .into_iter()
                .map(|t| Target {
                    category: t.category,
                    region: t.region,
                    region_name: t.region_name,
                })
                .collect(),
            gt_step: e.gt_step,
            start: e.start.map(Pose::from),
            expert_actions: None,
            task_dir: None,
        }
    }
}

/// The three views on the wire.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ViewsMsg {
    /// Camera at +60 degrees.
    pub left: NdArray,
    /// Camera at 0 degrees.
    pub front: NdArray,
    /// Camera at -60 degrees.
    pub right: NdArray,
}

/// What a server says about itself (`hello`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Hello {
    /// Protocol version.
    pub v: u32,
    /// Server name and version.
    pub server: String,
    /// Simulator name (`housesim`, `habitat-sim 0.3.1`, ...).
    pub simulator: String,
    /// Action names in id order.
    pub actions: Vec<String>,
    /// Forward step in metres and turn angles in degrees.
    pub action_space: HashMap<String, f64>,
    /// Views and their side in pixels.
    pub sensors: Sensors,
    /// Success radius in metres.
    pub success_distance: f64,
    /// Global action budget per episode.
    pub max_steps: u32,
}

/// The cameras of a server.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Sensors {
    /// View names in order (`left`, `front`, `right`).
    pub views: Vec<String>,
    /// View side in pixels.
    pub size: u32,
}

/// A protocol error reply.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct ErrorMsg {
    /// Always `false`.
    pub ok: bool,
    /// Short kind: `bad_request`, `unknown_op`, `unknown_env`, `env_error`, `too_many_envs`.
    pub error: String,
    /// What went wrong, for a person.
    pub message: String,
}

#[derive(Serialize, Deserialize)]
struct OkReply<T> {
    ok: bool,
    #[serde(flatten)]
    body: T,
}

#[derive(Serialize, Deserialize)]
struct EnvReq {
    env: u64,
}

#[derive(Serialize, Deserialize)]
struct StageReq {
    env: u64,
    stage: usize,
}

#[derive(Serialize, Deserialize)]
struct StepReq {
    env: u64,
    action: String,
}

#[derive(Serialize, Deserialize)]
struct StartReq {
    episode: EpisodeMsg,
    seed: u64,
}

#[derive(Serialize, Deserialize)]
struct ResetReq {
    episode: EpisodeMsg,
    start: PoseMsg,
}

#[derive(Serialize, Deserialize)]
struct EpisodesReq {
    #[serde(default = "default_split")]
    split: String,
    #[serde(default)]
    step_tasks: bool,
}

fn default_split() -> String {
    "test".into()
}

#[derive(Serialize, Deserialize)]
struct EpisodesReply {
    episodes: Vec<EpisodeMsg>,
}

#[derive(Serialize, Deserialize)]
struct PoseReply {
    pose: PoseMsg,
}

#[derive(Serialize, Deserialize)]
struct ResetReply {
    env: u64,
    pose: PoseMsg,
}

#[derive(Serialize, Deserialize)]
struct ObserveReply {
    views: ViewsMsg,
    pose: PoseMsg,
}

#[derive(Serialize, Deserialize)]
struct DistanceReply {
    distance: f64,
}

#[derive(Serialize, Deserialize)]
struct ActionReply {
    action: String,
}

#[derive(Debug, Serialize, Deserialize)]
struct Empty {}

fn encode<T: Serialize>(v: &T) -> Vec<u8> {
    rmp_serde::to_vec_named(v).expect("protocol messages serialise")
}

// ---------------------------------------------------------------------------------------------
// Client
// ---------------------------------------------------------------------------------------------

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

fn decode_reply<R: serde::de::DeserializeOwned>(bytes: &[u8]) -> anyhow::Result<R> {
    #[derive(Deserialize)]
    struct Status {
        ok: bool,
    }
    let st: Status =
        rmp_serde::from_slice(bytes).context("the reply is not a msgpack map with \"ok\"")?;
    if !st.ok {
        let e: ErrorMsg =
            rmp_serde::from_slice(bytes).context("an error reply without error/message")?;
        anyhow::bail!("{}: {}", e.error, e.message);
    }
    rmp_serde::from_slice(bytes).context("decoding the reply")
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

// ---------------------------------------------------------------------------------------------
// Server side (transport-free)
// ---------------------------------------------------------------------------------------------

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

    #[test]
    fn ndarray_round_trips_and_refuses_bad_shapes() {
        let img = RgbImage::from_fn(5, 3, |x, y| image::Rgb([x as u8, y as u8, 7]));
        let a = NdArray::from_image(&img);
        assert_eq!(a.shape, vec![3, 5, 3]);
        let bytes = encode(&a);
        let b: NdArray = rmp_serde::from_slice(&bytes).unwrap();
        assert_eq!(b.to_image(16).unwrap(), img);
        assert!(b.to_image(4).unwrap_err().to_string().contains("1..=4"));
        let mut c = b.clone();
        c.shape = vec![3, 5, 4];
        assert!(c
            .to_image(16)
            .unwrap_err()
            .to_string()
            .contains("[H, W, 3]"));
        c.shape = vec![3, 5, 3];
        c.dtype = "<f4".into();
        assert!(c.to_image(16).unwrap_err().to_string().contains("uint8"));
    }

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
