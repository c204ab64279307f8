//! Data-parallel training over loopback TCP (two ranks as threads of this process,
//! `train_local`: the same rendezvous and all-reduce two processes use): two ranks equal one
//! process accumulating both micro-batches, and a run stopped at one world size resumes at
//! another.

use std::path::Path;

use anyhow::Result;
use umcot::train::dist::train_local;
use umcot::train::{train, Alignment, RunOptions};

use crate::support::{config, synthetic_store};

/// `(step, loss, grad_norms)` of every metrics line.
fn losses_and_norms(metrics: &Path) -> Result<Vec<(usize, f64, Vec<f64>)>> {
    let text = std::fs::read_to_string(metrics)?;
    text.lines()
        .map(|l| {
            let v: serde_json::Value = serde_json::from_str(l)?;
            let norms = v["grad_norms"]
                .as_array()
                .map(|a| a.iter().filter_map(|x| x.as_f64()).collect())
                .unwrap_or_default();
            Ok((
                v["step"].as_u64().unwrap() as usize,
                v["loss"].as_f64().unwrap(),
                norms,
            ))
        })
        .collect()
}

/// Data parallelism is gradient accumulation across processes: two ranks with one micro-batch
/// each take the same steps as one process accumulating both micro-batches (the full-batch
/// gradient of the trainer's loss, the mean of the micro-batch losses). Every iteration's loss
/// and every optimizer step's gradient norm agree to 1e-5 (relative), through Algorithm 1's two
/// steps; the samples are split between the ranks without overlap (rank `r` takes the `r`-th
/// block of the iteration), and only rank 0 writes. A run stopped at world size 2 resumes at
/// world size 1 (same global batch) and ends where the uninterrupted run ends.
#[test]
fn data_parallel_equals_accumulation_and_resumes_at_another_world_size() -> Result<()> {
    let tmp = tempfile::tempdir()?;
    let store = tmp.path().join("samples");
    synthetic_store(&store, 8)?;
    let with = |out: &str, accum: usize| {
        let mut c = config(&store, &tmp.path().join(out), 4, Alignment::Paper);
        c.train.batch_size = 1;
        c.train.grad_accum = accum;
        c.train.checkpoint_every = 1;
        c
    };
    let one = train(&with("one", 2), RunOptions::default())?;
    let two = train_local(&with("two", 1), 2, RunOptions::default())?;
    let (a, b) = (
        losses_and_norms(&one.metrics)?,
        losses_and_norms(&two.metrics)?,
    );
    assert_eq!(a.len(), 4);
    assert_eq!(a.len(), b.len(), "rank 0 logs each iteration once: {b:?}");
    let close = |x: f64, y: f64| (x - y).abs() <= 1e-5 * x.abs().max(1.0);
    for ((sa, la, na), (sb, lb, nb)) in a.iter().zip(&b) {
        assert_eq!(sa, sb);
        assert!(
            close(*la, *lb),
            "step {sa}: loss {la} (1 process) vs {lb} (2 ranks)"
        );
        assert_eq!(na.len(), nb.len());
        for (x, y) in na.iter().zip(nb) {
            assert!(close(*x, *y), "step {sa}: grad norm {x} vs {y}");
        }
    }
    assert_eq!(two.steps, 4);
    assert!(two.model_dir.is_some());

    // Two ranks for two iterations, then one process (grad_accum 2: the same global batch).
    let part = train_local(
        &with("mixed", 1),
        2,
        RunOptions {
            stop_after: Some(2),
            ..Default::default()
        },
    )?;
    assert_eq!(part.steps, 2);
    let done = train(
        &with("mixed", 2),
        RunOptions {
            resume: true,
            allow_config_change: true,
            ..Default::default()
        },
    )?;
    assert_eq!(done.steps, 4);
    let c = losses_and_norms(&done.metrics)?;
    assert_eq!(c.len(), 4);
    for ((s, la, _), (_, lc, _)) in a.iter().zip(&c) {
        assert!(
            close(*la, *lc),
            "step {s}: loss {la} vs {lc} after the resume"
        );
    }
    Ok(())
}

/// A rank that stops early takes the job down with it: here rank 0 cannot lock a run directory
/// another job holds, after the ranks have met, and the job returns that error (rank 1's link
/// closes with rank 0 instead of waiting for the timeout); nothing is written into the held
/// directory.
#[test]
fn in_process_ranks_stop_with_the_first_failure() -> Result<()> {
    let tmp = tempfile::tempdir()?;
    let store = tmp.path().join("samples");
    synthetic_store(&store, 8)?;
    let out = tmp.path().join("held");
    let mut cfg = config(&store, &out, 2, Alignment::Paper);
    cfg.train.batch_size = 1;
    std::fs::create_dir_all(&out)?;
    let _held = umcot::train::rundir::lock(&out, "another job")?;
    let err = train_local(&cfg, 2, RunOptions::default()).unwrap_err();
    let text = format!("{err:#}");
    assert!(text.contains("in-process rank 0 of 2"), "{text}");
    assert!(text.contains("is in use"), "the lock is the reason: {text}");
    assert!(!out.join("metrics.jsonl").exists());
    Ok(())
}
