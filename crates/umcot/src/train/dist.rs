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

use std::io::{Read, Write};
use std::net::{SocketAddr, TcpListener, TcpStream, ToSocketAddrs};
use std::time::{Duration, Instant};

use anyhow::{ensure, Context, Result};
use candle_core::{DType, Device, Tensor};

use qwen25vl::device::DeviceSpec;

/// The process's place in a data-parallel job, as a launcher's environment gives it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct DistEnv {
    /// This process's rank (`RANK`), `0..world_size`.
    pub rank: usize,
    /// Processes in the job (`WORLD_SIZE`).
    pub world_size: usize,
    /// This process's GPU on its machine (`LOCAL_RANK`, default: the rank).
    pub local_rank: usize,
    /// Host of rank 0 (`MASTER_ADDR`).
    pub master_addr: String,
    /// The launcher's port on rank 0's host (`MASTER_PORT`).
    pub master_port: u16,
    /// The port rank 0 listens on for the rendezvous (`FANTASYVLN_DIST_PORT`, default
    /// `MASTER_PORT + 1`).
    pub rendezvous_port: u16,
    /// How long a rank waits for the others (`FANTASYVLN_DIST_TIMEOUT` seconds, default 1800):
    /// for the rendezvous and for each exchange of the TCP backend.
    pub timeout: Duration,
    /// `FANTASYVLN_DIST_BACKEND`: `nccl`, `tcp`, or empty for the device's default.
    pub backend: Option<String>,
}

impl DistEnv {
    /// One process alone (world size 1): no rendezvous, reductions are the identity.
    pub fn single() -> DistEnv {
        DistEnv {
            rank: 0,
            world_size: 1,
            local_rank: 0,
            master_addr: "127.0.0.1".into(),
            master_port: 29500,
            rendezvous_port: 29501,
            timeout: Duration::from_secs(1800),
            backend: None,
        }
    }

    /// Reads the launcher's variables; without `WORLD_SIZE` this is [`DistEnv::single`]. Errors
    /// name the variable and its value.
    pub fn from_env() -> Result<DistEnv> {
        Self::from_lookup(|k| std::env::var(k).ok())
    }

    /// [`DistEnv::from_env`] over any variable lookup (for tests).
    pub fn from_lookup(get: impl Fn(&str) -> Option<String>) -> Result<DistEnv> {
        let num = |key: &str| -> Result<Option<usize>> {
            match get(key) {
                None => Ok(None),
                Some(v) => v
                    .trim()
                    .parse::<usize>()
                    .map(Some)
                    .with_context(|| format!("{key}={v:?} is not a non-negative integer")),
            }
        };
        let Some(world_size) = num("WORLD_SIZE")? else {
            return Ok(DistEnv::single());
        };
        ensure!(
            world_size >= 1,
            "WORLD_SIZE=0: a job has at least one process"
        );
        let rank = num("RANK")?.unwrap_or(0);
        ensure!(
            rank < world_size,
            "RANK={rank} is not below WORLD_SIZE={world_size}"
        );
        ensure!(
            world_size == 1 || get("RANK").is_some(),
            "WORLD_SIZE={world_size} but RANK is not set (the launcher gives each process its rank)"
        );
        let local_rank = num("LOCAL_RANK")?.unwrap_or(rank);
        let mut env = DistEnv {
            rank,
            world_size,
            local_rank,
            ..DistEnv::single()
        };
        if let Some(t) = num("FANTASYVLN_DIST_TIMEOUT")? {
            ensure!(
                t > 0,
                "FANTASYVLN_DIST_TIMEOUT=0: give a positive number of seconds"
            );
            env.timeout = Duration::from_secs(t as u64);
        }
        env.backend = get("FANTASYVLN_DIST_BACKEND").filter(|b| !b.is_empty());
        if let Some(b) = &env.backend {
            ensure!(
                b == "nccl" || b == "tcp",
                "FANTASYVLN_DIST_BACKEND={b:?} is not one of nccl, tcp"
            );
        }
        if world_size == 1 {
            return Ok(env);
        }
        env.master_addr = get("MASTER_ADDR").context(format!(
            "WORLD_SIZE={world_size} but MASTER_ADDR is not set (the host of rank 0)"
        ))?;
        let port = |key: &str, v: usize| -> Result<u16> {
            u16::try_from(v)
                .ok()
                .filter(|&p| p > 0)
                .with_context(|| format!("{key}={v} is not a TCP port (1..=65535)"))
        };
        let master = num("MASTER_PORT")?.context(format!(
            "WORLD_SIZE={world_size} but MASTER_PORT is not set"
        ))?;
        env.master_port = port("MASTER_PORT", master)?;
        env.rendezvous_port = match num("FANTASYVLN_DIST_PORT")? {
            Some(p) => port("FANTASYVLN_DIST_PORT", p)?,
            None => port("MASTER_PORT + 1", master + 1)?,
        };
        Ok(env)
    }

