//! In-process ranks: one data-parallel job run as threads of this process, each rank on its own
//! rayon pool, joined over loopback TCP by the same rendezvous and all-reduce that separate
//! processes use (so the steps are those of a job launched with `WORLD_SIZE` ranks).
//!
//! Why: the tiny preset's products are too small to share between cores. On the 2-core
//! development machine one process on both cores trains at 32 samples/s, two ranks of one
//! thread each at 61 (a four-mode iteration every 4th, batch 8; docs/EXPERIMENTS.md).

use std::net::TcpListener;
use std::sync::Mutex;

use anyhow::{anyhow, ensure, Context, Result};

use super::DistEnv;
use crate::train::runloop::RunOptions;
use crate::train::{train, train_with, TrainConfig, TrainReport};

/// Loopback listeners bound before their rank 0 starts, by port: rank 0 takes its own from here
/// ([`take_listener`]), so no other program can take the port between choosing and listening.
static LISTENERS: Mutex<Vec<(u16, TcpListener)>> = Mutex::new(Vec::new());

/// The listener bound for `port` by [`train_local`], if any (rank 0 of an in-process job).
pub(super) fn take_listener(port: u16) -> Option<TcpListener> {
    let mut held = LISTENERS.lock().unwrap_or_else(|e| e.into_inner());
    let i = held.iter().position(|(p, _)| *p == port)?;
    Some(held.swap_remove(i).1)
}

/// Trains `cfg` as a data-parallel job of `ranks` threads of this process and returns rank 0's
/// report. Each rank takes `batch_size * grad_accum` samples of every iteration, so the job
/// takes the steps of one process with `grad_accum = ranks * grad_accum` (see the module
/// documentation of [`super`]); a run resumes at any rank count. The rayon threads of the
/// machine are shared out between the ranks (at least one each). `ranks = 1` is [`train`].
pub fn train_local(cfg: &TrainConfig, ranks: usize, run: RunOptions) -> Result<TrainReport> {
    ensure!(ranks >= 1, "ranks = 0: a job has at least one rank");
    if ranks == 1 {
        return train(cfg, run);
    }
    ensure!(
        cfg.train.device == "cpu",
        "in-process ranks train on the CPU, but train.device is {:?} (launch one process per \
         GPU with WORLD_SIZE instead)",
        cfg.train.device
    );
    let listener = TcpListener::bind("127.0.0.1:0")
        .context("binding a loopback port for the in-process ranks")?;
    let port = listener.local_addr()?.port();
    LISTENERS
        .lock()
        .unwrap_or_else(|e| e.into_inner())
        .push((port, listener));
    let threads = (rayon::current_num_threads() / ranks).max(1);
    let results: Vec<Result<TrainReport>> = std::thread::scope(|scope| {
        let handles: Vec<_> = (0..ranks)
            .map(|rank| {
                scope.spawn(move || {
                    let env = DistEnv {
                        rank,
                        world_size: ranks,
                        local_rank: rank,
                        master_addr: "127.0.0.1".into(),
                        master_port: port,
                        rendezvous_port: port,
                        backend: Some("tcp".into()),
                        ..DistEnv::single()
                    };
                    let pool = rayon::ThreadPoolBuilder::new()
                        .num_threads(threads)
                        .thread_name(move |i| format!("rank{rank}-{i}"))
                        .build()?;
                    pool.install(|| train_with(cfg, run, &env))
                })
            })
            .collect();
        let mut results = Vec::with_capacity(ranks);
        for (rank, h) in handles.into_iter().enumerate() {
            let r = h
                .join()
                .unwrap_or_else(|_| Err(anyhow!("in-process rank {rank} panicked")));
            if rank == 0 {
                // A rank 0 that stopped before taking its listener leaves the others connected
                // to nobody: closing it makes them fail now instead of at the timeout.
                drop(take_listener(port));
            }
            results.push(r);
        }
        results
    });
    let mut reports = Vec::with_capacity(ranks);
    for (rank, r) in results.into_iter().enumerate() {
        reports.push(r.with_context(|| format!("in-process rank {rank} of {ranks}"))?);
    }
    Ok(reports.swap_remove(0))
}
