//! `fantasyvln eval`: run an agent online on an LH-VLN dataset, append one record per episode to
//! a results file (fsynced, resumable) and print the metrics with the agent's APS.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};

use anyhow::Context;
use indicatif::{ProgressBar, ProgressStyle};
use lhvln::agents::make_agent;
use lhvln::eval::{evaluate, EvalOptions, StartMode};
use lhvln::format::{Dataset, Split};
use lhvln::results::ResultsWriter;
use lhvln::{Agent, Env, Episode};

use super::metrics::{print_buckets, IsrArg};

/// Arguments of `fantasyvln eval`.
#[derive(clap::Args)]
pub struct Args {
    /// Dataset root (holds `task/`, `step_task/`, `episode_task/`).
    #[arg(long)]
    data: PathBuf,
    /// Scene split: train (< 700), val (700-799), test (>= 800) or all.
    #[arg(long, default_value = "test")]
    split: String,
    /// Agent: random, forward, oracle, replay, or fantasyvln (the trained policy; needs
    /// `--checkpoint`).
    #[arg(long)]
    agent: String,
    /// The policy checkpoint: a run's `checkpoints/step-N` (or its `model` directory), or the run, its `checkpoints` directory or `checkpoints/latest` for the newest.
    #[arg(long)]
    checkpoint: Option<PathBuf>,
    /// Reasoning mode of the policy: non_cot (default, the paper's inference), t_cot, v_cot or
    /// mm_cot (explicit reasoning, for comparison).
    #[arg(long, default_value = "non_cot")]
    mode: String,
    /// Do not reuse frame embeddings across steps (to measure the cache's effect).
    #[arg(long)]
    no_frame_cache: bool,
    /// Decoding temperature of the policy: 0 (default) takes the arg-max action, above 0 samples
    /// from the learnt distribution (seeded by `--seed`, the episode and the call).
    #[arg(long, default_value_t = 0.0, value_parser = super::flags::non_negative)]
    temperature: f64,
    /// Actions of each decided chunk the policy executes before it calls the model again, 1 to
    /// 5 (5, the paper: the whole chunk open loop; 1 re-plans after every action).
    #[arg(long, default_value_t = umcot::prompt::WINDOW_SIZE)]
    actions_per_call: usize,
    /// Added to the policy's `stop` logit in non-CoT decoding (0: plain arg-max, the paper);
    /// for policies that stop too rarely. Choose it on the val split.
    #[arg(long, default_value_t = 0.0, allow_hyphen_values = true)]
    stop_bias: f32,
    /// Seed of the random agent and of `--random-start`.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Results file (one JSON record per episode, appended and fsynced per episode).
    #[arg(long)]
    out: PathBuf,
    /// Print the metrics as JSON (the object of `metrics --json`) instead of a table.
    #[arg(long)]
    json: bool,
    /// Environment: `sim`, the embedded house simulator rebuilt from the scene id, or
    /// `http://HOST:PORT`, a simulator serving fvln-env v1 (`fantasyvln sim serve`, the Habitat
    /// server in `tools/habitat_env`); episodes still come from `--data`.
    #[arg(long, default_value = "sim")]
    env: String,
    /// Start from the official random navigable pose (seeded) instead of the expert start.
    #[arg(long)]
    random_start: bool,
    /// Also evaluate the step-by-step tasks (bucket `step`).
    #[arg(long)]
    step_tasks: bool,
    /// Skip episodes already in `--out` and append to it.
    #[arg(long)]
    resume: bool,
    /// Global action budget per episode (stops included).
    #[arg(long, default_value_t = 500)]
    max_steps: usize,
    /// Evaluate at most this many episodes (in dataset order).
    #[arg(long)]
    limit: Option<usize>,
    /// Parallel episodes, one agent per worker thread (default: the number of CPU threads).
    #[arg(long)]
    jobs: Option<usize>,
    /// ISR averaging of the printed metrics.
    #[arg(long, value_enum, default_value_t = IsrArg::Micro)]
    isr: IsrArg,
    /// Where the policy runs: cpu, cuda or cuda:N (a `--features cuda` build; one model copy per
    /// `--jobs` worker, so `--jobs 1` on one GPU).
    #[arg(long, default_value = "cpu")]
    device: qwen25vl::device::DeviceSpec,
}

/// Agent names `eval --agent` accepts (checked before any episode runs).
const AGENTS: [&str; 5] = ["random", "forward", "oracle", "replay", "fantasyvln"];

