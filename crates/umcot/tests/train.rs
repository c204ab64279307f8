//! The trainer on the tiny Qwen2.5-VL architecture over a synthetic sample store: resuming
//! reproduces an uninterrupted run, the paper's alignment term falls, and checkpoints load into
//! the policy agent.

use std::path::Path;

use anyhow::Result;
use image::{Rgb, RgbImage};
use lhvln::Action;
use umcot::navmodel::ModelSpec;
use umcot::store::{ImageRef, Manifest, Sample, StoreWriter};
use umcot::train::dist::DistEnv;
use umcot::train::{
    train, train_with, Alignment, DataConfig, RunOptions, TrainConfig, TrainReport, TrainSettings,
};

/// A colour-coded frame: the colour tells which action comes next, so the data is learnable.
fn frame(action: Action, shade: u8) -> RgbImage {
    let c = match action {
        Action::MoveForward => Rgb([40, 200, shade]),
        Action::TurnLeft => Rgb([200, 40, shade]),
        Action::TurnRight => Rgb([shade, 40, 200]),
        Action::Stop => Rgb([230, 230, shade]),
    };
    RgbImage::from_pixel(56, 56, c)
}

/// The three current views of a "turn left" observation.
fn turn_left_views() -> lhvln::Views {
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
fn synthetic_store(dir: &Path, n: usize) -> Result<()> {
    synthetic_store_with(dir, n, false)
}

/// As [`synthetic_store`]; with `mirrored`, samples come in pairs with the same views and prompt
/// and mirrored turns (left, left, forward vs right, right, forward), told apart only by their
/// reasoning.
fn synthetic_store_with(dir: &Path, n: usize, mirrored: bool) -> Result<()> {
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

fn config(samples: &Path, out: &Path, steps: usize, alignment: Alignment) -> TrainConfig {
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
type StepLine = (usize, f64, Option<f64>, Option<f64>);

/// Every line of a metrics file.
fn losses(metrics: &Path) -> Result<Vec<StepLine>> {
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
fn assert_same_losses(a: &Path, b: &Path) -> Result<()> {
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
fn stop_after(n: usize) -> RunOptions {
    RunOptions {
        stop_after: Some(n),
        ..Default::default()
    }
}

/// Trains `cfg` for `n` iterations as if killed there, then resumes it to the end.
fn interrupt_and_resume(cfg: &TrainConfig, n: usize) -> Result<umcot::train::TrainReport> {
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
            let frames = store.load_images(s)?;
            let refs: Vec<&RgbImage> = frames.iter().collect();
            let (truth, logits) = nav.first_action_logits(s, &refs, umcot::Mode::NonCot)?;
            let best = (0..4)
                .max_by(|&a, &b| logits[a].total_cmp(&logits[b]))
                .unwrap();
            Ok((truth, best))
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

/// `lora_vision` puts trainable adapters on the vision tower: training encodes the frames in the
/// graph, the adapters move off their zero init, and the checkpoint carries them to the policy.
#[test]
fn vision_adapters_train_and_reach_the_policy() -> Result<()> {
    let tmp = tempfile::tempdir()?;
    let store = tmp.path().join("samples");
    synthetic_store(&store, 4)?;
    let mut cfg = config(&store, &tmp.path().join("run"), 2, Alignment::Paper);
    cfg.train.batch_size = 4;
    cfg.train.checkpoint_every = 0;
    cfg.model.lora_vision = true;
    let report = train(&cfg, RunOptions::default())?;
    let dir = report.model_dir.expect("final checkpoint");
    let tensors = candle_core::safetensors::load(
        dir.join("adapter_model.safetensors"),
        &candle_core::Device::Cpu,
    )?;
    let vision_b: Vec<_> = tensors
        .iter()
        .filter(|(k, _)| k.contains("visual.") && k.contains("lora_B"))
        .collect();
    assert!(
        !vision_b.is_empty(),
        "no vision adapters in {:?}",
        tensors.keys()
    );
    let moved = vision_b
        .iter()
        .filter(|(_, t)| {
            t.abs()
                .and_then(|a| a.max_all())
                .and_then(|m| m.to_scalar::<f32>())
                .is_ok_and(|m| m > 0.0)
        })
        .count();
    assert!(moved > 0, "no vision adapter received an update");

    let mut agent = umcot::policy::PolicyAgent::load(&dir, Default::default())?;
    let history = vec![frame(Action::MoveForward, 9); 3];
    let views = turn_left_views();
    for cache in [true, false] {
        agent.options_mut().cache_frames = cache;
        let (secs, actions) = agent.time_call("Go to the sofa", &history, &views, 0)?;
        assert!(secs > 0.0 && actions.len() <= 5, "{secs} {actions:?}");
    }
    Ok(())
}

/// bf16 weights train (losses and softmaxes in f32) and the checkpoint drives the policy; an
/// unknown device is refused by name.
#[test]
fn bf16_trains_and_unknown_devices_are_refused() -> Result<()> {
    let tmp = tempfile::tempdir()?;
    let store = tmp.path().join("samples");
    synthetic_store(&store, 4)?;
    let mut cfg = config(&store, &tmp.path().join("run"), 3, Alignment::Paper);
    cfg.model.dtype = umcot::navmodel::ModelDtype::Bf16;
    let r = train(&cfg, RunOptions::default())?;
    assert!(
        r.final_loss < r.initial_loss,
        "{} -> {}",
        r.initial_loss,
        r.final_loss
    );
    let dir = r.model_dir.expect("final checkpoint");
    let mut agent = umcot::policy::PolicyAgent::load(&dir, Default::default())?;
    let views = turn_left_views();
    let (_, actions) = agent.time_call("Go to the sofa", &[], &views, 0)?;
    assert!(actions.len() <= 5);

    cfg.train.device = "gpu".into();
    cfg.train.out = tmp.path().join("other");
    let err = format!("{:#}", train(&cfg, RunOptions::default()).unwrap_err());
    assert!(err.contains("\"gpu\""), "{err}");
    Ok(())
}

/// A stored sample's history frames and current views, as the agent would see them.
fn stored_views(store: &umcot::SampleStore, s: &Sample) -> Result<(Vec<RgbImage>, lhvln::Views)> {
    let load = |r: &ImageRef| store.load_image(r);
    let history = s.history.iter().map(load).collect::<Result<_>>()?;
    let views = lhvln::Views {
        left: load(&s.current[0])?,
        front: load(&s.current[1])?,
        right: load(&s.current[2])?,
    };
    Ok((history, views))
}

/// The policy agent prompts the network exactly as training does: on every sample of a store,
/// its first decoded action equals the argmax over the action tokens of the training forward
/// (teacher-forced chat encoding of prompt + answer) at the first action position.
#[test]
fn the_policy_decides_as_the_training_forward_predicts() -> Result<()> {
    use umcot::navmodel::NavModel;
    let tmp = tempfile::tempdir()?;
    synthetic_store(tmp.path(), 8)?;
    let store = umcot::SampleStore::open(tmp.path())?;
    // A briefly trained network, so that its predictions depend on the views.
    let mut cfg = config(tmp.path(), &tmp.path().join("run"), 120, Alignment::Mean);
    cfg.data.modes = vec!["non_cot".into()];
    cfg.train.batch_size = 8;
    cfg.train.checkpoint_every = 0;
    let dir = train(&cfg, RunOptions::default())?
        .model_dir
        .expect("checkpoint");
    let mut nav = NavModel::load(&dir, &candle_core::Device::Cpu)?;
    let mut expected = Vec::new();
    let mut first_logits: Option<[f32; 4]> = None;
    let mut all_logits: Vec<[f32; 4]> = Vec::new();
    for s in store.samples() {
        let frames = store.load_images(s)?;
        let refs: Vec<&RgbImage> = frames.iter().collect();
        let (_, logits) = nav.first_action_logits(s, &refs, umcot::Mode::NonCot)?;
        all_logits.push(logits);
        first_logits.get_or_insert(logits);
        let best = (0..4)
            .max_by(|&a, &b| logits[a].total_cmp(&logits[b]))
            .unwrap();
        expected.push(Action::from_id(best).expect("an action"));
    }
    let mut agent = umcot::policy::PolicyAgent::new(nav, Default::default());
    let mut distinct = std::collections::BTreeSet::new();
    for (s, want) in store.samples().iter().zip(&expected) {
        let (history, views) = stored_views(&store, s)?;
        let (_, got) = agent.time_call(&s.instruction, &history, &views, s.stop_count)?;
        assert_eq!(got.first(), Some(want), "sample {}", s.slice_id);
        distinct.insert(format!("{want:?}"));
    }
    // A constant prediction would make the comparison weak: the random net varies with input.
    assert!(distinct.len() > 1, "{distinct:?}");

    // A stop bias b decides as the arg-max of the action logits with b added to `stop`'s
    // (huge: every call stops at once), and one action per call decodes exactly one.
    for bias in [1.5f32, 1e3] {
        *agent.options_mut() = umcot::policy::PolicyOptions {
            stop_bias: bias,
            actions_per_call: 1,
            ..Default::default()
        };
        for (s, logits) in store.samples().iter().zip(&all_logits) {
            let mut shifted = *logits;
            shifted[Action::Stop.id()] += bias;
            let best = (0..4)
                .max_by(|&a, &b| shifted[a].total_cmp(&shifted[b]))
                .unwrap();
            let (history, views) = stored_views(&store, s)?;
            let (_, got) = agent.time_call(&s.instruction, &history, &views, s.stop_count)?;
            assert_eq!(
                got,
                vec![Action::from_id(best).unwrap()],
                "bias {bias}, {}",
                s.slice_id
            );
            if bias > 100.0 {
                assert_eq!(got, vec![Action::Stop]);
            }
        }
    }

    // With a temperature of 1 the first action is drawn from softmax(logits): over many seeds
    // its frequencies match the probabilities (within 4 standard errors), and two agents with
    // one seed make the same calls.
    let s = &store.samples()[0];
    let (history, views) = stored_views(&store, s)?;
    let probs: Vec<f64> = var::sample::softmax(&first_logits.expect("a sample"))
        .into_iter()
        .map(f64::from)
        .collect();
    let draws = 300;
    let mut counts = [0usize; 4];
    let mut call = |seed: u64| -> Result<Vec<Action>> {
        *agent.options_mut() = umcot::policy::PolicyOptions {
            temperature: 1.0,
            seed,
            ..Default::default()
        };
        Ok(agent
            .time_call(&s.instruction, &history, &views, s.stop_count)?
            .1)
    };
    for seed in 0..draws {
        let chunk = call(seed)?;
        counts[chunk[0].id()] += 1;
    }
    let sampled = umcot::policy::PolicyOptions {
        temperature: 1.0,
        seed: 7,
        ..Default::default()
    };
    let mut chunks = Vec::new();
    for _ in 0..2 {
        let mut a = umcot::policy::PolicyAgent::load(&dir, sampled)?;
        let mut calls = Vec::new();
        for _ in 0..4 {
            calls.push(
                a.time_call(&s.instruction, &history, &views, s.stop_count)?
                    .1,
            );
        }
        chunks.push(calls);
    }
    assert_eq!(chunks[0], chunks[1]);
    assert!(
        chunks[0].windows(2).any(|w| w[0] != w[1]) || probs.iter().any(|&p| p > 0.99),
        "every call drew the same chunk: {:?}",
        chunks[0]
    );
    for a in 0..4 {
        let p = probs[a];
        let f = counts[a] as f64 / draws as f64;
        let se = (p * (1.0 - p) / draws as f64).sqrt().max(1e-3);
        assert!(
            (f - p).abs() <= 4.0 * se,
            "action {a}: sampled {f:.3}, softmax {p:.3} (counts {counts:?}, probs {probs:?})"
        );
    }
    Ok(())
}

/// A quick non-CoT config for the reliability checks below.
fn quick(samples: &Path, out: &Path, steps: usize) -> TrainConfig {
    let mut cfg = config(samples, out, steps, Alignment::Paper);
    cfg.data.modes = vec!["non_cot".into()];
    cfg
}

fn err_of<T>(r: Result<T>) -> String {
    match r {
        Ok(_) => panic!("expected an error"),
        Err(e) => format!("{e:#}"),
    }
}

fn resume_opts(allow_config_change: bool) -> RunOptions {
    RunOptions {
        resume: true,
        allow_config_change,
        ..Default::default()
    }
}

#[test]
fn resume_refuses_another_config_another_store_and_a_state_past_the_schedule() -> Result<()> {
    let tmp = tempfile::tempdir()?;
    let store = tmp.path().join("samples");
    synthetic_store(&store, 4)?;
    let out = tmp.path().join("run");
    let cfg = quick(&store, &out, 4);
    train(&cfg, stop_after(2))?;

    // A changed learning rate, seed or batch is named, and refused unless allowed.
    let mut changed = cfg.clone();
    changed.train.lr = 1e-3;
    changed.train.seed = 9;
    let e = err_of(train(&changed, resume_opts(false)));
    assert!(
        e.contains("train.lr") && e.contains("train.seed") && e.contains("--allow-config-change"),
        "{e}"
    );
    // Another sample store at the same path.
    let other = tmp.path().join("other");
    synthetic_store(&other, 6)?;
    let mut moved = cfg.clone();
    moved.data.samples = other.clone();
    let e = err_of(train(&moved, resume_opts(false)));
    assert!(e.contains("sample store") && e.contains("6 samples"), "{e}");

    // Allowed: it trains on, to the end of the schedule.
    let r = train(&changed, resume_opts(true))?;
    assert_eq!(r.steps, 4);
    // A checkpoint beyond the schedule is an error, not a success that trains nothing.
    let mut shorter = changed.clone();
    shorter.train.steps = 3;
    let e = err_of(train(&shorter, resume_opts(true)));
    assert!(e.contains("step 4") && e.contains("train.steps = 3"), "{e}");
    Ok(())
}

#[test]
fn a_second_writer_is_refused_naming_the_holder() -> Result<()> {
    let tmp = tempfile::tempdir()?;
    let store = tmp.path().join("samples");
    synthetic_store(&store, 4)?;
    let out = tmp.path().join("run");
    let held = durable::OutputLock::dir(&out, "train")?;
    let e = err_of(train(&quick(&store, &out, 2), RunOptions::default()));
    assert!(
        e.contains("in use") && e.contains(&format!("process {}", std::process::id())),
        "{e}"
    );
    drop(held);
    // The store has its own lock: a second writer of it is refused too.
    let _w = StoreWriter::create_or_resume(
        &store,
        umcot::SampleStore::open(&store)?.manifest().clone(),
    )?;
    let again =
        StoreWriter::create_or_resume(&store, umcot::SampleStore::open(&store)?.manifest().clone());
    assert!(err_of(again).contains("in use"));
    Ok(())
}

#[test]
fn a_damaged_newest_checkpoint_falls_back_to_the_intact_older_one() -> Result<()> {
    let tmp = tempfile::tempdir()?;
    let store = tmp.path().join("samples");
    synthetic_store(&store, 4)?;
    let straight = quick(&store, &tmp.path().join("a"), 5);
    let full = train(&straight, RunOptions::default())?;

    let mut cut = straight.clone();
    cut.train.out = tmp.path().join("b");
    train(&cut, stop_after(4))?;
    // Truncate the newest checkpoint's optimizer state: the error names the file, and resume
    // continues from step 2, reproducing the uninterrupted run.
    let ckpts = cut.train.out.join("checkpoints");
    let opt = ckpts.join("step-00000004/optimizer.safetensors");
    let bytes = std::fs::read(&opt)?;
    std::fs::write(&opt, &bytes[..bytes.len() / 2])?;
    let e = err_of(umcot::train::rundir::load(
        &ckpts.join("step-00000004"),
        &candle_core::Device::Cpu,
    ));
    assert!(e.contains("optimizer.safetensors"), "{e}");
    let again = train(&cut, resume_opts(false))?;
    assert_eq!(again.steps, 5);
    assert_same_losses(&full.metrics, &again.metrics)?;

    // NaN weights in every checkpoint: resume refuses, naming the adapter and the parameter.
    for step in [4, 5] {
        let _ = std::fs::remove_dir_all(ckpts.join(format!("step-0000000{step}")));
    }
    let weights = ckpts.join("step-00000002/model/adapter_model.safetensors");
    let mut t = candle_core::safetensors::load(&weights, &candle_core::Device::Cpu)?;
    let (name, w) = t
        .iter()
        .next()
        .map(|(k, v)| (k.clone(), v.clone()))
        .unwrap();
    let nan = (w.ones_like()? * f64::NAN)?;
    t.insert(name, nan);
    candle_core::safetensors::save(&t, &weights)?;
    std::fs::remove_file(ckpts.join("latest"))?;
    let e = err_of(train(&cut, resume_opts(false)));
    assert!(e.contains("NaN") && e.contains("adapter"), "{e}");
    // The policy (`eval --checkpoint`, `policy bench`, `serve`) refuses it too.
    let e = err_of(umcot::policy::PolicyAgent::load(
        &ckpts.join("step-00000002"),
        Default::default(),
    ));
    assert!(
        e.contains("NaN") && e.contains("adapter_model.safetensors"),
        "{e}"
    );
    Ok(())
}

#[test]
fn non_finite_settings_are_refused_naming_the_field() -> Result<()> {
    for (line, field) in [
        ("lr = nan", "train.lr"),
        ("lr = inf", "train.lr"),
        ("lr = -1.0", "train.lr"),
        ("weight_decay = nan", "train.weight_decay"),
        ("max_grad_norm = -inf", "train.max_grad_norm"),
        ("warmup_ratio = nan", "train.warmup_ratio"),
        ("batch_size = 100000000", "train.batch_size"),
    ] {
        let text = format!("[data]\nsamples = \"s\"\n[train]\n{line}\n");
        let cfg: TrainConfig = toml::from_str(&text)?;
        let e = err_of(cfg.validate());
        assert!(e.contains(field), "{line}: {e}");
    }
    let text = "[model]\npreset = \"tiny\"\nlora_r = 100000000\n[data]\nsamples = \"s\"\n";
    let e = format!("{}", toml::from_str::<TrainConfig>(text).unwrap_err());
    assert!(e.contains("model.lora_r"), "{e}");
    Ok(())
}

/// Every entry of every tensor of `file` set to `value` (finite weights that overflow the forward).
fn overwrite_weights(file: &Path, value: f64) -> Result<()> {
    let dev = candle_core::Device::Cpu;
    let mut t = candle_core::safetensors::load(file, &dev)?;
    for w in t.values_mut() {
        *w = (w.ones_like()? * value)?;
    }
    candle_core::safetensors::save(&t, file)?;
    Ok(())
}

/// The `step-N` folders under `ckpts`, sorted.
fn checkpoint_steps(ckpts: &Path) -> Result<Vec<String>> {
    let mut names: Vec<String> = std::fs::read_dir(ckpts)?
        .map(|e| Ok(e?.file_name().to_string_lossy().to_string()))
        .collect::<Result<_>>()?;
    names.retain(|n| n.starts_with("step-"));
    names.sort();
    Ok(names)
}

/// A run that goes non-finite stops with an error naming the step and writes no checkpoint for
/// it: resumed from a checkpoint whose weights are finite but so large that the forward
/// overflows, the first iteration's loss is NaN.
#[test]
fn a_run_that_goes_non_finite_stops_naming_the_step_and_writes_no_checkpoint() -> Result<()> {
    let tmp = tempfile::tempdir()?;
    let store = tmp.path().join("samples");
    synthetic_store(&store, 4)?;
    let mut cfg = quick(&store, &tmp.path().join("run"), 4);
    cfg.train.checkpoint_every = 1;
    train(&cfg, stop_after(2))?;
    let ckpts = cfg.train.out.join("checkpoints");
    overwrite_weights(
        &ckpts.join("step-00000002/model/adapter_model.safetensors"),
        1e37,
    )?;
    let before = checkpoint_steps(&ckpts)?;
    assert_eq!(before, ["step-00000001", "step-00000002"]);

    let e = err_of(train(&cfg, resume_opts(false)));
    assert!(
        e.contains("training diverged at step 3") && e.contains("no checkpoint"),
        "{e}"
    );
    assert_eq!(checkpoint_steps(&ckpts)?, before);
    assert_eq!(losses(&cfg.train.out.join("metrics.jsonl"))?.len(), 2);

    // Tolerating one non-finite step skips its update (its checkpoint holds the unchanged,
    // finite weights); the next one stops the run, and the last step of the schedule (which
    // always saves) is never reached.
    cfg.train.max_nonfinite_steps = 1;
    let e = err_of(train(&cfg, resume_opts(true)));
    assert!(
        e.contains("training diverged at step 4") && e.contains("max_nonfinite_steps = 1"),
        "{e}"
    );
    assert_eq!(
        checkpoint_steps(&ckpts)?,
        ["step-00000001", "step-00000002", "step-00000003"]
    );
    let dev = candle_core::Device::Cpu;
    let adapter = |step: &str| {
        candle_core::safetensors::load(
            ckpts.join(step).join("model/adapter_model.safetensors"),
            &dev,
        )
    };
    let (two, three) = (adapter("step-00000002")?, adapter("step-00000003")?);
    assert_eq!(two.len(), three.len());
    for (name, t) in &two {
        let d = (t - &three[name])?.abs()?.flatten_all()?.max(0)?;
        assert_eq!(
            d.to_scalar::<f32>()?,
            0.0,
            "{name} changed in a skipped step"
        );
    }
    Ok(())
}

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

/// A free loopback port for a rendezvous.
fn free_port() -> u16 {
    let l = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    l.local_addr().unwrap().port()
}

/// Runs `cfg` as a data-parallel job of `world` ranks (threads of this process, joined over
/// loopback TCP: the same rendezvous and all-reduce two processes use); returns rank 0's report.
fn train_ranks(cfg: &TrainConfig, world: usize, run: RunOptions) -> Result<TrainReport> {
    let port = free_port();
    let handles: Vec<_> = (0..world)
        .map(|rank| {
            let cfg = cfg.clone();
            std::thread::spawn(move || {
                let env = DistEnv {
                    rank,
                    world_size: world,
                    local_rank: rank,
                    master_addr: "127.0.0.1".into(),
                    master_port: port - 1,
                    rendezvous_port: port,
                    timeout: std::time::Duration::from_secs(120),
                    backend: Some("tcp".into()),
                };
                train_with(&cfg, run, &env)
            })
        })
        .collect();
    let mut reports: Vec<TrainReport> = Vec::new();
    for h in handles {
        reports.push(h.join().expect("rank thread panicked")?);
    }
    Ok(reports.swap_remove(0))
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
    let two = train_ranks(&with("two", 1), 2, RunOptions::default())?;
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
    let part = train_ranks(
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
