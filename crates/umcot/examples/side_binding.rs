//! Can the tiny policy learn on which side a named object is? A synthetic probe of the skill
//! the arena's first actions need, with nothing else to learn:
//! `cargo run --release -p umcot --example side_binding -- OUT_DIR [bind|side|colour|word|hue|mix|graded|graded-word] [STEPS] [IMAGE_SIDE]
//! [vision|novision] [TRAIN_SAMPLES] [SEED] [LR] [LORA_R] [BRANCHES]` (`vision`: LoRA on the vision tower too,
//! `model.lora_vision`; `TRAIN_SAMPLES` defaults to 2000; `SEED`, default 0, seeds the training
//! samples, the model and the trainer, the held-out samples stay the same; `LR`, the peak
//! learning rate, defaults to 2e-3; `LORA_R`, the adapters' rank, defaults to the tiny preset's
//! 32, with alpha twice the rank: 64 is full rank on the 64-wide language model; `BRANCHES`:
//! `non-cot`, the default, or the T-CoT branch too, whose text names each view's object and then
//! the target's view, under the `paper`, `none` or `mean` alignment: `tcot-paper`, ...).
//!
//! Each sample's three views are a grey, noisy room; one view holds a square of the named
//! object's colour, and in `bind` and `colour` the other two hold squares of other objects'
//! colours (`colour` always names the same object: a fixed colour to find among others; `word`
//! shows no squares and puts the side in the word: object i is on side i mod 3; `hue` shows one
//! square of a random object in a random view and puts the side in its colour, i mod 3). The
//! chunk turns towards the named object (left, left, forward ... / right, right, forward ... /
//! forward x5). `mix` trains on `word`, `colour` and `bind` samples in turn and holds out on
//! `bind`. `graded` is `bind` with 0, 1 or 2 distractors in turn (the other views empty), and
//! `graded-word` adds a `word` sample every fourth; both hold out on `bind` and also print the
//! accuracy by number of distractors on new and on training samples. `side` always names the
//! same object, so only the view position matters; `bind` must match the instruction's word to
//! a colour first. Trains the non-CoT branch on the training samples, then prints the
//! first-action accuracy on 300 new ones (chance: 1/3). Rerun on the same `OUT_DIR`, it reuses
//! the stores and the finished (or interrupted) run and evaluates again.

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

