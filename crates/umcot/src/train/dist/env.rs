//! The process's place in a data-parallel job, read from the launcher's variables, and the
//! backend it joins the collective with.

use std::time::Duration;

use anyhow::{ensure, Context, Result};
use candle_core::Device;

use qwen25vl::device::DeviceSpec;

use super::{rendezvous, Collective, Single, TcpGroup};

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
    super::nccl::connect(env, device)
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
}
