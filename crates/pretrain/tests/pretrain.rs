//! Domain pretraining of the tiny base: resumable like training, learns on held-out houses, and
//! its adapter merges into a fresh policy that computes what the pretrained model computes.

use anyhow::Result;
use candle_core::Device;
use pretrain::{pretrain, Config, HouseViews};
use umcot::navmodel::{ModelSpec, NavModel};
use umcot::pretrain::{score_heldout, PretrainConfig, VIEWS_LINE};
use umcot::prompt::{build_user_prompt, Mode, PromptInput, WINDOW_SIZE};
use umcot::train::RunOptions;

/// A run small enough for a test: 56-pixel views, a few houses.
fn tiny(steps: usize) -> Config {
    let base = Config::default();
    Config {
        method: PretrainConfig {
            model: ModelSpec {
                image_side: 56,
                ..base.method.model
            },
            steps,
            batch_size: 6,
            checkpoint_every: 2,
            ..base.method
        },
        houses: HouseViews {
            houses: 3,
            heldout_houses: 2,
            poses_per_house: 6,
            view_size: 56,
            ..base.houses
        },
    }
}

fn losses(out: &std::path::Path) -> Result<Vec<f64>> {
    std::fs::read_to_string(out.join("metrics.jsonl"))?
        .lines()
        .map(|l| {
            Ok(serde_json::from_str::<serde_json::Value>(l)?["loss"]
                .as_f64()
                .unwrap())
        })
        .collect()
}

#[test]
fn pretraining_resumes_to_the_same_losses_and_refuses_other_settings() -> Result<()> {
    let tmp = tempfile::tempdir()?;
    let cfg = tiny(5);
    let full = pretrain(&cfg, &tmp.path().join("a"), RunOptions::default())?;
    assert_eq!(full.steps, 5);
    let b = tmp.path().join("b");
    let part = pretrain(
        &cfg,
        &b,
        RunOptions {
            stop_after: Some(3),
            ..Default::default()
        },
    )?;
    assert_eq!(part.steps, 3);
    assert!(!b.join("base").exists(), "an unfinished run wrote its base");
    let rest = pretrain(
        &cfg,
        &b,
        RunOptions {
            resume: true,
            ..Default::default()
        },
    )?;
    assert_eq!(rest.steps, 5);
    let (la, lb) = (losses(&tmp.path().join("a"))?, losses(&b)?);
    assert_eq!(la.len(), 5);
    assert_eq!(lb.len(), 5);
    for (x, y) in la.iter().zip(&lb) {
        assert!((x - y).abs() <= 1e-6 * x.abs().max(1.0), "{la:?} vs {lb:?}");
    }
    // Other settings in the same directory, or no --resume, are refused.
    let mut other = cfg.clone();
    other.method.lr = 1e-3;
    let e = pretrain(
        &other,
        &b,
        RunOptions {
            resume: true,
            ..Default::default()
        },
    )
    .unwrap_err();
    assert!(format!("{e:#}").contains("other settings"), "{e:#}");
    assert!(pretrain(&cfg, &b, RunOptions::default()).is_err());
    Ok(())
}

/// A fresh policy on the pretrained base (adapter merged, fresh zero-delta LoRA) gives the
/// pretrained model's logits on the base vocabulary, and the run's held-out loss beats the
/// untrained model's.
#[test]
fn the_pretrained_base_merges_into_a_fresh_policy() -> Result<()> {
    let tmp = tempfile::tempdir()?;
    let mut cfg = tiny(30);
    cfg.method.lr = 3e-3;
    let out = tmp.path().join("run");
    let report = pretrain(&cfg, &out, RunOptions::default())?;
    let dev = Device::Cpu;
    let untrained = score_heldout(
        &mut NavModel::new(&cfg.method.model, &dev)?,
        &cfg.method,
        &cfg.source(),
        &dev,
    )?;
    let trained = report
        .heldout
        .clone()
        .expect("held-out houses were asked for");
    assert!(
        trained.loss < untrained.loss - 0.5 && trained.token_acc > untrained.token_acc,
        "held-out {trained:?} vs untrained {untrained:?}"
    );

    let mut pretrained = NavModel::load(&report.base_dir, &dev)?;
    let spec = ModelSpec {
        image_side: 56,
        seed: 9,
        base_adapter: Some(report.base_dir.clone()),
        ..ModelSpec::tiny(9)
    };
    let mut policy = NavModel::new(&spec, &dev)?;
    let views: Vec<image::RgbImage> = (0..3u8)
        .map(|k| {
            image::RgbImage::from_fn(56, 56, |x, y| {
                image::Rgb([x as u8 * 4, y as u8 * 4, 60 * k])
            })
        })
        .collect();
    let frames: Vec<&image::RgbImage> = views.iter().collect();
    let a = next_token_logits(&mut pretrained, &frames)?;
    let b = next_token_logits(&mut policy, &frames)?;
    let diff = max_abs_diff(&a, &b);
    assert!(diff < 1e-4, "merged base differs by {diff}");
    // On the navigation prompt too, over the whole vocabulary: the policy reads the gating pair
    // and `<|NAV|>` and scores the action tokens with the base's own rows for them.
    let a = navigation_logits(&mut pretrained, &frames)?;
    let b = navigation_logits(&mut policy, &frames)?;
    let diff = max_abs_diff(&a, &b);
    assert!(
        diff < 1e-4,
        "the base's FantasyVLN-token rows were not kept: {diff}"
    );
    // And the merged base is not the random one.
    let random_spec = ModelSpec {
        base_adapter: None,
        ..spec.clone()
    };
    let r = next_token_logits(&mut NavModel::new(&random_spec, &dev)?, &frames)?;
    let moved = max_abs_diff(&r, &b);
    assert!(moved > 1e-3, "the base adapter changed nothing ({moved})");
    Ok(())
}

/// The base-vocabulary logits of the token after a "where is" question about `frames`.
fn next_token_logits(nav: &mut NavModel, frames: &[&image::RgbImage]) -> Result<Vec<f32>> {
    let prompt = format!("{VIEWS_LINE}\nWhere is the bed?");
    let (embeds, grids) = nav.embed_frames(frames)?;
    let enc = nav.encode(&prompt, &grids, None)?;
    let rows = [enc.input_ids.len() - 1];
    let logits = nav.logits_at(&enc.input_ids, &grids, &embeds, &rows)?;
    Ok(logits
        .narrow(1, 0, umcot::navmodel::TINY_VOCAB)?
        .flatten_all()?
        .to_vec1()?)
}

/// Every logit (the FantasyVLN tokens included) at every position that predicts an answer
/// token of a non-CoT navigation sample about `frames` (no history).
fn navigation_logits(nav: &mut NavModel, frames: &[&image::RgbImage]) -> Result<Vec<f32>> {
    let input = PromptInput {
        instruction: "Find the bed in the living room",
        history_count: 0,
        stop_count: 0,
        window_size: WINDOW_SIZE,
    };
    let prompt = build_user_prompt(Mode::NonCot, &input);
    let (embeds, grids) = nav.embed_frames(frames)?;
    let enc = nav.encode(
        &prompt,
        &grids,
        Some("<think></think><var></var><answer><|left|>"),
    )?;
    let rows: Vec<usize> = (0..enc.input_ids.len() - 1)
        .filter(|&t| enc.answer_mask[t + 1])
        .collect();
    let logits = nav.logits_at(&enc.input_ids, &grids, &embeds, &rows)?;
    Ok(logits.flatten_all()?.to_vec1()?)
}

fn max_abs_diff(a: &[f32], b: &[f32]) -> f32 {
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0f32, f32::max)
}
