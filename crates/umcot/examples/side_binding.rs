//! Can the tiny policy learn on which side a named object is? A synthetic probe of the skill
//! the arena's first actions need, with nothing else to learn:
//! `cargo run --release -p umcot --example side_binding -- OUT_DIR [bind|side|colour|word|hue|mix] [STEPS] [IMAGE_SIDE]
//! [vision|novision] [TRAIN_SAMPLES] [SEED] [LR] [LORA_R]` (`vision`: LoRA on the vision tower too,
//! `model.lora_vision`; `TRAIN_SAMPLES` defaults to 2000; `SEED`, default 0, seeds the training
//! samples, the model and the trainer, the held-out samples stay the same; `LR`, the peak
//! learning rate, defaults to 2e-3; `LORA_R`, the adapters' rank, defaults to the tiny preset's
//! 32, with alpha twice the rank: 64 is full rank on the 64-wide language model).
//!
//! Each sample's three views are a grey, noisy room; one view holds a square of the named
//! object's colour, and in `bind` and `colour` the other two hold squares of other objects'
//! colours (`colour` always names the same object: a fixed colour to find among others; `word`
//! shows no squares and puts the side in the word: object i is on side i mod 3; `hue` shows one
//! square of a random object in a random view and puts the side in its colour, i mod 3). The
//! chunk turns towards the named object (left, left, forward ... / right, right, forward ... /
//! forward x5). `mix` trains on `word`, `colour` and `bind` samples in turn and holds out on
//! `bind`. `side` always names the same object, so only the view position matters;
//! `bind` must match the instruction's word to a colour first. Trains the non-CoT branch on the
//! training samples, then prints the first-action accuracy on 300 new ones (chance: 1/3).

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use image::{Rgb, RgbImage};
use lhvln::Action;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use umcot::navmodel::{ModelSpec, NavModel};
use umcot::store::{ImageRef, Manifest, Sample, StoreWriter};
use umcot::train::{train, Alignment, DataConfig, RunOptions, TrainConfig, TrainSettings};

const OBJECTS: [(&str, [u8; 3]); 6] = [
    ("bed", [200, 40, 40]),
    ("couch", [40, 60, 200]),
    ("plant", [40, 170, 50]),
    ("wardrobe", [120, 70, 20]),
    ("refrigerator", [235, 235, 235]),
    ("armchair", [220, 90, 200]),
];

fn view(rng: &mut ChaCha8Rng, object: Option<usize>) -> RgbImage {
    let mut img = RgbImage::from_fn(112, 112, |_, y| {
        let base = if y < 60 { 150 } else { 110 };
        let v = base + rng.random_range(0..20u8);
        Rgb([v, v - 10, v - 25])
    });
    if let Some(o) = object {
        let size = rng.random_range(14..40u32);
        let x0 = rng.random_range(0..112 - size);
        let y0 = rng.random_range(30..112 - size);
        for y in y0..y0 + size {
            for x in x0..x0 + size {
                img.put_pixel(x, y, Rgb(OBJECTS[o].1));
            }
        }
    }
    img
}

fn put(w: &mut StoreWriter, img: &RgbImage) -> Result<ImageRef> {
    w.put_image(img, "synthetic")
}

/// Which skill a probe store asks for.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Probe {
    /// Training samples cycle through `word`, `colour` and `bind` (a mixture of the two halves
    /// and their composition); held out on `bind`.
    Mix,
    /// Turn towards the one view with a square (always the same object).
    Side,
    /// Turn towards the view whose square has the colour of the named object.
    Bind,
    /// Turn towards the view with the one fixed object among other objects.
    Colour,
    /// Turn to the side the named object's index gives; no squares.
    Word,
    /// Turn to the side the one square's object index gives, wherever the square is.
    Hue,
}

