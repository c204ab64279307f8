//! A checkpoint directory holds everything to reload it: the tokenizer and the tiny base
//! architecture are saved beside the adapter, so a reload needs no in-process tokenizer
//! training and gives the same ids and logits even when that training is gone (a `tokenizers`
//! upgrade that broke a tie differently would otherwise shift every saved run's ids).
//!
//! Its own test binary: the switch that forbids the training is process-wide.

use anyhow::Result;
use candle_core::{Device, Tensor};
use rand::SeedableRng;
use rand_distr::Distribution;
use umcot::navmodel::{ModelSpec, NavModel, BASE_CONFIG_FILE, SPEC_FILE, TOKENIZER_FILE};
use umcot::{build_user_prompt, Mode, PromptInput};

/// Token ids of a prompt about `frames` and the logits of the token after it.
fn ids_and_logits(nav: &mut NavModel, frames: &[&image::RgbImage]) -> Result<(Vec<u32>, Vec<f32>)> {
    let prompt = build_user_prompt(
        Mode::NonCot,
        &PromptInput {
            instruction: "Find the towel in the bathroom, then the bed in the bedroom.",
            history_count: 0,
            stop_count: 1,
            window_size: 5,
        },
    );
    let (embeds, grids) = nav.embed_frames(frames)?;
    let enc = nav.encode(&prompt, &grids, None)?;
    let rows = [enc.input_ids.len() - 1];
    let logits = nav
        .logits_at(&enc.input_ids, &grids, &embeds, &rows)?
        .flatten_all()?
        .to_vec1()?;
    Ok((enc.input_ids, logits))
}

#[test]
fn a_checkpoint_reloads_without_the_in_process_tokenizer() -> Result<()> {
    let dev = Device::Cpu;
    let spec = ModelSpec {
        image_side: 56,
        ..ModelSpec::tiny(3)
    };
    let mut nav = NavModel::new(&spec, &dev)?;
    // Trained-looking adapters (fresh LoRA B factors are zero): seeded noise on every
    // trainable parameter, so the reload must restore them too.
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
    let normal = rand_distr::Normal::new(0.0f32, 0.05)?;
    for (_, var) in nav.trainable() {
        let t = var.as_tensor();
        let noise: Vec<f32> = (0..t.elem_count())
            .map(|_| normal.sample(&mut rng))
            .collect();
        var.set(&(t + Tensor::from_vec(noise, t.shape(), &dev)?)?)?;
    }
    let tmp = tempfile::tempdir()?;
    let dir = tmp.path().join("model");
    nav.save(&dir)?;
    for f in [SPEC_FILE, TOKENIZER_FILE, BASE_CONFIG_FILE] {
        assert!(dir.join(f).is_file(), "the checkpoint lacks {f}");
    }
    let views: Vec<image::RgbImage> = (0..3u8)
        .map(|k| {
            image::RgbImage::from_fn(56, 56, |x, y| {
                image::Rgb([x as u8 * 4, y as u8 * 4, 60 * k])
            })
        })
        .collect();
    let frames: Vec<&image::RgbImage> = views.iter().collect();
    let (ids, logits) = ids_and_logits(&mut nav, &frames)?;

    umcot::tiny_tokenizer::forbid_training();
    // The switch bites: nothing that needs the in-process tokenizer works any more.
    assert!(umcot::navmodel::tiny_tokenizer().is_err());
    assert!(NavModel::new(&spec, &dev).is_err());

    let mut back = NavModel::load(&dir, &dev)?;
    assert_eq!(back.tokens, nav.tokens);
    let (ids_back, logits_back) = ids_and_logits(&mut back, &frames)?;
    assert_eq!(ids_back, ids);
    assert_eq!(logits_back.len(), logits.len());
    let diff = logits
        .iter()
        .zip(&logits_back)
        .map(|(a, b)| (a - b).abs())
        .fold(0f32, f32::max);
    assert!(diff == 0.0, "reloaded logits differ by {diff}");
    Ok(())
}
