//! The rendezvous over TCP: rank 0 accepts the other ranks, checks who they are and sends them
//! its payload; the length-prefixed frames the TCP backend also speaks.

use std::io::{Read, Write};
use std::net::{SocketAddr, TcpListener, TcpStream, ToSocketAddrs};
use std::time::{Duration, Instant};

use anyhow::{ensure, Context, Result};

use super::DistEnv;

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
    if env.is_main() {
        let listener = match super::local::take_listener(env.rendezvous_port) {
            Some(l) => l,
            None => bind(addr, env)?,
        };
        listener.set_nonblocking(true)?;
        accept_peers(env, &listener, addr, deadline, payload)
    } else {
        connect_to_main(env, addr, deadline)
    }
}

/// Rank 0's listener on `addr` (a launched job; an in-process one has it bound already).
fn bind(addr: SocketAddr, env: &DistEnv) -> Result<TcpListener> {
    TcpListener::bind(addr).with_context(|| {
        format!(
            "rank 0: cannot listen on {addr} (MASTER_ADDR {:?}, port {}; set \
             FANTASYVLN_DIST_PORT for another)",
            env.master_addr, env.rendezvous_port
        )
    })
}

/// Rank 0's half: accepts and checks every other rank, then sends them `payload`.
fn accept_peers(
    env: &DistEnv,
    listener: &TcpListener,
    addr: SocketAddr,
    deadline: Instant,
    payload: &[u8],
) -> Result<Links> {
    let world = env.world_size;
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
}

/// The other ranks' half: connects to rank 0 (retrying until `deadline`) and reads its payload.
fn connect_to_main(env: &DistEnv, addr: SocketAddr, deadline: Instant) -> Result<Links> {
    let world = env.world_size;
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

pub(super) fn write_frame(s: &mut TcpStream, bytes: &[u8]) -> Result<()> {
    s.write_all(&(bytes.len() as u64).to_le_bytes())?;
    s.write_all(bytes)?;
    Ok(())
}

/// Largest frame accepted (4 GiB of f32: above the trainable set of a 7B model with every row).
const MAX_FRAME: u64 = 1 << 32;

pub(super) fn read_frame(s: &mut TcpStream) -> Result<Vec<u8>> {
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
