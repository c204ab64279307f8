//! The inference worker: one thread owns the policy (the model is built on it, so it need not
//! be `Send`) and every session; requests reach it through a bounded queue, so at most
//! `max_in_flight` wait and the rest are refused at once (back-pressure, not an unbounded
//! backlog).

use std::collections::{HashMap, VecDeque};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::mpsc::{sync_channel, Receiver, RecvTimeoutError, SyncSender, TrySendError};
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::Result;
use lhvln::{Action, Views};
use serde::Serialize;

use crate::openpi::{StepReply, StepRequest};

/// A policy the server steps, one session per client episode.
pub trait Policy: 'static {
    /// What the policy keeps per session.
    type Session: 'static;
    /// A fresh session (an episode) for `instruction`; `id` may seed sampling.
    fn start(&mut self, id: &str, instruction: &str) -> Result<Self::Session>;
    /// The session's instruction.
    fn instruction(session: &Self::Session) -> &str;
    /// One step: `executed` actions of the previous reply were run by the client (1: only
    /// the first, one observation per action); `stop_count` overrides the session's count.
    fn step(
        &mut self,
        session: &mut Self::Session,
        views: Arc<Views>,
        stop_count: Option<usize>,
        executed: usize,
    ) -> Result<Decision>;
}

/// What one step decided.
#[derive(Debug, Clone, PartialEq)]
pub struct Decision {
    /// The action now, then those already decided after it (1-5).
    pub actions: Vec<Action>,
    /// Whether the model ran.
    pub model_call: bool,
    /// The stop count of the prompt.
    pub stop_count: usize,
    /// The CoT answer text of this step's call, if any.
    pub reasoning: Option<String>,
}

/// The server's limits.
#[derive(Debug, Clone, Serialize)]
pub struct Limits {
    /// Largest request body or WebSocket frame in bytes.
    pub max_body_bytes: usize,
    /// Largest image side in pixels.
    pub max_image_side: usize,
    /// Most live sessions; past it the least recently used is evicted.
    pub max_sessions: usize,
    /// A session unused this long is dropped.
    #[serde(serialize_with = "secs")]
    pub idle_timeout: Duration,
    /// Requests waiting for or in the policy at once; more are refused with `busy`.
    pub max_in_flight: usize,
}

fn secs<S: serde::Serializer>(d: &Duration, s: S) -> std::result::Result<S::Ok, S::Error> {
    s.serialize_f64(d.as_secs_f64())
}

impl Default for Limits {
    fn default() -> Self {
        Limits {
            max_body_bytes: 16 << 20,
            max_image_side: 1024,
            max_sessions: 64,
            idle_timeout: Duration::from_secs(600),
            max_in_flight: 16,
        }
    }
}

/// A request the server refuses or fails, with the HTTP status and a short kind.
#[derive(Debug, Clone, PartialEq)]
pub struct ServeError {
    /// HTTP status (400, 401, 404, 413, 500, 503).
    pub status: u16,
    /// `bad_request`, `unauthorized`, `too_large`, `unknown_session`, `busy`, `policy_error`,
    /// `shutting_down`.
    pub kind: &'static str,
    /// For a person.
    pub message: String,
}

impl ServeError {
    /// A new error.
    pub fn new(status: u16, kind: &'static str, message: impl Into<String>) -> ServeError {
        ServeError {
            status,
            kind,
            message: message.into(),
        }
    }

    /// `bad_request` (400).
    pub fn bad(e: impl std::fmt::Display) -> ServeError {
        ServeError::new(400, "bad_request", e.to_string())
    }
}

impl std::fmt::Display for ServeError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}: {}", self.kind, self.message)
    }
}

enum Job {
    Step {
        req: StepRequest,
        /// The connection's own session (a WebSocket without a `session` field).
        default_session: Option<String>,
        enqueued: Instant,
        reply: tokio::sync::oneshot::Sender<Result<StepReply, ServeError>>,
    },
    Drop(String),
    Stats(tokio::sync::oneshot::Sender<Stats>),
}

/// Counters of the worker.
#[derive(Debug, Clone, Default, Serialize)]
pub struct Stats {
    /// Live sessions.
    pub sessions: usize,
    /// Steps answered.
    pub steps: u64,
    /// Sessions evicted for room.
    pub evicted: u64,
    /// Sessions dropped after the idle timeout.
    pub expired: u64,
}

/// The handle to the inference worker (cheap to clone).
#[derive(Clone)]
pub struct Engine {
    tx: SyncSender<Job>,
    limits: Arc<Limits>,
    /// Step requests queued for the worker (not yet taken): what `max_in_flight` bounds.
    /// Counted apart from the channel, whose session drops and stats requests must never make
    /// a step look busy.
    waiting: Arc<AtomicUsize>,
}

