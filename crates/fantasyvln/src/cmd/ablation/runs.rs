//! One run of the ablation, resumable: its V-CoT sample store, its training (skipped once
//! `train_done.json` records its config) and its evaluations (skipped once summarised).

use std::path::Path;

use anyhow::Context;
use lhvln::Episode;
use serde_json::{json, Value};
use umcot::train::plots::read_metrics;
use umcot::train::{RunOptions, TrainConfig};
use umcot::vcot::VarScales;
use umcot::Mode;

use umcot::policy::PolicyOptions;
use umcot::prompt::WINDOW_SIZE;

use crate::cmd::quickstart::{eval_agent, DataPlan, Policy, RanksArgs, RANDOM_DRAWS};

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

/// Trains `cfg` on `ranks` unless its `train_done.json` records this config; `None` when `stop_after`
/// stopped it early.
pub(super) fn ensure_trained(
    cfg: &TrainConfig,
    ranks: &RanksArgs,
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
    let report = ranks
        .train(
            cfg,
            RunOptions {
                resume: true,
                progress: true,
                stop_after,
                allow_config_change: false,
            },
        )
        .map_err(|e| match recorded_batch(&cfg.train.out) {
            // An ablation begun before `--ranks` trained each iteration's samples in one
            // process: say how to continue it rather than only that the batch differs.
            Some(b) if ranks.ranks > 1 && b == cfg.train.batch_size * ranks.ranks => {
                e.context(format!(
                    "{} was trained in one process of {b} samples an iteration; continue this \
                     ablation with --ranks 1 (or start it afresh in another --out)",
                    cfg.train.out.display()
                ))
            }
            _ => e,
        })?;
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
        .map(|r| {
            (cfg.train.batch_size * cfg.train.grad_accum * ranks.ranks) as f64 / r.samples_per_s
        })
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

/// The per-rank batch a run directory's `run.json` records, if it has one.
fn recorded_batch(run_dir: &Path) -> Option<usize> {
    let text = std::fs::read_to_string(run_dir.join(umcot::train::rundir::RUN_FILE)).ok()?;
    let v: Value = serde_json::from_str(&text).ok()?;
    v["config"]["train"]["batch_size"]
        .as_u64()
        .map(|b| b as usize)
}

/// Where an evaluation writes: its results file and, once complete, its summary.
pub(super) struct EvalAt<'a> {
    pub(super) results: &'a Path,
    pub(super) summary: &'a Path,
}

/// Evaluates one agent unless `summary` holds its result with the draws the agent now gets
/// (a summary without `draws` had one); the summary (metrics with `ISR_ci` and `draws`, APS,
/// per-episode subtask counts) is written atomically once the evaluation is complete.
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
    let draws = if agent == "random" { RANDOM_DRAWS } else { 1 };
    if let Ok(text) = std::fs::read_to_string(summary) {
        let v: Value = serde_json::from_str(&text)
            .with_context(|| format!("parsing {}", summary.display()))?;
        if v["test"]["draws"].as_u64().unwrap_or(1) == draws {
            return Ok(v);
        }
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

/// The file stem of an evaluation: variant, seed, decoding mode, episodes and
/// [`decoding_tag`].
pub(super) fn eval_stem(
    v: &str,
    seed: u64,
    options: &PolicyOptions,
    wise: f64,
    n: usize,
) -> String {
    format!(
        "{v}_s{seed}_{}_{n}ep{}",
        options.mode.name(),
        decoding_tag(options, wise)
    )
}

/// The policy's settings in an evaluation's file names (its WiSE-FT `wise` and its decoding),
/// each only where it differs from the paper's (the policy as trained, arg-max, no stop bias,
/// whole chunks, the default CoT budget): a resumed ablation never reuses an evaluation made
/// with other settings, and those made at the paper's keep their names.
pub(super) fn decoding_tag(o: &PolicyOptions, wise: f64) -> String {
    let paper = PolicyOptions::default();
    let mut tag = String::new();
    if wise != 1.0 {
        tag += &format!("_wise{wise}");
    }
    if o.temperature != paper.temperature {
        tag += &format!("_t{}", o.temperature);
    }
    if o.stop_bias != paper.stop_bias {
        tag += &format!("_sb{}", o.stop_bias);
    }
    if o.actions_per_call != WINDOW_SIZE {
        tag += &format!("_apc{}", o.actions_per_call);
    }
    if o.mode != Mode::NonCot && o.max_cot_tokens != paper.max_cot_tokens {
        tag += &format!("_tok{}", o.max_cot_tokens);
    }
    tag
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The paper's decoding keeps the names evaluations always had; any other setting is in
    /// the name, so a resumed ablation with other flags evaluates afresh.
    #[test]
    fn every_decoding_setting_but_the_papers_is_in_the_file_names() {
        let paper = PolicyOptions::default();
        assert_eq!(
            eval_stem("paper", 2, &paper, 1.0, 128),
            "paper_s2_non_cot_128ep"
        );
        assert_eq!(
            eval_stem("paper", 2, &paper, 0.5, 128),
            "paper_s2_non_cot_128ep_wise0.5"
        );
        let tag = |o: PolicyOptions| decoding_tag(&o, 1.0);
        assert_eq!(
            tag(PolicyOptions {
                actions_per_call: 1,
                ..paper
            }),
            "_apc1"
        );
        assert_eq!(
            tag(PolicyOptions {
                stop_bias: 1.0,
                temperature: 0.5,
                ..paper
            }),
            "_t0.5_sb1"
        );
        // The CoT budget names only CoT decoding.
        let short = PolicyOptions {
            max_cot_tokens: 8,
            ..paper
        };
        assert_eq!(tag(short), "");
        assert_eq!(
            tag(PolicyOptions {
                mode: Mode::TCot,
                ..short
            }),
            "_tok8"
        );
    }
}