/// The T-CoT text of a sample: the goal, what each view shows, where the target is and the
/// turn (the four sections of the annotation prompt).
fn reasoning(target: &str, shown: &[Option<usize>], side: usize) -> String {
    const SIDES: [&str; 3] = ["left", "front", "right"];
    let views = SIDES
        .iter()
        .zip(shown)
        .map(|(s, o)| format!("{s} view: {}.", o.map_or("nothing", |o| OBJECTS[o].0)))
        .collect::<Vec<_>>()
        .join(" ");
    let turn = ["turn left", "move forward", "turn right"][side];
    format!(
        "Semantic Plan: find the {target}. Visual Description: {views} Action Planning: the {target} is in the {} view, so {turn}. Visual Imagination: the {target} ahead.",
        SIDES[side]
    )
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
    /// `bind` with 0, 1 or 2 distractor squares in turn (the other views empty); held out on
    /// `bind`. With no distractor the side follows from where a square is, so the read-out of
    /// an attended view has a first-order signal; with one, the word decides between two.
    Graded,
    /// `graded` with every fourth sample a `word` sample, which needs the instruction's word at
    /// the answer; held out on `bind`.
    GradedWord,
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
    if dir.join("samples.jsonl").exists() {
        return Ok(()); // written by an earlier run of the same arguments
    }
    let manifest = Manifest::synthetic(112, seed);
    let mut w = StoreWriter::create_or_resume(dir, manifest)?;
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut samples = Vec::with_capacity(n);
    for i in 0..n {
        let probe_i = match probe {
            Probe::Mix => [Probe::Word, Probe::Colour, Probe::Bind][i % 3],
            Probe::Graded => Probe::Bind,
            Probe::GradedWord if i % 4 == 3 => Probe::Word,
            Probe::GradedWord => Probe::Bind,
            other => other,
        };
        // How many distractor squares this sample may show (`Graded`: 0, 1, 2 in turn).
        let max_distractors = match probe {
            Probe::Graded => i % 3,
            Probe::GradedWord => i % 4,
            _ => 2,
        };
        let probe = probe_i;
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
        let mut shown: Vec<Option<usize>> = Vec::with_capacity(3);
        // Which of the other views show a distractor (all of them unless `Graded`).
        let mut with_distractor: Vec<usize> = (0..3).filter(|&k| k != square).collect();
        if max_distractors < 2 {
            with_distractor.remove(rng.random_range(0..2));
            with_distractor.truncate(max_distractors);
        }
        let mut current = Vec::with_capacity(3);
        for k in 0..3 {
            let object = if probe == Probe::Word {
                None
            } else if k == square {
                Some(target)
            } else if distractors && with_distractor.contains(&k) {
                Some(others.remove(rng.random_range(0..others.len())))
            } else {
                None
            };
            shown.push(object);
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
            tcot: Some(reasoning(OBJECTS[target].0, &shown, side)),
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
        "usage: OUT_DIR [bind|side|colour|word|hue|mix|graded|graded-word] [STEPS] [IMAGE_SIDE] [vision|novision] [TRAIN_SAMPLES] [SEED] [LR] [LORA_R] [BRANCHES]",
    )?);
    let probe = match args.get(2).map(String::as_str) {
        None | Some("bind") => Probe::Bind,
        Some("side") => Probe::Side,
        Some("colour") => Probe::Colour,
        Some("word") => Probe::Word,
        Some("hue") => Probe::Hue,
        Some("mix") => Probe::Mix,
        Some("graded") => Probe::Graded,
        Some("graded-word") => Probe::GradedWord,
        Some(other) => {
            anyhow::bail!("probe {other:?} is not one of bind, side, colour, word, hue, mix, graded, graded-word")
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
    // `non-cot` (the default), or the T-CoT branch too under an alignment: `tcot-paper`,
    // `tcot-none`, `tcot-mean`.
    let branches = args.get(10).map_or("non-cot", String::as_str);
    let (modes, alignment) = match branches {
        "non-cot" => (vec!["non_cot".to_string()], Alignment::None),
        "tcot-paper" => (vec!["non_cot".into(), "t_cot".into()], Alignment::Paper),
        "tcot-none" => (vec!["non_cot".into(), "t_cot".into()], Alignment::None),
        "tcot-mean" => (vec!["non_cot".into(), "t_cot".into()], Alignment::Mean),
        other => anyhow::bail!(
            "branches {other:?} is not one of non-cot, tcot-paper, tcot-none, tcot-mean"
        ),
    };
    let tiny = ModelSpec::tiny(seed);
    let lora_r: usize = args
        .get(9)
        .map(|s| s.parse())
        .transpose()?
        .unwrap_or(tiny.lora_r);
    let (train_dir, test_dir) = (out.join("train_store"), out.join("test_store"));
    write_store(&train_dir, train_samples, 1 + 1000 * seed, probe)?;
    let held_out = if matches!(probe, Probe::Mix | Probe::Graded | Probe::GradedWord) {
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
            samples: train_dir.clone(),
            modes,
        },
        train: TrainSettings {
            out: out.join("run"),
            steps,
            batch_size: 8,
            lr,
            alignment,
            checkpoint_every: 0,
            seed,
            ..TrainSettings::default()
        },
    };
    // A finished (or interrupted) run directory is continued: rerunning evaluates again.
    let resume = cfg.train.out.join("run.json").exists();
    let report = train(
        &cfg,
        RunOptions {
            resume,
            allow_config_change: resume,
            ..RunOptions::default()
        },
    )?;
    let model = report.model_dir.context("no checkpoint")?;
    let mut nav = NavModel::load(&model, &candle_core::Device::Cpu)?;
    let held_out_acc = first_action_accuracy(&mut nav, &test_dir, 300)?.0;
    println!(
        "{branches}, seed {seed}, lr {lr}, lora_r {lora_r}, {} steps on {train_samples} samples, image side {image_side}, lora_vision {lora_vision}, {}: held-out first-action accuracy {:.3} (chance 0.333), loss {:.3} -> {:.3}",
        steps,
        format!("{probe:?}").to_lowercase(),
        held_out_acc,
        report.initial_loss,
        report.final_loss
    );
    if branches != "non-cot" {
        println!(
            "held-out T-CoT choice of the target's view after the gold description: {:.3} (chance 0.333)",
            tcot_choice_accuracy(&mut nav, &test_dir, 300)?
        );
    }
    if matches!(probe, Probe::Graded | Probe::GradedWord) {
        // The same skill by number of distractors, on new samples and on training samples.
        let graded_dir = out.join("test_graded_store");
        write_store(&graded_dir, 300, 3, Probe::Graded)?;
        for (what, dir) in [("held-out", &graded_dir), ("training", &train_dir)] {
            let by_k = first_action_accuracy(&mut nav, dir, 300)?.1;
            println!(
                "{what} graded samples, first-action accuracy with 0 / 1 / 2 distractors: {:.3} / {:.3} / {:.3}",
                by_k[0], by_k[1], by_k[2]
            );
        }
    }
    Ok(())
}

/// The first-action accuracy of `nav` on the first `n` samples of the store at `dir`, overall
/// and by the sample's index mod 3 (`Graded`: its number of distractors).
fn first_action_accuracy(nav: &mut NavModel, dir: &Path, n: usize) -> Result<(f64, [f64; 3])> {
    let store = umcot::SampleStore::open(dir)?;
    let (mut right, mut seen) = ([0usize; 3], [0usize; 3]);
    for (i, s) in store.samples().iter().take(n).enumerate() {
        let f = nav.first_action(&store, s, umcot::Mode::NonCot)?;
        right[i % 3] += usize::from(f.best == f.truth);
        seen[i % 3] += 1;
    }
    let total = right.iter().sum::<usize>() as f64 / seen.iter().sum::<usize>().max(1) as f64;
    Ok((
        total,
        std::array::from_fn(|k| right[k] as f64 / seen[k].max(1) as f64),
    ))
}

/// How often the T-CoT branch, teacher-forced on the gold description, prefers the right
/// continuation: for each of the first `n` samples, the three answers that differ only in the
/// target's view (its name in Action Planning, the turn and the actions) are scored by their
/// summed log-likelihood, and the best must be the sample's own.
fn tcot_choice_accuracy(nav: &mut NavModel, dir: &Path, n: usize) -> Result<f64> {
    const SIDES: [&str; 3] = ["left", "front", "right"];
    const TURNS: [&str; 3] = ["turn left", "move forward", "turn right"];
    let store = umcot::SampleStore::open(dir)?;
    let mut right = 0usize;
    let samples: Vec<&Sample> = store.samples().iter().take(n).collect();
    for s in &samples {
        let frames = store.load_images(s)?;
        let refs: Vec<&RgbImage> = frames.iter().collect();
        let (embeds, grids) = nav.embed_frames(&refs)?;
        let gold = s.tcot.as_deref().context("a probe sample without T-CoT")?;
        let truth = (0..3)
            .find(|&k| gold.contains(&format!("in the {} view, so {}", SIDES[k], TURNS[k])))
            .context("the T-CoT text names no view")?;
        let mut scores = [0f64; 3];
        for (k, score) in scores.iter_mut().enumerate() {
            let text = gold.replace(
                &format!("in the {} view, so {}", SIDES[truth], TURNS[truth]),
                &format!("in the {} view, so {}", SIDES[k], TURNS[k]),
            );
            let turn = [Action::TurnLeft, Action::MoveForward, Action::TurnRight][k];
            let mut actions = vec![turn, turn];
            actions.resize(5, Action::MoveForward);
            let variant = Sample {
                tcot: Some(text),
                actions,
                ..(*s).clone()
            };
            let mode = umcot::Mode::TCot;
            let enc = nav.encode(&variant.prompt(mode), &grids, Some(&variant.answer(mode)?))?;
            let rows: Vec<usize> = (0..enc.input_ids.len() - 1)
                .filter(|&t| enc.answer_mask[t + 1])
                .collect();
            let logits = nav.logits_at(&enc.input_ids, &grids, &embeds, &rows)?;
            let logp = candle_nn::ops::log_softmax(&logits, 1)?.to_vec2::<f32>()?;
            *score = rows
                .iter()
                .zip(&logp)
                .map(|(&t, row)| row[enc.input_ids[t + 1] as usize] as f64)
                .sum();
        }
        let best = (0..3)
            .max_by(|&a, &b| scores[a].total_cmp(&scores[b]))
            .unwrap();
        right += usize::from(best == truth);
    }
    Ok(right as f64 / samples.len().max(1) as f64)
}
