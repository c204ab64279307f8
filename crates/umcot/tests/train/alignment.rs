//! The paper's alignment term: it keeps the CoT branches near the non-CoT targets (an
//! experiment, ignored by default), records its terms, lowers the loss, and its checkpoint
//! drives the policy agent.

use std::path::Path;

use anyhow::Result;
use umcot::train::{train, Alignment, RunOptions};

use crate::support::{config, losses, synthetic_store, synthetic_store_with, turn_left_views};

/// Mean `KL(P || Q)` over iterations `from..=to` (1-based) of a run.
fn mean_kl(metrics: &Path, from: usize, to: usize) -> Result<f64> {
    let kl: Vec<f64> = losses(metrics)?
        .iter()
        .filter(|x| (from..=to).contains(&x.0))
        .map(|x| x.3.expect("align_kl recorded"))
        .collect();
    anyhow::ensure!(
        kl.len() == to + 1 - from,
        "{} iterations recorded",
        kl.len()
    );
    Ok(kl.iter().sum::<f64>() / kl.len() as f64)
}

/// With `alignment = paper` the CoT branches' action distributions stay closer to the non-CoT
/// targets on the tiny model than without it. The store pairs samples with the same views and
/// prompt but mirrored actions (left vs right): the non-CoT branch cannot tell them apart, while
/// the CoT branches can read the action off their own reasoning (text and VAR tokens name it),
/// so trained on the ground truth (`none`) they drift from the non-CoT targets.
///
/// The per-iteration KL of this small, fast-moving run (lr 1e-2) swings by an order of
/// magnitude from one iteration to the next, and a difference of 1e-6 in one op changes the
/// trajectory after a few iterations. One seed and a short tail therefore decide nothing (an
/// earlier version of this test, 5 iterations of one seed, flipped when the softmax was fused).
/// The test compares means over iterations 11-40 and over four seeds (model and data order).
/// Measured on 2 threads: paper 0.0239 / 0.0177 / 0.0187 / 0.0069 (mean 0.0168) against none
/// 0.0232 / 0.0305 / 0.0207 / 0.0493 (mean 0.0309); seed 0 alone shows no difference. The
/// effect is real but small on this model; the exact property (the alignment term falls under
/// Algorithm 1) is pinned on a toy model in `umcot::train::algorithm`'s unit tests.
///
/// The 0.6 ratio was fitted after measuring (the measured ratio is 0.54, seed 0 goes the other
/// way), so this is an experiment, not a guard: run it with `--ignored` and read the KL lines.
#[test]
#[ignore = "experiment (8 training runs; a threshold fitted after measuring): run with --ignored"]
fn paper_alignment_keeps_the_cot_branches_near_the_non_cot_targets() -> Result<()> {
    let tmp = tempfile::tempdir()?;
    let store = tmp.path().join("samples");
    synthetic_store_with(&store, 4, true)?;
    let (mut paper, mut none) = (0.0, 0.0);
    let seeds = [0u64, 1, 2, 3];
    for seed in seeds {
        for (name, alignment) in [("paper", Alignment::Paper), ("none", Alignment::None)] {
            let out = tmp.path().join(format!("{name}-{seed}"));
            let mut cfg = config(&store, &out, 40, alignment);
            cfg.train.lr = 1e-2;
            cfg.train.batch_size = 4;
            cfg.train.checkpoint_every = 0;
            cfg.train.seed = seed;
            cfg.model.seed = seed;
            cfg.model.new_rows_noise = 1.0;
            let report = train(&cfg, RunOptions::default())?;
            let kl = mean_kl(&report.metrics, 11, 40)?;
            eprintln!("seed {seed} {name}: mean KL over iterations 11-40 {kl:.5}");
            match alignment {
                Alignment::Paper => paper += kl / seeds.len() as f64,
                _ => none += kl / seeds.len() as f64,
            }
        }
    }
    assert!(
        none > 0.015,
        "the unaligned CoT branches stayed near the non-CoT targets (mean KL {none})"
    );
    assert!(
        paper < 0.6 * none,
        "mean KL to the non-CoT targets: paper {paper} vs none {none}"
    );
    Ok(())
}

/// Paper alignment on the tiny model records the alignment terms, lowers the loss, and its
/// checkpoint drives the policy agent.
#[test]
fn paper_alignment_trains_and_its_checkpoint_drives_the_policy() -> Result<()> {
    let tmp = tempfile::tempdir()?;
    let store = tmp.path().join("samples");
    synthetic_store(&store, 4)?;
    let mut cfg = config(&store, &tmp.path().join("run"), 12, Alignment::Paper);
    cfg.train.batch_size = 4;
    cfg.train.lr = 1e-3;
    cfg.train.checkpoint_every = 0;
    cfg.model.new_rows_noise = 1.0;
    let report = train(&cfg, RunOptions::default())?;
    let l = losses(&report.metrics)?;
    assert_eq!(l.len(), 12);
    assert!(
        l.iter()
            .all(|x| x.2.is_some() && x.3.is_some_and(|kl| kl >= -1e-6)),
        "{l:?}"
    );
    assert!(
        report.final_loss < report.initial_loss,
        "{} -> {}",
        report.initial_loss,
        report.final_loss
    );

    // The curves were drawn at the final checkpoint.
    for name in ["loss.png", "action_accuracy.png", "alignment.png"] {
        let png = image::open(tmp.path().join("run/plots").join(name))?;
        assert_eq!((png.width(), png.height()), (800, 480), "{name}");
    }

    // The final checkpoint drives the policy agent, prompted as in training.
    let dir = report.model_dir.expect("final checkpoint");
    let mut agent = umcot::policy::PolicyAgent::load(&dir, Default::default())?;
    let episode = lhvln::Episode {
        id: "e".into(),
        kind: lhvln::EpisodeKind::Lh,
        robot: lhvln::Robot::Spot,
        scene: "00001-x".into(),
        instruction: "Go to the sofa in the living room, then the bed in the bedroom".into(),
        targets: vec![],
        gt_step: vec![],
        start: None,
        expert_actions: None,
        task_dir: None,
    };
    use lhvln::Agent;
    agent.reset(&episode)?;
    let views = std::sync::Arc::new(turn_left_views());
    let obs = lhvln::Observation {
        views,
        pose: lhvln::Pose {
            position: [0.0; 3],
            yaw_deg: 180,
        },
    };
    agent.act(&obs, 0, None)?;
    let notes = agent.episode_notes();
    assert_eq!(notes["model_calls"], 1, "{notes:?}");
    assert_eq!(notes["mode"], "non_cot");
    Ok(())
}