/// What `build_agent` needs from the command line.
#[derive(Debug, Clone)]
struct AgentSpec {
    /// `--agent`.
    name: String,
    /// `--checkpoint` (the policy).
    checkpoint: Option<PathBuf>,
    /// `--mode` (the policy).
    mode: String,
    /// Not `--no-frame-cache` (the policy).
    cache_frames: bool,
    /// `--temperature` (the policy).
    temperature: f64,
    /// `--actions-per-call` (the policy).
    actions_per_call: usize,
    /// `--stop-bias` (the policy).
    stop_bias: f32,
    /// `--seed`.
    seed: u64,
    /// `--device`, opened once (the policy).
    device: candle_core::Device,
}

/// Builds the agent of `spec`: the one place where `eval` constructs agents. It is called once
/// per worker thread (`--jobs`), on that thread, and the agent is reused across that worker's
/// episodes (`Agent::reset` before each), so an agent need not be `Send`; `--jobs 1` builds
/// exactly one. New agents (e.g. a model policy with its checkpoint and mode) go here and into
/// [`AGENTS`].
fn build_agent(spec: &AgentSpec) -> anyhow::Result<Box<dyn Agent>> {
    match spec.name.as_str() {
        "random" | "forward" | "oracle" | "replay" => make_agent(&spec.name, spec.seed),
        "fantasyvln" => {
            let dir = spec
                .checkpoint
                .as_ref()
                .context("--agent fantasyvln needs --checkpoint")?;
            let opts = umcot::policy::PolicyOptions {
                mode: umcot::Mode::from_name(&spec.mode)?,
                cache_frames: spec.cache_frames,
                temperature: spec.temperature,
                seed: spec.seed,
                actions_per_call: spec.actions_per_call,
                stop_bias: spec.stop_bias,
                ..Default::default()
            };
            Ok(Box::new(umcot::policy::PolicyAgent::load_on(
                dir,
                opts,
                &spec.device,
            )?))
        }
        other => anyhow::bail!(
            "unknown agent {other:?} (expected one of {})",
            AGENTS.join(", ")
        ),
    }
}

/// Builds the environment for an episode. `sim` rebuilds the embedded house of the episode's
/// scene once per scene and shares its world between episodes; `http://HOST:PORT` drives a
/// remote simulator over fvln-env v1 (`fantasyvln sim serve`, `tools/habitat_env`).
pub(crate) struct EnvMaker {
    remote: Option<lhvln::remote::Client>,
    root: PathBuf,
    worlds: Mutex<HashMap<String, Arc<housesim::World>>>,
    size: Mutex<Option<u32>>,
}

impl EnvMaker {
    pub(crate) fn new(kind: &str, root: &Path) -> anyhow::Result<EnvMaker> {
        let remote = if kind.starts_with("http://") {
            let client = lhvln::remote::Client::new(kind)?;
            let h = client
                .hello()
                .with_context(|| format!("--env {kind}: no fvln-env v1 server answers there"))?;
            eprintln!(
                "eval: remote env {kind}: {} ({}), views {}x{}",
                h.server, h.simulator, h.sensors.size, h.sensors.size
            );
            Some(client)
        } else {
            anyhow::ensure!(
                kind == "sim",
                "unknown env {kind:?} (expected sim or http://HOST:PORT)"
            );
            None
        };
        Ok(EnvMaker {
            remote,
            root: root.to_path_buf(),
            worlds: Mutex::new(HashMap::new()),
            size: Mutex::new(None),
        })
    }

    fn make(&self, ep: &Episode) -> anyhow::Result<Box<dyn Env>> {
        if let Some(c) = &self.remote {
            return Ok(Box::new(c.env(ep)));
        }
        Ok(Box::new(self.house(ep)?))
    }

    /// The embedded house of the episode's scene.
    pub(crate) fn house(&self, ep: &Episode) -> anyhow::Result<housesim::HouseEnv> {
        let cached = self
            .worlds
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .get(&ep.scene)
            .cloned();
        let size = *self.size.lock().unwrap_or_else(|e| e.into_inner());
        if let (Some(world), Some(size)) = (cached, size) {
            return Ok(housesim::HouseEnv::new(world, size));
        }
        let env = housesim::HouseEnv::for_scene(&self.root, &ep.scene)?;
        let size = housesim::SimParams::read(&self.root)?.size;
        *self.size.lock().unwrap_or_else(|e| e.into_inner()) = Some(size);
        self.worlds
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .insert(ep.scene.clone(), env.world().clone());
        Ok(env)
    }
}

