//! LH-VLN: the benchmark's on-disk format, metrics, the `Env`/`Agent` contract and the online
//! evaluation loop. Knows nothing of models or of a particular simulator.

pub mod agents;
pub mod env;
pub mod episode;
pub mod eval;
pub mod format;
pub mod interval;
pub mod metrics;
pub mod remote;
pub mod results;
pub mod rooms;

pub use env::{Action, Agent, Env, Observation, Pose, Privileged, Views};
pub use episode::{Episode, EpisodeKind, Robot, Target};
pub use eval::{evaluate, run_episode, EvalOptions, EvalSummary, StartMode};
/// A stable 64-bit FNV-1a hash of a string: seeds derived from names (episode ids, object
/// categories) that must not change between builds or platforms.
pub fn fnv1a(s: &str) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for b in s.bytes() {
        h ^= b as u64;
        h = h.wrapping_mul(0x0100_0000_01b3);
    }
    h
}

pub use metrics::{compute_buckets, BucketMetrics, EpisodeRecord, IsrMode, NavigationMetrics};