fn write_store(dir: &Path, n: usize, seed: u64, probe: Probe) -> Result<()> {
    let manifest = Manifest::synthetic(112, seed);
    let mut w = StoreWriter::create_or_resume(dir, manifest)?;
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut samples = Vec::with_capacity(n);
    for i in 0..n {
        let probe = match probe {
            Probe::Mix => [Probe::Word, Probe::Colour, Probe::Bind][i % 3],
            other => other,
        };
        let named = matches!(probe, Probe::Bind | Probe::Word | Probe::Hue);
        let distractors = matches!(probe, Probe::Bind | Probe::Colour);
        let side = rng.random_range(0..3usize);
        let target = if named { rng.random_range(0..6) } else { 0 };
        // Where the named object's square is (`Hue`: anywhere) and where the chunk turns.
        let square = side;
        let side = if matches!(probe, Probe::Word | Probe::Hue) {
            target % 3
        } else {
            side
        };
        let mut others: Vec<usize> = (0..6).filter(|&o| o != target).collect();
        let mut current = Vec::with_capacity(3);
        for k in 0..3 {
            let object = if probe == Probe::Word {
                None
            } else if k == square {
                Some(target)
            } else if distractors {
                Some(others.remove(rng.random_range(0..others.len())))
            } else {
                None
            };
            current.push(put(&mut w, &view(&mut rng, object))?);
        }
        let turn = [Action::TurnLeft, Action::MoveForward, Action::TurnRight][side];
        let mut actions = vec![turn, turn];
        actions.resize(5, Action::MoveForward);
        samples.push(Sample {
            slice_id: format!("s{i}"),
            base_id: format!("s{i}"),
            split: "train".into(),
            task_dir: "task/batch_1/1/synthetic".into(),
            scene: "00001-x".into(),
            instruction: format!("Find the {} in the living room", OBJECTS[target].0),
            offset: 0,
            aug: 0,
            history: vec![],
            current,
            future: vec![],
            actions,
            stop_count: 0,
            current_folder: "0_stop_for_start".into(),
            end_folder: "5_forward".into(),
            tcot: None,
            tcot_error: None,
            vcot: None,
        });
    }
    w.append(&samples)?;
    w.finish()?;
    Ok(())
}

fn main() -> Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let out = PathBuf::from(args.get(1).context(
        "usage: OUT_DIR [bind|side|colour|word|hue|mix] [STEPS] [IMAGE_SIDE] [vision|novision] [TRAIN_SAMPLES] [SEED] [LR] [LORA_R]",
    )?);
    let probe = match args.get(2).map(String::as_str) {
        None | Some("bind") => Probe::Bind,
        Some("side") => Probe::Side,
        Some("colour") => Probe::Colour,
        Some("word") => Probe::Word,
        Some("hue") => Probe::Hue,
        Some("mix") => Probe::Mix,
        Some(other) => {
            anyhow::bail!("probe {other:?} is not one of bind, side, colour, word, hue, mix")
        }
    };
    let steps: usize = args.get(3).map(|s| s.parse()).transpose()?.unwrap_or(1000);
    let image_side: usize = args.get(4).map(|s| s.parse()).transpose()?.unwrap_or(56);
    let lora_vision = args.get(5).is_some_and(|s| s == "vision");
    let train_samples: usize = args.get(6).map(|s| s.parse()).transpose()?.unwrap_or(2000);
    // Seeds the training samples, the model's init and the trainer's order (0: the runs of
    // before this argument existed).
    let seed: u64 = args.get(7).map(|s| s.parse()).transpose()?.unwrap_or(0);
    let lr: f64 = args.get(8).map(|s| s.parse()).transpose()?.unwrap_or(2e-3);
    let tiny = ModelSpec::tiny(seed);
    let lora_r: usize = args
        .get(9)
        .map(|s| s.parse())
        .transpose()?
        .unwrap_or(tiny.lora_r);
    let (train_dir, test_dir) = (out.join("train_store"), out.join("test_store"));
    write_store(&train_dir, train_samples, 1 + 1000 * seed, probe)?;
    let held_out = if probe == Probe::Mix {
        Probe::Bind
    } else {
        probe
    };
    write_store(&test_dir, 300, 2, held_out)?;
    let cfg = TrainConfig {
        model: ModelSpec {
            image_side,
            lora_vision,
            lora_r,
            lora_alpha: 2.0 * lora_r as f64,
            ..tiny
        },
        data: DataConfig {
            samples: train_dir,
            modes: vec!["non_cot".into()],
        },
        train: TrainSettings {
            out: out.join("run"),
            steps,
            batch_size: 8,
            lr,
            alignment: Alignment::None,
            checkpoint_every: 0,
            seed,
            ..TrainSettings::default()
        },
    };
    let report = train(&cfg, RunOptions::default())?;
    let model = report.model_dir.context("no checkpoint")?;
    let store = umcot::SampleStore::open(&test_dir)?;
    let mut nav = NavModel::load(&model, &candle_core::Device::Cpu)?;
    let mut right = 0;
    for s in store.samples() {
        let frames = store.load_images(s)?;
        let refs: Vec<&RgbImage> = frames.iter().collect();
        let (truth, logits) = nav.first_action_logits(s, &refs, umcot::Mode::NonCot)?;
        let best = (0..4)
            .max_by(|&a, &b| logits[a].total_cmp(&logits[b]))
            .unwrap();
        right += usize::from(best == truth);
    }
    println!(
        "seed {seed}, lr {lr}, lora_r {lora_r}, {} steps on {train_samples} samples, image side {image_side}, lora_vision {lora_vision}, {}: held-out first-action accuracy {:.3} (chance 0.333), loss {:.3} -> {:.3}",
        steps,
        format!("{probe:?}").to_lowercase(),
        right as f64 / store.len() as f64,
        report.initial_loss,
        report.final_loss
    );
    Ok(())
}
