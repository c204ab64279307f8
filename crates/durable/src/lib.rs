//! Crash-safe output shared by every crate of the workspace: the one atomic-write helper
//! ([`write_atomic`], [`write_atomic_with`]), fsync of folders and trees ([`sync_dir`],
//! [`sync_tree`]) and the exclusive lock a long job takes on its output ([`OutputLock`]).

mod atomic;
mod lock;

pub use atomic::{
    is_temp_name, publish_dir, remove_temps, sync_dir, sync_tree, temp_path, write_atomic,
    write_atomic_with,
};
pub use lock::OutputLock;
