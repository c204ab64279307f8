//! Reliability: resume refuses another config, another store or a state past the schedule, a
//! second writer is refused, a damaged newest checkpoint falls back to the older one,
//! non-finite settings are refused, and a run that goes non-finite stops without a checkpoint.

use std::path::Path;

use anyhow::Result;
use umcot::store::StoreWriter;
use umcot::train::{train, Alignment, RunOptions, TrainConfig};

use crate::support::{assert_same_losses, config, losses, stop_after, synthetic_store};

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