    /// Fails unless this is a job of one process, naming `job` and the launcher's
    /// `WORLD_SIZE`: for the commands that do not run data-parallel (perception pretraining).
    pub fn ensure_single(&self, job: &str) -> Result<()> {
        ensure!(
            self.world_size == 1,
            "{job} runs in one process, but WORLD_SIZE={} (RANK={}) asks for a data-parallel \
             job: launch it once, without WORLD_SIZE (only `fantasyvln train` runs data-parallel)",
            self.world_size,
            self.rank
        );
        Ok(())
    }

    /// True for rank 0, the one that writes checkpoints, metrics and plots.
    pub fn is_main(&self) -> bool {
        self.rank == 0
    }

    /// The device of this rank for a `train.device` value: plain `cuda` means this process's
    /// GPU (`cuda:LOCAL_RANK`) in a job of several processes; `cpu` and `cuda:N` are taken as
    /// written.
    pub fn device(&self, name: &str) -> Result<Device> {
        if name == "cuda" && self.world_size > 1 {
            return DeviceSpec::Cuda(self.local_rank)
                .open()
                .map_err(|e| anyhow::anyhow!("train.device {name:?} on rank {}: {e}", self.rank));
        }
        qwen25vl::device::open_named("train.device", name)
    }

    /// Joins the job's collective on `device`: [`Single`] at world size 1, else NCCL for a CUDA
    /// device (with the `nccl` feature) or TCP (see the module documentation).
    pub fn connect(&self, device: &Device) -> Result<Box<dyn Collective>> {
        // World size 1 joins nothing, unless NCCL is asked for by name (to check that path on
        // one GPU: `FANTASYVLN_DIST_BACKEND=nccl WORLD_SIZE=1`).
        if self.world_size == 1 && self.backend.as_deref() != Some("nccl") {
            return Ok(Box::new(Single));
        }
        let nccl = match self.backend.as_deref() {
            Some("tcp") => false,
            Some(_) => true,
            None => device.is_cuda(),
        };
        if nccl {
            ensure!(
                device.is_cuda(),
                "FANTASYVLN_DIST_BACKEND=nccl needs a CUDA train.device (this rank has {device:?})"
            );
            return nccl_connect(self, device);
        }
        let links = rendezvous(self, &[])?;
        Ok(Box::new(TcpGroup {
            rank: self.rank,
            world_size: self.world_size,
            links: links.peers,
        }))
    }
}

/// A group of processes that can sum a tensor across ranks.
pub trait Collective: Send {
    /// This process's rank.
    fn rank(&self) -> usize;
    /// Processes in the group.
    fn world_size(&self) -> usize;
    /// The element-wise sum of `t` over all ranks (every rank passes the same shape), as an f32
    /// tensor of `t`'s shape on `t`'s device. Every rank gets the same values.
    fn all_reduce_sum(&mut self, t: &Tensor) -> Result<Tensor>;
    /// True for [`Single`], whose reductions are skipped (a one-rank NCCL group still runs them,
    /// which is how one GPU checks that path).
    fn is_single(&self) -> bool {
        false
    }
}