/// Channel room for control jobs (session drops, stats) beside the queued steps.
const CONTROL_SLOTS: usize = 64;

struct Entry<S> {
    session: S,
    used: Instant,
}

struct Worker<P: Policy> {
    policy: P,
    sessions: HashMap<String, Entry<P::Session>>,
    /// Why recently dropped sessions went, for a clear error when a client comes back.
    gone: VecDeque<(String, &'static str)>,
    limits: Arc<Limits>,
    counter: u64,
    salt: u64,
    stats: Stats,
}

const GONE_KEPT: usize = 4096;

impl<P: Policy> Worker<P> {
    fn forget(&mut self, id: String, why: &'static str) {
        self.gone.push_back((id, why));
        while self.gone.len() > GONE_KEPT {
            self.gone.pop_front();
        }
    }

    fn sweep(&mut self) {
        let idle = self.limits.idle_timeout;
        let now = Instant::now();
        let old: Vec<String> = self
            .sessions
            .iter()
            .filter(|(_, e)| now.duration_since(e.used) >= idle)
            .map(|(k, _)| k.clone())
            .collect();
        for k in old {
            self.sessions.remove(&k);
            self.stats.expired += 1;
            self.forget(k, "expired");
        }
    }

    fn unknown(&self, id: &str) -> ServeError {
        let why = self
            .gone
            .iter()
            .rev()
            .find(|(k, _)| k == id)
            .map(|(_, w)| *w);
        let l = &self.limits;
        let what = match why {
            Some("expired") => format!(
                "expired after {} s without a request",
                l.idle_timeout.as_secs_f64()
            ),
            Some("evicted") => format!(
                "was evicted to make room (at most {} sessions; the least recently used goes)",
                l.max_sessions
            ),
            Some("closed") => "ended with its WebSocket connection".to_string(),
            _ => "is unknown".to_string(),
        };
        ServeError::new(
            404,
            "unknown_session",
            format!(
                "session {id:?} {what}; send reset: true with an instruction to start it again"
            ),
        )
    }

    fn step(
        &mut self,
        req: StepRequest,
        default_session: Option<String>,
    ) -> Result<StepReply, ServeError> {
        self.sweep();
        let views = req
            .images
            .clone()
            .ok_or_else(|| ServeError::bad("\"images\" with left, front and right is required"))?;
        let explicit = req.session.is_some();
        let id = match req.session.clone().or(default_session) {
            Some(id) => id,
            None => {
                self.counter += 1;
                format!(
                    "s{}-{:08x}",
                    self.counter,
                    self.salt as u32 ^ self.counter as u32
                )
            }
        };
        let exists = self.sessions.contains_key(&id);
        let instruction_changed = match (&req.instruction, self.sessions.get(&id)) {
            (Some(i), Some(e)) => P::instruction(&e.session) != i,
            _ => false,
        };
        if !exists && explicit && !req.reset {
            return Err(self.unknown(&id));
        }
        if !exists || req.reset || instruction_changed {
            let instruction = req
                .instruction
                .as_deref()
                .ok_or_else(|| ServeError::bad("\"instruction\" is required to start a session"))?;
            if !exists {
                while self.sessions.len() >= self.limits.max_sessions.max(1) {
                    let Some(k) = self
                        .sessions
                        .iter()
                        .min_by_key(|(_, e)| e.used)
                        .map(|(k, _)| k.clone())
                    else {
                        break;
                    };
                    self.sessions.remove(&k);
                    self.stats.evicted += 1;
                    tracing::info!(
                        "session {k:?} evicted (at most {})",
                        self.limits.max_sessions
                    );
                    self.forget(k, "evicted");
                }
            }
            let session = self
                .policy
                .start(&id, instruction)
                .map_err(|e| ServeError::new(500, "policy_error", format!("{e:#}")))?;
            self.sessions.insert(
                id.clone(),
                Entry {
                    session,
                    used: Instant::now(),
                },
            );
        }
        let entry = self.sessions.get_mut(&id).expect("inserted above");
        entry.used = Instant::now();
        let t0 = Instant::now();
        let d = self
            .policy
            .step(
                &mut entry.session,
                views,
                req.stop_count,
                req.executed.unwrap_or(1).max(1),
            )
            .map_err(|e| ServeError::new(500, "policy_error", format!("{e:#}")))?;
        self.stats.steps += 1;
        Ok(StepReply {
            actions: d.actions,
            session: id,
            model_call: d.model_call,
            stop_count: d.stop_count,
            reasoning: d.reasoning,
            infer_ms: t0.elapsed().as_secs_f64() * 1e3,
            queue_ms: 0.0,
        })
    }

