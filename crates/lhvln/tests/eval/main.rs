//! The evaluation loop on a small in-test environment (an open rectangular room: geodesic
//! distance is Euclidean, walls block forward moves), checking the official protocol.
//!
//! The files: `room` (the environment, recorded episodes and a scripted agent), `episode` (one
//! episode: the protocol's counting, budget, starts and trace) and `parallel` (`evaluate` over
//! many episodes and workers).

mod episode;
mod parallel;
mod room;
