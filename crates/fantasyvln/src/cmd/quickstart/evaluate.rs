//! One agent's evaluation on the test episodes (the `result` bucket, APS, the ISR interval),
//! the CoT updates of a run, and the metric table of the agents.

use std::path::Path;

use anyhow::Context;
use lhvln::eval::{evaluate, EvalOptions, EvalSummary};
use lhvln::metrics::{compute_buckets, IsrMode};
use lhvln::results::ResultsWriter;
use lhvln::{Agent, Env, Episode};
use serde_json::json;
use umcot::policy::{PolicyAgent, PolicyOptions};

/// The metric table of the agents (percentages, NE in metres, APS), one line per agent.
pub fn metric_table<S: AsRef<str>>(rows: &[(S, lhvln::BucketMetrics, f64)]) -> String {
    let mut out = format!(
        "{:<24} {:>6} {:>6} {:>6} {:>6} {:>6} {:>6} {:>6} {:>7} {:>9}\n",
        "agent", "SR", "ISR", "CSR", "CGT", "TAR", "OSR", "SPL", "NE(m)", "APS"
    );
    for (name, m, aps) in rows {
        out.push_str(&format!(
            "{:<24} {:>6.1} {:>6.1} {:>6.1} {:>6.1} {:>6.1} {:>6.1} {:>6.1} {:>7.2} {:>9.1}\n",
            name.as_ref(),
            100.0 * m.sr,
            100.0 * m.isr,
            100.0 * m.csr,
            100.0 * m.cgt,
            100.0 * m.tar,
            100.0 * m.osr,
            100.0 * m.spl,
            m.ne,
            aps
        ));
    }
    out
}

/// The trained policy an evaluation runs: its checkpoint and decoding settings.
pub struct Policy<'a> {
    /// The checkpoint (a run's `checkpoints/step-N` or its `model` directory).
    pub model_dir: &'a Path,
    /// Mode, temperature, seed.
    pub options: PolicyOptions,
}

/// One agent's evaluation: the `result` bucket, APS and the ISR interval.
pub struct AgentEval {
    /// The metrics of every long-horizon episode.
    pub metrics: lhvln::BucketMetrics,
    /// Actions per second of the agent's calls.
    pub aps: f64,
    /// 95% percentile-bootstrap interval of ISR over episodes (seeded).
    pub isr_ci: [f64; 2],
    /// Seeded draws per episode the metrics pool ([`RANDOM_DRAWS`] for `random`, else 1).
    pub draws: u64,
}

impl AgentEval {
    /// The metrics as JSON with `APS` and `ISR_ci` added.
    pub fn to_json(&self) -> anyhow::Result<serde_json::Value> {
        let mut v = serde_json::to_value(self.metrics)?;
        v["APS"] = json!(self.aps);
        v["ISR_ci"] = json!(self.isr_ci);
        v["draws"] = json!(self.draws);
        Ok(v)
    }
}

/// Iterations of a run's `metrics.jsonl` that trained a CoT branch.
pub fn cot_updates(metrics: &Path) -> anyhow::Result<usize> {
    Ok(umcot::train::plots::read_metrics(metrics)?
        .iter()
        .filter(|r| r.modes.keys().any(|k| k != "non_cot"))
        .count())
}

/// Seeded draws of the `random` agent on every episode (seeds `seed..seed + RANDOM_DRAWS`): its
/// ISR is the mean over them and its interval resamples episodes with their draws together. One
/// draw moves random's ISR by about a point either way (on the quickstart's seed-7 test split,
/// ten draws span 6.7-10.1), twice that for a bar set at twice random's.
pub const RANDOM_DRAWS: u64 = 8;

/// Evaluates one agent on `episodes` (`fantasyvln` is `policy`; `random` runs
/// [`RANDOM_DRAWS`] seeded draws into the one results file); returns the `result` bucket, the
/// APS and the ISR interval (bootstrap seeded by `seed`).
pub fn eval_agent(
    data: &Path,
    episodes: &[Episode],
    name: &str,
    policy: &Policy,
    seed: u64,
    out: &Path,
    progress: bool,
) -> anyhow::Result<AgentEval> {
    let make_env = |ep: &Episode| -> anyhow::Result<Box<dyn Env>> {
        Ok(Box::new(housesim::HouseEnv::for_scene(data, &ep.scene)?))
    };
    let draws = if name == "random" { RANDOM_DRAWS } else { 1 };
    // Staged: a run that fails leaves an earlier `out` as it was.
    let writer = std::sync::Mutex::new(ResultsWriter::create_staged(out)?);
    let bar = indicatif::ProgressBar::new(draws * episodes.len() as u64);
    if !progress {
        bar.set_draw_target(indicatif::ProgressDrawTarget::hidden());
    }
    let jobs = if name == "fantasyvln" {
        1
    } else {
        rayon::current_num_threads()
    };
    let mut total = EvalSummary::default();
    for draw in 0..draws {
        let make_agent = || -> anyhow::Result<Box<dyn Agent>> {
            if name == "fantasyvln" {
                Ok(Box::new(PolicyAgent::load(
                    policy.model_dir,
                    policy.options,
                )?))
            } else {
                lhvln::agents::make_agent(name, seed + draw)
            }
        };
        let summary = evaluate(
            episodes,
            &make_env,
            &make_agent,
            &EvalOptions::default(),
            jobs,
            Some(&bar),
            &|r| writer.lock().unwrap_or_else(|e| e.into_inner()).append(r),
        )?;
        total.absorb(summary);
    }
    bar.finish_and_clear();
    writer
        .into_inner()
        .unwrap_or_else(|e| e.into_inner())
        .commit()?;
    let buckets = compute_buckets(&total.records, IsrMode::Micro);
    let m = buckets
        .get("result")
        .cloned()
        .context("no LH episode in the test split")?;
    Ok(AgentEval {
        metrics: m,
        aps: total.aps(),
        isr_ci: lhvln::interval::isr_interval(&total.records, IsrMode::Micro, seed),
        draws,
    })
}
