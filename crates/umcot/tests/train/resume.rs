//! Resuming reproduces an uninterrupted run, also with `cot_every` skipping the CoT branches
//! and with `mirror` training on mirrored views (which the mirrored run's policy shows).

use std::path::Path;

use anyhow::Result;
use umcot::train::{train, Alignment, RunOptions};

use crate::support::{assert_same_losses, config, interrupt_and_resume, losses, synthetic_store};

#[test]
fn resume_reproduces_an_uninterrupted_run() -> Result<()> {
    let tmp = tempfile::tempdir()?;
    let store = tmp.path().join("samples");
    synthetic_store(&store, 8)?;

    let straight = config(&store, &tmp.path().join("a"), 5, Alignment::Paper);
    let full = train(&straight, RunOptions::default())?;
    assert_eq!(full.steps, 5);

    // Interrupted after 3 iterations: the checkpoint is at step 2, metrics hold step 3 too.
    let mut cut = straight.clone();
    cut.train.out = tmp.path().join("b");
    let again = interrupt_and_resume(&cut, 3)?;
    assert_eq!(again.steps, 5);

    assert_eq!(losses(&full.metrics)?.len(), 5);
    assert_same_losses(&full.metrics, &again.metrics)?;
    // Without --resume an existing run is refused rather than overwritten.
    assert!(train(&cut, RunOptions::default()).is_err());
    Ok(())
}

/// With `cot_every = 2` iterations 1, 3, 5 train every branch and 2, 4 the non-CoT step alone;
/// resuming across such an iteration still reproduces the uninterrupted run.
#[test]
fn cot_every_skips_the_cot_branches_between_and_resumes_exactly() -> Result<()> {
    let tmp = tempfile::tempdir()?;
    let store = tmp.path().join("samples");
    synthetic_store(&store, 8)?;
    let mut straight = config(&store, &tmp.path().join("a"), 5, Alignment::Paper);
    straight.train.cot_every = 2;
    let full = train(&straight, RunOptions::default())?;
    let text = std::fs::read_to_string(&full.metrics)?;
    for line in text.lines() {
        let v: serde_json::Value = serde_json::from_str(line)?;
        let step = v["step"].as_u64().unwrap();
        let modes: Vec<&String> = v["modes"].as_object().unwrap().keys().collect();
        let want: &[&str] = if step % 2 == 1 {
            &["mm_cot", "non_cot", "t_cot", "v_cot"]
        } else {
            &["non_cot"]
        };
        assert_eq!(modes, want, "iteration {step}");
    }
    let mut cut = straight.clone();
    cut.train.out = tmp.path().join("b");
    let again = interrupt_and_resume(&cut, 3)?;
    assert_same_losses(&full.metrics, &again.metrics)?;
    Ok(())
}

/// The first action the checkpoint at `dir` takes on each sample of `store` (0 stop, 1 left,
/// 2 forward, 3 right) beside the sample's own.
fn first_actions(dir: &Path, store: &Path) -> Result<Vec<(usize, usize)>> {
    let store = umcot::SampleStore::open(store)?;
    let mut nav = umcot::navmodel::NavModel::load(dir, &candle_core::Device::Cpu)?;
    store
        .samples()
        .iter()
        .map(|s| {
            let f = nav.first_action(&store, s, umcot::Mode::NonCot)?;
            Ok((f.truth, f.best))
        })
        .collect()
}

/// `train.mirror = 1` trains the non-CoT branch on the mirror images only: on the synthetic
/// store (uniform views, so a mirrored view looks the same) the policy learns the swapped turns.
/// With `train.mirror = 0.5` and `cot_every = 2` a resumed run reproduces the uninterrupted one.
#[test]
fn mirror_trains_the_swapped_turns_and_resumes_exactly() -> Result<()> {
    let tmp = tempfile::tempdir()?;
    let store = tmp.path().join("samples");
    synthetic_store(&store, 8)?;
    let mut cfg = config(&store, &tmp.path().join("m"), 100, Alignment::None);
    cfg.data.modes = vec!["non_cot".into()];
    cfg.train.batch_size = 4;
    cfg.train.checkpoint_every = 0;
    cfg.train.mirror = 1.0;
    let report = train(&cfg, RunOptions::default())?;
    let picks = first_actions(&report.model_dir.expect("checkpoint"), &store)?;
    let swapped = |a: usize| match a {
        1 => 3,
        3 => 1,
        a => a,
    };
    for &(truth, best) in &picks {
        assert_eq!(best, swapped(truth), "every (truth, argmax): {picks:?}");
    }

    let mut half = config(&store, &tmp.path().join("a"), 5, Alignment::Paper);
    half.train.cot_every = 2;
    half.train.mirror = 0.5;
    let full = train(&half, RunOptions::default())?;
    let mut cut = half.clone();
    cut.train.out = tmp.path().join("b");
    let again = interrupt_and_resume(&cut, 3)?;
    assert_same_losses(&full.metrics, &again.metrics)?;
    Ok(())
}