/// The group of one: the sum is the tensor itself.
#[derive(Debug, Default, Clone, Copy)]
pub struct Single;

impl Collective for Single {
    fn rank(&self) -> usize {
        0
    }
    fn world_size(&self) -> usize {
        1
    }
    fn all_reduce_sum(&mut self, t: &Tensor) -> Result<Tensor> {
        Ok(t.to_dtype(DType::F32)?)
    }
    fn is_single(&self) -> bool {
        true
    }
}

/// The mean over ranks of each value of `xs` (host numbers: losses, accuracies).
pub fn mean_values(c: &mut dyn Collective, xs: &mut [f64], device: &Device) -> Result<()> {
    if c.is_single() || xs.is_empty() {
        return Ok(());
    }
    let t = Tensor::from_vec(
        xs.iter().map(|&x| x as f32).collect::<Vec<f32>>(),
        xs.len(),
        device,
    )?;
    let sum = c.all_reduce_sum(&t)?.to_vec1::<f32>()?;
    let w = c.world_size() as f64;
    for (x, s) in xs.iter_mut().zip(sum) {
        *x = s as f64 / w;
    }
    Ok(())
}

/// Replaces the figures of one iteration by the job's: losses, accuracies and alignment terms
/// averaged over the ranks (every rank's share of the iteration is the same size), `stop`
/// targets summed and the stop recall recomputed from the summed hits. Every rank then holds
/// the same figures, so the non-finite guard stops all of them at the same iteration. The
/// gradient norms are already the job's (taken after the all-reduce).
pub fn mean_stats(
    c: &mut dyn Collective,
    stats: &mut super::IterationStats,
    device: &Device,
) -> Result<()> {
    if c.is_single() {
        return Ok(());
    }
    let w = c.world_size() as f64;
    let mut xs = vec![
        stats.loss,
        stats.align.unwrap_or(0.0),
        stats.align_kl.unwrap_or(0.0),
    ];
    for m in stats.modes.values() {
        let hits = m.stop_recall.unwrap_or(0.0) * m.stop_targets as f64;
        xs.extend([
            m.loss,
            m.token_acc,
            m.action_acc,
            m.align.unwrap_or(0.0),
            m.align_kl.unwrap_or(0.0),
            m.stop_targets as f64,
            hits,
        ]);
    }
    mean_values(c, &mut xs, device)?;
    let mut it = xs.into_iter();
    let mut next = || it.next().unwrap_or(0.0);
    stats.loss = next();
    let (align, align_kl) = (next(), next());
    stats.align = stats.align.map(|_| align);
    stats.align_kl = stats.align_kl.map(|_| align_kl);
    for m in stats.modes.values_mut() {
        m.loss = next();
        m.token_acc = next();
        m.action_acc = next();
        let (al, kl) = (next(), next());
        m.align = m.align.map(|_| al);
        m.align_kl = m.align_kl.map(|_| kl);
        let targets = (next() * w).round();
        let hits = (next() * w).round();
        m.stop_targets = targets as usize;
        m.stop_recall = (targets > 0.0).then(|| hits / targets);
    }
    Ok(())
}

/// Returns once every rank of the group has called it (a one-value all-reduce; a no-op alone).
pub fn barrier(c: &mut dyn Collective, device: &Device) -> Result<()> {
    if c.is_single() {
        return Ok(());
    }
    c.all_reduce_sum(&Tensor::zeros(1, DType::F32, device)?)
        .with_context(|| format!("rank {}: waiting for the other ranks", c.rank()))?;
    Ok(())
}

