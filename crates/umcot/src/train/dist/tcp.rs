//! The TCP backend: rank 0 sums every rank's f32 buffer in rank order and sends the sum back
//! (exact and deterministic; what the CPU tests run end to end).

use std::net::TcpStream;

use anyhow::{ensure, Context, Result};
use candle_core::{DType, Device, Tensor};

use super::rendezvous::{read_frame, write_frame};
use super::Collective;

/// The TCP backend: rank 0 sums every rank's buffer in rank order and sends the sum back.
pub struct TcpGroup {
    pub(super) rank: usize,
    pub(super) world_size: usize,
    pub(super) links: Vec<TcpStream>,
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::train::dist::{ensure_same, mean_values, DistEnv};
    use std::net::TcpListener;
    use std::time::Duration;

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
}