/// Runs `fantasyvln eval`.
pub fn run(args: Args) -> anyhow::Result<i32> {
    // First, so that a missing GPU is the one-line error before any dataset is read.
    let device = args.device.open()?;
    let split: Split = args.split.parse()?;
    anyhow::ensure!(
        AGENTS.contains(&args.agent.as_str()),
        "unknown agent {:?} (expected one of {})",
        args.agent,
        AGENTS.join(", ")
    );
    umcot::policy::PolicyOptions {
        temperature: args.temperature,
        actions_per_call: args.actions_per_call,
        stop_bias: args.stop_bias,
        ..Default::default()
    }
    .validate()
    .context("--temperature / --actions-per-call / --stop-bias")?;
    anyhow::ensure!(
        (1..=lhvln::metrics::MAX_COUNT as usize).contains(&args.max_steps),
        "--max-steps = {} is out of range (1..={})",
        args.max_steps,
        lhvln::metrics::MAX_COUNT
    );
    if let Some(j) = args.jobs {
        anyhow::ensure!(
            (1..=256).contains(&j),
            "--jobs = {j} is out of range (1..=256)"
        );
    }
    let _lock = durable::OutputLock::file(&args.out, "eval")?;
    let dataset = Dataset::open(&args.data)?;
    let mut episodes = dataset
        .episodes(split, args.step_tasks)
        .with_context(|| format!("reading dataset {}", args.data.display()))?;
    if let Some(n) = args.limit {
        episodes.truncate(n);
    }
    let (mut writer, done) = if args.resume {
        ResultsWriter::resume(&args.out)?
    } else {
        // A fresh run publishes its file only once it has finished: an earlier file at --out
        // survives a run that fails.
        (ResultsWriter::create_staged(&args.out)?, Default::default())
    };
    let todo: Vec<Episode> = episodes
        .iter()
        .filter(|e| !done.contains(&e.id))
        .cloned()
        .collect();
    eprintln!(
        "eval: {} episodes ({} already in {}), agent {}, split {}",
        todo.len(),
        episodes.len() - todo.len(),
        args.out.display(),
        args.agent,
        args.split
    );

    let maker = EnvMaker::new(&args.env, &args.data)?;
    let make_env = |ep: &Episode| maker.make(ep);
    let spec = AgentSpec {
        name: args.agent.clone(),
        seed: args.seed,
        checkpoint: args.checkpoint.clone(),
        mode: args.mode.clone(),
        cache_frames: !args.no_frame_cache,
        temperature: args.temperature,
        actions_per_call: args.actions_per_call,
        stop_bias: args.stop_bias,
        device,
    };
    let make_agent_fn = || build_agent(&spec);
    let opts = EvalOptions {
        max_steps: args.max_steps,
        start: if args.random_start {
            StartMode::Random { seed: args.seed }
        } else {
            StartMode::Expert
        },
        ..EvalOptions::default()
    };
    let bar = ProgressBar::new(todo.len() as u64);
    bar.set_style(
        ProgressStyle::with_template(
            "{bar:40} {pos}/{len} episodes [{elapsed_precise} < {eta_precise}]",
        )
        .context("progress template")?,
    );
    let writer_cell = Mutex::new(&mut writer);
    let on_record = |r: &lhvln::EpisodeRecord| {
        writer_cell
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .append(r)
    };
    let jobs = args.jobs.unwrap_or_else(rayon::current_num_threads).max(1);
    let summary = evaluate(
        &todo,
        &make_env,
        &make_agent_fn,
        &opts,
        jobs,
        Some(&bar),
        &on_record,
    )?;
    bar.finish_and_clear();
    writer.commit()?;

    let all = lhvln::results::read_results(&args.out)?;
    print_buckets(&all, args.json, args.isr.into(), None)?;
    let line = format!(
        "APS {:.1} ({} actions in {:.3} s of agent time, {} episodes this run); wall {:.1} s; results in {}",
        summary.aps(),
        summary.actions,
        summary.agent_seconds,
        summary.records.len(),
        summary.wall_seconds,
        args.out.display()
    );
    // `--json` keeps stdout to the metrics object alone.
    if args.json {
        eprintln!("eval: {line}");
    } else {
        println!("{line}");
    }
    Ok(0)
}