/// Fails unless every rank passes the same `values` (the step and cursor a run starts from, so
/// that no rank resumed from another checkpoint than rank 0).
pub fn ensure_same(
    c: &mut dyn Collective,
    values: &[usize],
    what: &str,
    device: &Device,
) -> Result<()> {
    if c.is_single() {
        return Ok(());
    }
    // Each value against its square: equal on every rank iff sum(x)^2 == W * sum(x^2).
    let mut xs: Vec<f64> = values.iter().map(|&v| v as f64).collect();
    xs.extend(values.iter().map(|&v| (v as f64) * (v as f64)));
    let own = xs.clone();
    mean_values(c, &mut xs, device)?;
    let n = values.len();
    for i in 0..n {
        let (mean, mean_sq) = (xs[i], xs[n + i]);
        let spread = (mean_sq - mean * mean).max(0.0);
        ensure!(
            spread <= 1e-6 * mean_sq.max(1.0) && (own[i] - mean).abs() <= 1e-3 * mean.max(1.0),
            "rank {}: {what} differs between ranks (this rank has {}, the mean is {mean})",
            c.rank(),
            values[i]
        );
    }
    Ok(())
}

// ---------------------------------------------------------------------------------------------
// Rendezvous over TCP

const MAGIC: &[u8; 4] = b"FVDP";

/// The TCP links of a rendezvous: on rank 0 one stream per other rank (index `r - 1` is rank
/// `r`), elsewhere the stream to rank 0; and what rank 0 sent to everyone.
pub struct Links {
    /// The open streams.
    pub peers: Vec<TcpStream>,
    /// Rank 0's payload (e.g. the NCCL unique id); on rank 0 itself, what it sent.
    pub payload: Vec<u8>,
}

fn resolve(env: &DistEnv) -> Result<SocketAddr> {
    (env.master_addr.as_str(), env.rendezvous_port)
        .to_socket_addrs()
        .with_context(|| {
            format!(
                "MASTER_ADDR={:?}: cannot resolve it (port {})",
                env.master_addr, env.rendezvous_port
            )
        })?
        .next()
        .with_context(|| format!("MASTER_ADDR={:?} resolves to no address", env.master_addr))
}

/// Connects the ranks of `env`: rank 0 accepts `world_size - 1` connections on
/// `MASTER_ADDR:rendezvous_port`, checks each peer's rank and world size, and sends `payload`
/// to all; the others connect (retrying until `env.timeout`, rank 0 may start later) and
/// receive it.
pub fn rendezvous(env: &DistEnv, payload: &[u8]) -> Result<Links> {
    let addr = resolve(env)?;
    let deadline = Instant::now() + env.timeout;
    let world = env.world_size;
    if env.is_main() {
        let listener = TcpListener::bind(addr).with_context(|| {
            format!(
                "rank 0: cannot listen on {addr} (MASTER_ADDR {:?}, port {}; set \
                 FANTASYVLN_DIST_PORT for another)",
                env.master_addr, env.rendezvous_port
            )
        })?;
        listener.set_nonblocking(true)?;
        let mut peers: Vec<Option<TcpStream>> = (1..world).map(|_| None).collect();
        let mut joined = 0;
        while joined < world - 1 {
            match listener.accept() {
                Ok((mut s, from)) => {
                    s.set_nonblocking(false)?;
                    setup(&s, env.timeout)?;
                    let (rank, their_world) =
                        read_hello(&mut s).with_context(|| format!("rank 0: a peer at {from}"))?;
                    ensure!(
                        their_world == world,
                        "rank {rank} at {from} has WORLD_SIZE={their_world}, rank 0 has {world}"
                    );
                    ensure!(
                        (1..world).contains(&rank),
                        "a peer at {from} says it is rank {rank} (expected 1..{world})"
                    );
                    let slot = &mut peers[rank - 1];
                    ensure!(slot.is_none(), "two peers say they are rank {rank}");
                    *slot = Some(s);
                    joined += 1;
                }
                Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => {
                    ensure!(
                        Instant::now() < deadline,
                        "rank 0: {joined} of {} peers joined within {:?} on {addr}",
                        world - 1,
                        env.timeout
                    );
                    std::thread::sleep(Duration::from_millis(20));
                }
                Err(e) => return Err(e).context(format!("rank 0: accepting on {addr}")),
            }
        }
        let mut peers: Vec<TcpStream> = peers.into_iter().flatten().collect();
        for s in &mut peers {
            write_frame(s, payload)?;
        }
        Ok(Links {
            peers,
            payload: payload.to_vec(),
        })
    } else {
        let mut s = loop {
            match TcpStream::connect_timeout(&addr, Duration::from_secs(5)) {
                Ok(s) => break s,
                Err(e) => {
                    if Instant::now() >= deadline {
                        return Err(e).context(format!(
                            "rank {}: rank 0 did not answer on {addr} within {:?}",
                            env.rank, env.timeout
                        ));
                    }
                    std::thread::sleep(Duration::from_millis(100));
                }
            }
        };
        setup(&s, env.timeout)?;
        s.write_all(MAGIC)?;
        s.write_all(&(env.rank as u32).to_le_bytes())?;
        s.write_all(&(world as u32).to_le_bytes())?;
        let payload = read_frame(&mut s)
            .with_context(|| format!("rank {}: reading rank 0's greeting", env.rank))?;
        Ok(Links {
            peers: vec![s],
            payload,
        })
    }
}

