//! The shared fixtures: a synthetic sample store whose front view tells the next action, the
//! tiny-model training config, reading the metrics file, and interrupting a run to resume it.

use std::path::Path;

use anyhow::Result;
use image::{Rgb, RgbImage};
use lhvln::Action;
use umcot::navmodel::ModelSpec;
use umcot::store::{ImageRef, Manifest, Sample, StoreWriter};
use umcot::train::{train, Alignment, DataConfig, RunOptions, TrainConfig, TrainSettings};

/// A colour-coded frame: the colour tells which action comes next, so the data is learnable.
pub fn frame(action: Action, shade: u8) -> RgbImage {
    let c = match action {
        Action::MoveForward => Rgb([40, 200, shade]),
        Action::TurnLeft => Rgb([200, 40, shade]),
        Action::TurnRight => Rgb([shade, 40, 200]),
        Action::Stop => Rgb([230, 230, shade]),
    };
    RgbImage::from_pixel(56, 56, c)
}

/// The three current views of a "turn left" observation.
pub fn turn_left_views() -> lhvln::Views {
    lhvln::Views {
        left: frame(Action::TurnLeft, 1),
        front: frame(Action::TurnLeft, 2),
        right: frame(Action::TurnLeft, 3),
    }
}

fn put(w: &mut StoreWriter, img: &RgbImage) -> Result<ImageRef> {
    w.put_image(img, "synthetic")
}

/// Writes a store of `n` samples whose actions are determined by the current front view.
pub fn synthetic_store(dir: &Path, n: usize) -> Result<()> {
    synthetic_store_with(dir, n, false)
}

/// As [`synthetic_store`]; with `mirrored`, samples come in pairs with the same views and prompt
/// and mirrored turns (left, left, forward vs right, right, forward), told apart only by their
/// reasoning.
pub fn synthetic_store_with(dir: &Path, n: usize, mirrored: bool) -> Result<()> {
    let manifest = Manifest::synthetic(56, 0);
    let mut w = StoreWriter::create_or_resume(dir, manifest)?;
    let kinds = [
        Action::MoveForward,
        Action::TurnLeft,
        Action::TurnRight,
        Action::Stop,
    ];
    let mut samples = Vec::new();
    for i in 0..n {
        let a = if mirrored {
            [Action::TurnLeft, Action::TurnRight][i % 2]
        } else {
            kinds[i % 4]
        };
        let look = if mirrored { Action::MoveForward } else { a };
        let actions = if a == Action::Stop {
            vec![Action::Stop]
        } else {
            vec![a, a, Action::MoveForward]
        };
        let pair = if mirrored { i / 2 } else { i };
        let history = (0..pair % 3)
            .map(|k| put(&mut w, &frame(Action::MoveForward, 10 * k as u8)))
            .collect::<Result<Vec<_>>>()?;
        let shade = if mirrored { 7 * pair as u8 } else { 0 };
        let current = vec![
            put(&mut w, &frame(look, 1 + shade))?,
            put(&mut w, &frame(look, 2 + shade))?,
            put(&mut w, &frame(look, 3 + shade))?,
        ];
        let future = actions
            .iter()
            .map(|&x| put(&mut w, &frame(x, 50)))
            .collect::<Result<Vec<_>>>()?;
        let vcot = actions
            .iter()
            .map(|&x| (0..16).map(|k| (x.id() * 16 + k) as u32).collect())
            .collect();
        samples.push(Sample {
            slice_id: format!("s{i}"),
            base_id: format!("s{i}"),
            split: "train".into(),
            task_dir: "task/batch_1/2/synthetic".into(),
            scene: "00001-x".into(),
            instruction: "Go to the sofa in the living room, then the bed in the bedroom".into(),
            offset: 0,
            aug: 0,
            history,
            current,
            future,
            actions: actions.clone(),
            stop_count: pair % 2,
            current_folder: "0_stop_for_start".into(),
            end_folder: "3_forward_for_sofa".into(),
            tcot: Some(format!(
                "Semantic Plan: reach the sofa. Action Planning: {} next.",
                actions[0].name()
            )),
            tcot_error: None,
            vcot: Some(vcot),
        });
    }
    w.append(&samples)?;
    w.finish()?;
    Ok(())
}

pub fn config(samples: &Path, out: &Path, steps: usize, alignment: Alignment) -> TrainConfig {
    TrainConfig {
        model: ModelSpec {
            image_side: 28,
            ..ModelSpec::tiny(3)
        },
        data: DataConfig {
            samples: samples.to_path_buf(),
            modes: vec![
                "non_cot".into(),
                "t_cot".into(),
                "v_cot".into(),
                "mm_cot".into(),
            ],
        },
        train: TrainSettings {
            out: out.to_path_buf(),
            steps,
            batch_size: 2,
            grad_accum: 1,
            lr: 3e-3,
            warmup_ratio: 0.0,
            alignment,
            checkpoint_every: 2,
            keep_checkpoints: 0,
            ..TrainSettings::default()
        },
    }
}

/// `(step, loss, align, align_kl)` of one metrics line.
pub type StepLine = (usize, f64, Option<f64>, Option<f64>);

/// Every line of a metrics file.
pub fn losses(metrics: &Path) -> Result<Vec<StepLine>> {
    let text = std::fs::read_to_string(metrics)?;
    text.lines()
        .map(|l| {
            let v: serde_json::Value = serde_json::from_str(l)?;
            Ok((
                v["step"].as_u64().unwrap() as usize,
                v["loss"].as_f64().unwrap(),
                v["align"].as_f64(),
                v["align_kl"].as_f64(),
            ))
        })
        .collect()
}

/// The two runs logged the same iterations with the same losses (to 1e-6 relative).
pub fn assert_same_losses(a: &Path, b: &Path) -> Result<()> {
    let (a, b) = (losses(a)?, losses(b)?);
    assert_eq!(a.len(), b.len(), "metrics after resume: {b:?}");
    for ((sa, la, ..), (sb, lb, ..)) in a.iter().zip(&b) {
        assert_eq!(sa, sb);
        assert!(
            (la - lb).abs() <= 1e-6 * la.abs().max(1.0),
            "step {sa}: {la} vs {lb}"
        );
    }
    Ok(())
}

/// Run options that stop after `n` iterations, as if the process were killed there.
pub fn stop_after(n: usize) -> RunOptions {
    RunOptions {
        stop_after: Some(n),
        ..Default::default()
    }
}

/// Trains `cfg` for `n` iterations as if killed there, then resumes it to the end.
pub fn interrupt_and_resume(cfg: &TrainConfig, n: usize) -> Result<umcot::train::TrainReport> {
    let part = train(cfg, stop_after(n))?;
    assert_eq!(part.steps, n);
    train(
        cfg,
        RunOptions {
            resume: true,
            ..Default::default()
        },
    )
}
