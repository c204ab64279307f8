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
//! coordinates with the NavGen heading (180 = identity rotation, see
//! [`Pose`](crate::env::Pose)).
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
//! moves, renders and measures, exactly the [`Env`](crate::env::Env) contract, so a remote run
//! and an in-process run of the same simulator give identical records.
//!
//! The files: `wire` (the messages and their msgpack encoding), `client` (the [`Client`] and
//! the [`RemoteEnv`] it drives) and `host` (the transport-free server side, [`Host`]).

mod client;
mod host;
mod wire;

pub use client::{Client, RemoteEnv};
pub use host::{action_names, Host, HostEnvFactory, HostEpisodes};
pub use wire::{EpisodeMsg, ErrorMsg, Hello, NdArray, PoseMsg, Sensors, TargetMsg, ViewsMsg};

/// The protocol version this crate speaks.
pub const VERSION: u32 = 1;

/// Largest request or reply body either side accepts (three 2048x2048 RGB views fit).
pub const MAX_BODY_BYTES: usize = 64 << 20;