fn setup(s: &TcpStream, timeout: Duration) -> Result<()> {
    s.set_nodelay(true)?;
    s.set_read_timeout(Some(timeout))?;
    s.set_write_timeout(Some(timeout))?;
    Ok(())
}

fn read_hello(s: &mut TcpStream) -> Result<(usize, usize)> {
    let mut buf = [0u8; 12];
    s.read_exact(&mut buf).context("reading its greeting")?;
    ensure!(
        &buf[..4] == MAGIC,
        "it is not a fantasyvln rank (bad greeting)"
    );
    let rank = u32::from_le_bytes(buf[4..8].try_into().unwrap_or_default()) as usize;
    let world = u32::from_le_bytes(buf[8..12].try_into().unwrap_or_default()) as usize;
    Ok((rank, world))
}

fn write_frame(s: &mut TcpStream, bytes: &[u8]) -> Result<()> {
    s.write_all(&(bytes.len() as u64).to_le_bytes())?;
    s.write_all(bytes)?;
    Ok(())
}

/// Largest frame accepted (4 GiB of f32: above the trainable set of a 7B model with every row).
const MAX_FRAME: u64 = 1 << 32;

fn read_frame(s: &mut TcpStream) -> Result<Vec<u8>> {
    let mut len = [0u8; 8];
    s.read_exact(&mut len)?;
    let len = u64::from_le_bytes(len);
    ensure!(
        len <= MAX_FRAME,
        "a frame of {len} bytes (more than {MAX_FRAME})"
    );
    let mut buf = vec![0u8; len as usize];
    s.read_exact(&mut buf)?;
    Ok(buf)
}

// ---------------------------------------------------------------------------------------------
// The TCP backend

/// The TCP backend: rank 0 sums every rank's buffer in rank order and sends the sum back.
pub struct TcpGroup {
    rank: usize,
    world_size: usize,
    links: Vec<TcpStream>,
}

fn f32_bytes(xs: &[f32]) -> Vec<u8> {
    xs.iter().flat_map(|x| x.to_le_bytes()).collect()
}

fn bytes_f32(b: &[u8]) -> Vec<f32> {
    b.chunks_exact(4)
        .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
        .collect()
}

