//! NCCL through cudarc's bindings (candle's `nccl` feature): the unique id over the TCP
//! rendezvous, `ncclCommInitRank` on the device's stream, `ncclAllReduce(Sum)` in f32.

use super::{rendezvous, Collective, DistEnv};
use anyhow::{ensure, Result};
use candle_core::cuda_backend::cudarc::nccl::safe::{Comm, Id, ReduceOp};
use candle_core::cuda_backend::CudaStorage;
use candle_core::{CpuStorage, CustomOp1, Layout, Shape};
use candle_core::{DType, Device, Tensor};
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

    fn cuda_fwd(&self, s: &CudaStorage, l: &Layout) -> candle_core::Result<(CudaStorage, Shape)> {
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
    let comm =
        Comm::from_rank(stream, env.rank, env.world_size, Id::uninit(internal)).map_err(|e| {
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
