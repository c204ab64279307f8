//! One run of the ablation, resumable: its V-CoT sample store, its training (skipped once
//! `train_done.json` records its config) and its evaluations (skipped once summarised).

use std::path::Path;

use anyhow::Context;
use lhvln::Episode;
use serde_json::{json, Value};
use umcot::train::plots::read_metrics;
use umcot::train::{train, RunOptions, TrainConfig};
use umcot::vcot::VarScales;
use umcot::Mode;

use crate::cmd::quickstart::{eval_agent, DataPlan, Policy};

/// Prepares the train split with V-CoT scales 1..=k into `samples` unless a complete store is
/// there (the quickstart's preparation otherwise).
pub(super) fn ensure_var_samples(
    data: &Path,
    samples: &Path,
    plan: &DataPlan,
    k: usize,
    say: &dyn Fn(String),
) -> anyhow::Result<()> {
    crate::cmd::quickstart::ensure_samples(
        data,
        samples,
        plan,
        Some(VarScales((1..=k).collect())),
        true,
        say,
    )
}

/// Mean of the last `n` values (or of all when fewer).
fn tail_mean(xs: &[f64], n: usize) -> Option<f64> {
    let t = &xs[xs.len().saturating_sub(n)..];
    (!t.is_empty()).then(|| t.iter().sum::<f64>() / t.len() as f64)
}

/// Trains `cfg` unless its `train_done.json` records this config; `None` when `stop_after`
/// stopped it early.
pub(super) fn ensure_trained(
    cfg: &TrainConfig,
    stop_after: Option<usize>,
    what: &str,
    say: &dyn Fn(String),
) -> anyhow::Result<Option<Value>> {
    let marker = cfg.train.out.join("train_done.json");
    let config = serde_json::to_value(cfg)?;
    if let Ok(text) = std::fs::read_to_string(&marker) {
        let done: Value =
            serde_json::from_str(&text).with_context(|| format!("parsing {}", marker.display()))?;
        if done["config"] == config {
            return Ok(Some(done));
        }
        say(format!(
            "{} records another config: resuming the run (which checks it)",
            marker.display()
        ));
    }
    say(what.to_string());
    let report = train(
        cfg,
        RunOptions {
            resume: true,
            progress: true,
            stop_after,
            allow_config_change: false,
        },
    )?;
    if report.steps < cfg.train.steps {
        return Ok(None);
    }
    let model_dir = report.model_dir.clone().context("no checkpoint written")?;
    let recs = read_metrics(&report.metrics)?;
    let acc: Vec<f64> = recs
        .iter()
        .filter_map(|r| r.modes.get("non_cot").map(|s| s.action_acc))
        .collect();
    let kl: Vec<f64> = recs.iter().filter_map(|r| r.align_kl).collect();
    let secs: f64 = recs
        .iter()
        .map(|r| (cfg.train.batch_size * cfg.train.grad_accum) as f64 / r.samples_per_s)
        .sum();
    let done = json!({
        "config": config,
        "steps": report.steps,
        "initial_loss": report.initial_loss,
        "final_loss": report.final_loss,
        "model_dir": model_dir,
        "cot_updates": crate::cmd::quickstart::cot_updates(&report.metrics)?,
        "non_cot_action_acc_last10": tail_mean(&acc, 10),
        "align_kl_last10": tail_mean(&kl, 10),
        "train_seconds": secs,
    });
    Ok(Some(write_json(&marker, &done)?))
}

/// Where an evaluation writes: its results file and, once complete, its summary.
pub(super) struct EvalAt<'a> {
    pub(super) results: &'a Path,
    pub(super) summary: &'a Path,
}

/// Evaluates one agent unless `summary` holds its result; the summary (metrics with `ISR_ci`,
/// APS, per-episode subtask counts) is written atomically once the evaluation is complete.
pub(super) fn ensure_eval(
    data: &Path,
    episodes: &[Episode],
    agent: &str,
    policy: &Policy,
    seed: u64,
    at: EvalAt,
    starting: &dyn Fn(),
) -> anyhow::Result<Value> {
    let EvalAt { results, summary } = at;
    if let Ok(text) = std::fs::read_to_string(summary) {
        return serde_json::from_str(&text)
            .with_context(|| format!("parsing {}", summary.display()));
    }
    starting();
    let e = eval_agent(data, episodes, agent, policy, seed, results, true)?;
    let records = lhvln::results::read_results(results)?;
    let counts = lhvln::interval::subtask_counts(&records);
    let v = json!({
        "test": e.to_json()?,
        "APS": e.aps,
        "episodes": episodes.len(),
        "subtasks": counts,
    });
    write_json(summary, &v)
}

/// Writes `v` to `path` atomically and returns it as read back, so that a fresh result and one
/// reused by a later run are the same numbers (a JSON float may not parse back to its last bit).
fn write_json(path: &Path, v: &Value) -> anyhow::Result<Value> {
    let text = serde_json::to_string_pretty(v)?;
    durable::write_atomic(path, text.as_bytes())?;
    Ok(serde_json::from_str(&text)?)
}

/// The file stem of an evaluation: variant, seed, decoding, episodes.
pub(super) fn eval_stem(v: &str, seed: u64, decode: Mode, n: usize) -> String {
    format!("{v}_s{seed}_{}_{n}ep", decode.name())
}