impl Collective for TcpGroup {
    fn rank(&self) -> usize {
        self.rank
    }
    fn world_size(&self) -> usize {
        self.world_size
    }
    fn all_reduce_sum(&mut self, t: &Tensor) -> Result<Tensor> {
        let shape = t.shape().clone();
        let mine: Vec<f32> = t
            .to_dtype(DType::F32)?
            .flatten_all()?
            .to_device(&Device::Cpu)?
            .to_vec1()?;
        let sum = if self.rank == 0 {
            let mut acc = mine;
            for (i, s) in self.links.iter_mut().enumerate() {
                let theirs = read_frame(s)
                    .with_context(|| format!("rank 0: all-reduce, reading rank {}", i + 1))?;
                ensure!(
                    theirs.len() == acc.len() * 4,
                    "all-reduce: rank {} sent {} values, rank 0 has {}",
                    i + 1,
                    theirs.len() / 4,
                    acc.len()
                );
                for (a, b) in acc.iter_mut().zip(bytes_f32(&theirs)) {
                    *a += b;
                }
            }
            let bytes = f32_bytes(&acc);
            for (i, s) in self.links.iter_mut().enumerate() {
                write_frame(s, &bytes)
                    .with_context(|| format!("rank 0: all-reduce, sending to rank {}", i + 1))?;
            }
            acc
        } else {
            let s = &mut self.links[0];
            write_frame(s, &f32_bytes(&mine))
                .with_context(|| format!("rank {}: all-reduce, sending to rank 0", self.rank))?;
            let back = read_frame(s)
                .with_context(|| format!("rank {}: all-reduce, reading rank 0", self.rank))?;
            ensure!(
                back.len() == mine.len() * 4,
                "all-reduce: rank 0 sent {} values back, rank {} has {}",
                back.len() / 4,
                self.rank,
                mine.len()
            );
            bytes_f32(&back)
        };
        Ok(Tensor::from_vec(sum, shape, t.device())?)
    }
}

// ---------------------------------------------------------------------------------------------
// The NCCL backend

#[cfg(not(feature = "nccl"))]
fn nccl_connect(env: &DistEnv, _device: &Device) -> Result<Box<dyn Collective>> {
    anyhow::bail!(
        "WORLD_SIZE={} on a CUDA device needs a build with `--features nccl` (tools/gpu/build.sh \
         builds one), or FANTASYVLN_DIST_BACKEND=tcp",
        env.world_size
    )
}

#[cfg(feature = "nccl")]
fn nccl_connect(env: &DistEnv, device: &Device) -> Result<Box<dyn Collective>> {
    nccl::connect(env, device)
}

#[cfg(feature = "nccl")]
mod nccl {
    //! NCCL through cudarc's bindings (candle's `nccl` feature): the unique id over the TCP
    //! rendezvous, `ncclCommInitRank` on the device's stream, `ncclAllReduce(Sum)` in f32.

    use super::*;
    use candle_core::cuda_backend::cudarc::nccl::safe::{Comm, Id, ReduceOp};
    use candle_core::cuda_backend::CudaStorage;
    use candle_core::{CpuStorage, CustomOp1, Layout, Shape};
    use std::sync::Arc;

    /// The communicator, shared with the custom op that runs the all-reduce.
    struct SharedComm(Comm);

    // SAFETY: NCCL communicators must not be used from two threads at once. The trainer runs
    // every collective from its one training thread, in program order on the device's stream;
    // the op holding this is applied only there.
    unsafe impl Send for SharedComm {}
    unsafe impl Sync for SharedComm {}

    /// `ncclAllReduce(Sum)` of a contiguous f32 tensor, as a candle op without backward.
    struct AllReduceSum(Arc<SharedComm>);

    impl CustomOp1 for AllReduceSum {
        fn name(&self) -> &'static str {
            "nccl-all-reduce-sum"
        }

        fn cpu_fwd(&self, _: &CpuStorage, _: &Layout) -> candle_core::Result<(CpuStorage, Shape)> {
            candle_core::bail!("the NCCL all-reduce runs on CUDA tensors only")
        }