    fn run(mut self, rx: Receiver<Job>, waiting: Arc<AtomicUsize>) {
        loop {
            let job = match rx.recv_timeout(Duration::from_millis(500)) {
                Ok(j) => j,
                Err(RecvTimeoutError::Timeout) => {
                    self.sweep();
                    continue;
                }
                Err(RecvTimeoutError::Disconnected) => return,
            };
            match job {
                Job::Step {
                    req,
                    default_session,
                    enqueued,
                    reply,
                } => {
                    waiting.fetch_sub(1, Ordering::SeqCst);
                    let queue_ms = enqueued.elapsed().as_secs_f64() * 1e3;
                    let r = self.step(req, default_session).map(|mut r| {
                        r.queue_ms = queue_ms;
                        r
                    });
                    let _ = reply.send(r);
                }
                Job::Drop(id) => {
                    if self.sessions.remove(&id).is_some() {
                        self.forget(id, "closed");
                    }
                }
                Job::Stats(reply) => {
                    self.sweep();
                    let mut s = self.stats.clone();
                    s.sessions = self.sessions.len();
                    let _ = reply.send(s);
                }
            }
        }
    }
}

impl Engine {
    /// Starts the worker thread; `make` builds the policy on it. Returns once the policy is
    /// built (its error, if any, comes back here).
    pub fn start<P, F>(make: F, limits: Limits) -> Result<Engine>
    where
        P: Policy,
        F: FnOnce() -> Result<P> + Send + 'static,
    {
        let limits = Arc::new(limits);
        let (tx, rx) = sync_channel::<Job>(limits.max_in_flight.max(1) + CONTROL_SLOTS);
        let waiting = Arc::new(AtomicUsize::new(0));
        let w = waiting.clone();
        let (ready_tx, ready_rx) = std::sync::mpsc::channel::<Result<()>>();
        let l = limits.clone();
        std::thread::Builder::new()
            .name("fantasyvln-policy".into())
            .spawn(move || {
                let policy = match make() {
                    Ok(p) => {
                        let _ = ready_tx.send(Ok(()));
                        p
                    }
                    Err(e) => {
                        let _ = ready_tx.send(Err(e));
                        return;
                    }
                };
                let salt = std::time::SystemTime::now()
                    .duration_since(std::time::UNIX_EPOCH)
                    .map(|d| d.as_nanos() as u64)
                    .unwrap_or(0);
                Worker {
                    policy,
                    sessions: HashMap::new(),
                    gone: VecDeque::new(),
                    limits: l,
                    counter: 0,
                    salt,
                    stats: Stats::default(),
                }
                .run(rx, w)
            })?;
        ready_rx
            .recv()
            .map_err(|_| anyhow::anyhow!("the policy thread ended while loading"))??;
        Ok(Engine {
            tx,
            limits,
            waiting,
        })
    }

    /// The limits the engine was started with.
    pub fn limits(&self) -> &Limits {
        &self.limits
    }

    /// Runs one step; refused at once with `busy` when `max_in_flight` requests are queued.
    pub async fn step(
        &self,
        req: StepRequest,
        default_session: Option<String>,
    ) -> Result<StepReply, ServeError> {
        let (reply, rx) = tokio::sync::oneshot::channel();
        let job = Job::Step {
            req,
            default_session,
            enqueued: Instant::now(),
            reply,
        };
        let busy = || {
            ServeError::new(
                503,
                "busy",
                format!(
                    "{} requests are already waiting for the policy; retry later",
                    self.limits.max_in_flight
                ),
            )
        };
        if self.waiting.fetch_add(1, Ordering::SeqCst) >= self.limits.max_in_flight.max(1) {
            self.waiting.fetch_sub(1, Ordering::SeqCst);
            return Err(busy());
        }
        match self.tx.try_send(job) {
            Ok(()) => {}
            Err(TrySendError::Full(_)) => {
                self.waiting.fetch_sub(1, Ordering::SeqCst);
                return Err(busy());
            }
            Err(TrySendError::Disconnected(_)) => {
                self.waiting.fetch_sub(1, Ordering::SeqCst);
                return Err(ServeError::new(
                    503,
                    "shutting_down",
                    "the policy has stopped",
                ));
            }
        }
        rx.await.unwrap_or_else(|_| {
            Err(ServeError::new(
                500,
                "policy_error",
                "the policy thread ended",
            ))
        })
    }

    /// Drops a session (its WebSocket closed). Best effort.
    pub fn drop_session(&self, id: String) {
        let tx = self.tx.clone();
        // The queue may be full; hand the drop to a thread that may block briefly.
        std::thread::spawn(move || {
            let _ = tx.send(Job::Drop(id));
        });
    }

    /// The worker's counters.
    pub async fn stats(&self) -> Option<Stats> {
        let (reply, rx) = tokio::sync::oneshot::channel();
        let tx = self.tx.clone();
        tokio::task::spawn_blocking(move || tx.send(Job::Stats(reply)).is_ok())
            .await
            .ok()?
            .then_some(())?;
        rx.await.ok()
    }
}
