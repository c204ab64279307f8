//! Data-parallel training: one process per device, gradients averaged every optimizer step.
//!
//! A launcher (`torchrun --no-python`, SLURM, a shell loop) starts `WORLD_SIZE` copies of
//! `fantasyvln train` and gives each `RANK`, `LOCAL_RANK`, `MASTER_ADDR` and `MASTER_PORT`
//! ([`DistEnv::from_env`]). Rank 0 listens on the rendezvous port (`MASTER_PORT + 1`, since
//! torchrun's own store may hold `MASTER_PORT`; `FANTASYVLN_DIST_PORT` overrides it), the others
//! connect to it ([`rendezvous`]). Then, per backend:
//!
//! - **NCCL** (CUDA devices, a build with the `nccl` feature): rank 0 creates the NCCL unique
//!   id and sends its 128 bytes over that TCP link; every rank joins the communicator on its
//!   device's stream, and the gradients are summed by `ncclAllReduce` in f32 on the GPU.
//! - **TCP** (the CPU, or `FANTASYVLN_DIST_BACKEND=tcp` on any device): the links stay open and
//!   rank 0 sums the f32 buffers of every rank in rank order and sends the sum back. Slow for
//!   large models, exact and deterministic: it is what the CPU tests run end to end.
//!
//! At world size 1 (no `WORLD_SIZE`, or `WORLD_SIZE=1`) nothing connects and every reduction is
//! the identity, so a single-process run is exactly what it was before this module.
//!
//! What the trainer does with it ([`super::trainer::train_with`], through the shared run loop
//! [`super::runloop`]): each rank takes its own `batch_size * grad_accum` samples of the global
//! iteration (rank `r` the `r`-th block of the seeded stream; no sample twice), the optimizer
//! averages the gradients over ranks before the norm, the clip and the update
//! ([`super::AdamW::set_collective`]), so world size `W` with `grad_accum = A` takes the same
//! steps as one process with `grad_accum = W * A`; the iteration's figures are averaged over
//! the ranks ([`mean_stats`]); only rank 0 writes checkpoints, metrics and plots; the data
//! cursor counts global samples, so a run resumes at any world size. Perception pretraining
//! (`crate::pretrain`) runs in one process only.
//!
//! [`train_local`] runs such a job as threads of one process (each rank its own rayon pool, the
//! same rendezvous and TCP all-reduce over loopback): on the CPU, where the tiny preset's
//! products are too small to share between cores, two ranks of one thread each train about
//! twice as fast as one process on two cores.
//!
//! The files: `env` (the launcher's variables and the backend a rank joins), `collective` (the
//! [`Collective`] trait and the reductions the trainer makes with it), `rendezvous` (the TCP
//! links and their frames), `tcp` (the TCP backend), `local` (in-process ranks) and `nccl` (the NCCL backend, with the
//! `nccl` feature).

mod collective;
mod env;
mod local;
#[cfg(feature = "nccl")]
mod nccl;
mod rendezvous;
mod tcp;

pub use collective::{barrier, ensure_same, mean_stats, mean_values, Collective, Single};
pub use env::DistEnv;
pub use local::train_local;
pub use rendezvous::{rendezvous, Links};
pub use tcp::TcpGroup;
