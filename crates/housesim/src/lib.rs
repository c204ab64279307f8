//! housesim: an embedded multi-room house simulator that keeps the Habitat + HM3D contract of
//! LH-VLN (continuous 2-D pose with collision and sliding, `forward` 0.25 m, 30-degree turns,
//! geodesic distance on a navigation grid with the agent's radius, a greedy geodesic expert,
//! three RGB views at yaw +60/0/-60 with HFOV 90) and writes datasets in the LH-VLN on-disk
//! format.
//!
//! Entry points: [`HouseEnv::for_scene`] (an `lhvln::Env` rebuilt from a dataset's scene id),
//! [`dataset::generate`] (`sim gen`), [`topdown::composite`] (`sim view`), [`bench`].

pub mod bench;
pub mod catalog;
pub mod dataset;
pub mod env;
pub mod expert;
pub mod geodesic;
pub mod grid;
pub mod house;
pub mod look;
pub mod motion;
pub mod perception;
pub mod render;
pub mod scene;
pub mod taskgen;
pub mod topdown;
pub mod world;

pub use env::HouseEnv;
pub use house::{House, HouseParams, Preset};
pub use scene::SimParams;
pub use world::World;
