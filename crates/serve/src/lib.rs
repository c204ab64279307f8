//! The policy server of `fantasyvln serve`: transport only, the policy is a [`Policy`].
//!
//! - `GET /` (WebSocket) speaks openpi's protocol as `openpi-client`'s `WebsocketClientPolicy`
//!   expects it: a msgpack metadata map on connect, then one binary msgpack observation per
//!   frame and one binary msgpack reply; an error is a text frame and the connection stays
//!   open. Arrays use openpi's numpy encoding ([`openpi`]).
//! - `POST /act` (OpenVLA style): the same fields as JSON, images as base64 PNG.
//! - `GET /healthz`: `OK`.
//!
//! An observation: `instruction`, `images {left, front, right}` (`HxWx3` uint8), optional
//! `session`, `reset`, `stop_count`, `executed`. The reply: `actions` (the action for this
//! observation first, then those already decided after it; 1-5 of `move_forward`,
//! `turn_left`, `turn_right`, `stop`), `session`, `model_call`, `stop_count`,
//! `server_timing {infer_ms, queue_ms}` and, in an explicit CoT mode, `reasoning`.
//!
//! Sessions ([`engine`]) keep the agent's history exactly as `eval` does; one observation per
//! action gives `eval`'s decisions. A client that runs several actions of a reply open loop says
//! how many with `executed` (their views are then missing from the history).

pub mod bench;
pub mod engine;
pub mod fantasy;
pub mod openpi;
pub mod server;

pub use engine::{Decision, Engine, Limits, Policy, ServeError, Stats};
pub use fantasy::FantasyPolicy;
pub use server::{spawn, Running, ServerConfig};