        fn cuda_fwd(
            &self,
            s: &CudaStorage,
            l: &Layout,
        ) -> candle_core::Result<(CudaStorage, Shape)> {
            let (start, end) = l
                .contiguous_offsets()
                .ok_or_else(|| candle_core::Error::Msg("all-reduce of a strided tensor".into()))?;
            let src = s.as_cuda_slice::<f32>()?.slice(start..end);
            // SAFETY: every element is written by the all-reduce before anything reads it.
            let mut dst = unsafe { s.device.alloc::<f32>(end - start) }?;
            self.0
                 .0
                .all_reduce(&src, &mut dst, &ReduceOp::Sum)
                .map_err(|e| candle_core::Error::Msg(format!("ncclAllReduce: {e:?}")))?;
            Ok((
                CudaStorage::wrap_cuda_slice(dst, s.device.clone()),
                l.shape().clone(),
            ))
        }
    }

    /// The NCCL group of one rank.
    pub(super) struct NcclGroup {
        rank: usize,
        world_size: usize,
        comm: Arc<SharedComm>,
    }

    impl Collective for NcclGroup {
        fn rank(&self) -> usize {
            self.rank
        }
        fn world_size(&self) -> usize {
            self.world_size
        }
        fn all_reduce_sum(&mut self, t: &Tensor) -> Result<Tensor> {
            let t = t.to_dtype(DType::F32)?.contiguous()?;
            Ok(t.apply_op1_no_bwd(&AllReduceSum(self.comm.clone()))?)
        }
    }

    pub(super) fn connect(env: &DistEnv, device: &Device) -> Result<Box<dyn Collective>> {
        let cuda = device.as_cuda_device()?;
        let id = if env.is_main() {
            Some(Id::new().map_err(|e| anyhow::anyhow!("ncclGetUniqueId: {e:?}"))?)
        } else {
            None
        };
        let bytes: Vec<u8> = id
            .map(|id| id.internal().iter().map(|&c| c as u8).collect())
            .unwrap_or_default();
        let links = rendezvous(env, &bytes)?;
        ensure!(
            links.payload.len() == 128,
            "rank {}: the NCCL id from rank 0 has {} bytes, not 128",
            env.rank,
            links.payload.len()
        );
        let mut internal = [0 as std::ffi::c_char; 128];
        for (d, &b) in internal.iter_mut().zip(&links.payload) {
            *d = b as std::ffi::c_char;
        }
        let stream = cuda.cuda_stream();
        stream
            .context()
            .bind_to_thread()
            .map_err(|e| anyhow::anyhow!("binding the CUDA context: {e:?}"))?;
        let comm = Comm::from_rank(stream, env.rank, env.world_size, Id::uninit(internal))
            .map_err(|e| {
                anyhow::anyhow!(
                    "rank {}: ncclCommInitRank (world size {}): {e:?}",
                    env.rank,
                    env.world_size
                )
            })?;
        drop(links);
        Ok(Box::new(NcclGroup {
            rank: env.rank,
            world_size: env.world_size,
            comm: Arc::new(SharedComm(comm)),
        }))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::collections::HashMap;

    fn lookup(vars: &[(&str, &str)]) -> impl Fn(&str) -> Option<String> {
        let m: HashMap<String, String> = vars
            .iter()
            .map(|(k, v)| (k.to_string(), v.to_string()))
            .collect();
        move |k| m.get(k).cloned()
    }

    #[test]
    fn the_launcher_variables_are_read_and_bad_ones_named() -> Result<()> {
        assert_eq!(DistEnv::from_lookup(lookup(&[]))?, DistEnv::single());
        let e = DistEnv::from_lookup(lookup(&[
            ("WORLD_SIZE", "4"),
            ("RANK", "2"),
            ("LOCAL_RANK", "1"),
            ("MASTER_ADDR", "node0"),
            ("MASTER_PORT", "29500"),
        ]))?;
        assert_eq!((e.rank, e.world_size, e.local_rank), (2, 4, 1));
        assert_eq!((e.master_port, e.rendezvous_port), (29500, 29501));
        assert!(!e.is_main());
        let bad = |vars: &[(&str, &str)], needle: &str| {
            let msg = format!("{:#}", DistEnv::from_lookup(lookup(vars)).unwrap_err());
            assert!(msg.contains(needle), "{msg}");
        };
        bad(&[("WORLD_SIZE", "two")], "WORLD_SIZE=\"two\"");
        bad(&[("WORLD_SIZE", "2"), ("RANK", "2")], "RANK=2");
        bad(&[("WORLD_SIZE", "2"), ("RANK", "1")], "MASTER_ADDR");
        bad(
            &[
                ("WORLD_SIZE", "2"),
                ("RANK", "1"),
                ("MASTER_ADDR", "h"),
                ("MASTER_PORT", "70000"),
            ],
            "MASTER_PORT=70000",
        );
        bad(
            &[("WORLD_SIZE", "1"), ("FANTASYVLN_DIST_BACKEND", "mpi")],
            "mpi",
        );
        DistEnv::single().ensure_single("pretrain")?;
        let msg = format!("{:#}", e.ensure_single("pretrain").unwrap_err());
        assert!(
            msg.contains("pretrain") && msg.contains("WORLD_SIZE=4"),
            "{msg}"
        );
        Ok(())
    }

    /// Three ranks on loopback (threads here; processes in `tests/dist.rs`): every rank gets the
    /// same sum, and a rank's wrong length is an error naming it.
    #[test]
    fn tcp_all_reduce_sums_across_ranks() -> Result<()> {
        let port = free_port();
        let env = |rank| DistEnv {
            rank,
            world_size: 3,
            local_rank: rank,
            master_addr: "127.0.0.1".into(),
            master_port: port - 1,
            rendezvous_port: port,
            timeout: Duration::from_secs(20),
            backend: Some("tcp".into()),
        };
        let handles: Vec<_> = (0..3)
            .map(|r| {
                let e = env(r);
                std::thread::spawn(move || -> Result<(Vec<f32>, Vec<f64>)> {
                    let mut c = e.connect(&Device::Cpu)?;
                    assert_eq!((c.rank(), c.world_size()), (r, 3));
                    let t = Tensor::new(&[[r as f32, 1.0], [2.0 * r as f32, -1.5]], &Device::Cpu)?;
                    let s = c.all_reduce_sum(&t)?;
                    assert_eq!(s.dims(), &[2, 2]);
                    let mut xs = vec![r as f64, 10.0];
                    mean_values(c.as_mut(), &mut xs, &Device::Cpu)?;
                    ensure_same(c.as_mut(), &[7, 1234], "the step", &Device::Cpu)?;
                    let err = ensure_same(c.as_mut(), &[r], "the cursor", &Device::Cpu);
                    assert!(err.is_err(), "rank {r}: different values passed");
                    Ok((s.flatten_all()?.to_vec1()?, xs))
                })
            })
            .collect();
        for h in handles {
            let (sum, xs) = h.join().expect("rank thread")?;
            assert_eq!(sum, vec![3.0, 3.0, 6.0, -4.5]);
            assert_eq!(xs, vec![1.0, 10.0]);
        }
        Ok(())
    }

    fn free_port() -> u16 {
        let l = TcpListener::bind("127.0.0.1:0").unwrap();
        l.local_addr().unwrap().port()
    }

    #[test]
    fn world_size_one_is_the_identity() -> Result<()> {
        let mut c = DistEnv::single().connect(&Device::Cpu)?;
        let t = Tensor::new(&[1.5f32, -2.0], &Device::Cpu)?;
        assert_eq!(c.all_reduce_sum(&t)?.to_vec1::<f32>()?, vec![1.5f32, -2.0]);
        let mut xs = [3.0];
        mean_values(c.as_mut(), &mut xs, &Device::Cpu)?;
        assert_eq!(xs, [3.0]);
        Ok(())
    }
}
