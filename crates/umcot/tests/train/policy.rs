//! Checkpoints in the policy agent: vision adapters and bf16 weights train and reach it, an
//! unknown device is refused, and the agent decides (greedy, with a stop bias, or sampled) as
//! the training forward predicts.

use anyhow::Result;
use image::RgbImage;
use lhvln::Action;
use umcot::store::{ImageRef, Sample};
use umcot::train::{train, Alignment, RunOptions};

use crate::support::{config, frame, synthetic_store, turn_left_views};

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
        let f = nav.first_action(&store, s, umcot::Mode::NonCot)?;
        all_logits.push(f.logits);
        first_logits.get_or_insert(f.logits);
        expected.push(Action::from_id(f.best).expect("an action"));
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
