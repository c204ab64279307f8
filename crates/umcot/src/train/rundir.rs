//! The run directory of a training job: its exclusive lock, its record (`run.json`: the
//! config and a fingerprint of the sample store it trains on) and what `--resume` may continue
//! from (the newest checkpoint that loads completely and holds only finite numbers, within the
//! schedule, under the same config and store unless told otherwise).

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};

use anyhow::{bail, ensure, Context, Result};
use candle_core::{Device, Tensor};
use serde::{Deserialize, Serialize};
use serde_json::Value;
use sha2::{Digest, Sha256};

use super::checkpoint::{write_atomic, CheckpointDir};
use super::config::TrainConfig;
use super::runloop::RunState;
use crate::navmodel::NavModel;
use crate::store::{SampleStore, MANIFEST, SAMPLES};

/// The record of a run directory.
pub const RUN_FILE: &str = "run.json";

/// Takes the exclusive lock of the output folder `out` (created if absent) for `job` and
/// removes temporary files a killed run left in it.
pub fn lock(out: &Path, job: &str) -> Result<durable::OutputLock> {
    let lock = durable::OutputLock::dir(out, job)?;
    durable::remove_temps(out)?;
    Ok(lock)
}

/// A cheap identity of a sample store: its sample count and the SHA-256 of its manifest and
/// of its samples file (not of the images, which the samples name by content hash).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct StoreFingerprint {
    /// Samples in the store.
    pub samples: usize,
    /// SHA-256 (hex) of `manifest.json`.
    pub manifest_sha256: String,
    /// SHA-256 (hex) of `samples.jsonl`.
    pub samples_sha256: String,
}

impl StoreFingerprint {
    /// The fingerprint of an opened store.
    pub fn of(store: &SampleStore) -> Result<StoreFingerprint> {
        let hash = |name: &str| -> Result<String> {
            let path = store.dir().join(name);
            let bytes =
                std::fs::read(&path).with_context(|| format!("reading {}", path.display()))?;
            Ok(hex::encode(Sha256::digest(&bytes)))
        };
        Ok(StoreFingerprint {
            samples: store.len(),
            manifest_sha256: hash(MANIFEST)?,
            samples_sha256: hash(SAMPLES)?,
        })
    }
}

/// What `run.json` holds.
#[derive(Debug, Clone, Serialize, Deserialize)]
struct RunRecord {
    /// The config, less the keys that do not change what is trained ([`IGNORED`]).
    config: Value,
    /// The sample store trained on.
    store: StoreFingerprint,
}

/// Config keys a resumed run may change freely: where things go and how often they are saved.
const IGNORED: [(&str, &str); 4] = [
    ("train", "out"),
    ("train", "checkpoint_every"),
    ("train", "keep_checkpoints"),
    ("data", "samples"),
];

fn comparable(cfg: &TrainConfig) -> Result<Value> {
    let mut v = serde_json::to_value(cfg)?;
    for (table, key) in IGNORED {
        if let Some(t) = v.get_mut(table).and_then(Value::as_object_mut) {
            t.remove(key);
        }
    }
    Ok(v)
}

/// `table.key -> value` of a config value, for naming differences.
fn flat(v: &Value) -> BTreeMap<String, String> {
    let mut out = BTreeMap::new();
    if let Some(tables) = v.as_object() {
        for (t, inner) in tables {
            match inner.as_object() {
                Some(keys) => {
                    for (k, x) in keys {
                        out.insert(format!("{t}.{k}"), x.to_string());
                    }
                }
                None => {
                    out.insert(t.clone(), inner.to_string());
                }
            }
        }
    }
    out
}

/// The config with `model.base_adapter` resolved against the working directory: the base is
/// the folder the path names, so a run recorded with a relative path is the same run under the
/// absolute one.
fn resolved(config: &Value) -> Value {
    let mut v = config.clone();
    if let Some(p) = v.pointer_mut("/model/base_adapter") {
        if let Some(abs) = p.as_str().and_then(|s| std::path::absolute(s).ok()) {
            *p = Value::String(abs.display().to_string());
        }
    }
    v
}

/// The differences between a recorded run and this one, one readable line each.
fn differences(before: &RunRecord, now: &RunRecord) -> Vec<String> {
    let (a, b) = (
        flat(&resolved(&before.config)),
        flat(&resolved(&now.config)),
    );
    let mut out = Vec::new();
    for key in a.keys().chain(b.keys().filter(|k| !a.contains_key(*k))) {
        let (x, y) = (a.get(key), b.get(key));
        if x != y {
            let show = |v: Option<&String>| v.cloned().unwrap_or_else(|| "(absent)".into());
            out.push(format!("{key}: {} in the run, {} now", show(x), show(y)));
        }
    }
    if before.store != now.store {
        out.push(format!(
            "the sample store: {} samples (manifest {}, samples {}) in the run, {} samples \
             (manifest {}, samples {}) now",
            before.store.samples,
            &before.store.manifest_sha256[..12.min(before.store.manifest_sha256.len())],
            &before.store.samples_sha256[..12.min(before.store.samples_sha256.len())],
            now.store.samples,
            &now.store.manifest_sha256[..12],
            &now.store.samples_sha256[..12]
        ));
    }
    out
}

/// Admits a run into `out`: a resumed one (`resumed` is the state of the checkpoint it continues
/// from) must be within the schedule and, unless `allow_change`, have the config and store
/// recorded in `run.json`. Then records this run's config and store.
pub fn admit(
    out: &Path,
    cfg: &TrainConfig,
    store: &SampleStore,
    resumed: Option<&RunState>,
    allow_change: bool,
) -> Result<()> {
    let path = out.join(RUN_FILE);
    let now = RunRecord {
        config: comparable(cfg)?,
        store: StoreFingerprint::of(store)?,
    };
    if let Some(state) = resumed {
        ensure!(
            state.step <= cfg.train.steps,
            "{}: the newest checkpoint is at step {}, beyond train.steps = {}: there is nothing \
             left to train (raise train.steps with --allow-config-change, or choose another \
             train.out)",
            out.display(),
            state.step,
            cfg.train.steps
        );
        if path.is_file() {
            let text = std::fs::read_to_string(&path)
                .with_context(|| format!("reading {}", path.display()))?;
            let before: RunRecord = serde_json::from_str(&text)
                .with_context(|| format!("parsing {}", path.display()))?;
            let diff = differences(&before, &now);
            if !diff.is_empty() && !allow_change {
                bail!(
                    "--resume: {} was trained with another config or sample store:\n  {}\n\
                     pass --allow-config-change to continue anyway, or choose another train.out",
                    out.display(),
                    diff.join("\n  ")
                );
            }
            for d in &diff {
                eprintln!("warning: --allow-config-change: {d}");
            }
        } else {
            eprintln!(
                "warning: {} has no {RUN_FILE} (a run of an older version): its config and sample \
                 store cannot be checked; recording this run's",
                out.display()
            );
        }
        if state.step == cfg.train.steps {
            eprintln!(
                "{}: already trained to train.steps = {}; nothing left to do",
                out.display(),
                cfg.train.steps
            );
        }
    }
    write_atomic(&path, serde_json::to_string_pretty(&now)?.as_bytes())
}

/// A checkpoint loaded whole.
pub struct Loaded {
    /// Its directory.
    pub dir: PathBuf,
    /// The model.
    pub nav: NavModel,
    /// The run state.
    pub state: RunState,
    /// The optimizer tensors.
    pub optimizer: HashMap<String, Tensor>,
}

/// Loads a checkpoint directory completely; every error names the file, and NaN or infinite
/// weights or moments are an error.
pub fn load(dir: &Path, device: &Device) -> Result<Loaded> {
    let nav = NavModel::load(&dir.join("model"), device)?;
    let state_path = dir.join("state.json");
    let text = std::fs::read_to_string(&state_path)
        .with_context(|| format!("reading {}", state_path.display()))?;
    let state: RunState =
        serde_json::from_str(&text).with_context(|| format!("parsing {}", state_path.display()))?;
    let opt_path = dir.join("optimizer.safetensors");
    let optimizer = candle_core::safetensors::load(&opt_path, device)
        .with_context(|| format!("reading {}", opt_path.display()))?;
    let what = opt_path.display().to_string();
    super::guard::ensure_finite_tensors(&optimizer, &what)?;
    let steps = optimizer
        .get("__steps")
        .with_context(|| format!("{what} lacks __steps"))?
        .flatten_all()?
        .to_vec1::<i64>()
        .with_context(|| format!("{what}: __steps is not an i64 tensor"))?;
    ensure!(
        steps.len() == 1 && steps[0] >= 0,
        "{what}: __steps is {steps:?}, expected one count >= 0"
    );
    Ok(Loaded {
        dir: dir.to_path_buf(),
        nav,
        state,
        optimizer,
    })
}

/// The newest checkpoint under `ckpts` that loads whole ([`load`]). A damaged newer one is
/// reported on stderr and the older intact one taken (the run then continues exactly as an
/// uninterrupted one from that step); none intact among several is an error naming each.
pub fn newest_intact(ckpts: &CheckpointDir, device: &Device) -> Result<Option<Loaded>> {
    let mut candidates: Vec<PathBuf> = Vec::new();
    match ckpts.latest() {
        Ok(Some(p)) => candidates.push(p),
        Ok(None) => {}
        Err(e) => eprintln!("warning: {e:#}; looking for the newest intact checkpoint"),
    }
    for step in ckpts.list()?.into_iter().rev() {
        let p = ckpts.path_of(step);
        if !candidates.contains(&p) {
            candidates.push(p);
        }
    }
    let mut damaged = Vec::new();
    for dir in &candidates {
        match load(dir, device) {
            Ok(l) => {
                if !damaged.is_empty() {
                    eprintln!(
                        "warning: resuming from the older intact checkpoint {} instead",
                        dir.display()
                    );
                }
                return Ok(Some(l));
            }
            Err(e) => {
                eprintln!("warning: checkpoint {} is damaged: {e:#}", dir.display());
                damaged.push(format!("{}: {e:#}", dir.display()));
            }
        }
    }
    if damaged.is_empty() {
        return Ok(None);
    }
    bail!(
        "--resume: no intact checkpoint to continue from:\n  {}",
        damaged.join("\n  ")
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::navmodel::ModelSpec;

    /// A base named by a relative path is the same base under its absolute path (an older run
    /// recorded the relative one); another folder is a difference.
    #[test]
    fn a_base_is_compared_as_the_folder_it_names() {
        let record = |base: &str| RunRecord {
            config: serde_json::json!({"model": {"preset": "tiny", "base_adapter": base}}),
            store: StoreFingerprint {
                samples: 1,
                manifest_sha256: "0".repeat(64),
                samples_sha256: "0".repeat(64),
            },
        };
        let abs = std::path::absolute("out/perception_base").unwrap();
        let abs = abs.to_str().unwrap();
        assert!(differences(&record("out/perception_base"), &record(abs)).is_empty());
        let diff = differences(&record("other/perception_base"), &record(abs));
        assert_eq!(diff.len(), 1, "{diff:?}");
        assert!(diff[0].starts_with("model.base_adapter"), "{diff:?}");

        let spec = |base: &str| ModelSpec {
            base_adapter: Some(base.into()),
            ..ModelSpec::tiny(0)
        };
        assert!(spec("out/perception_base").same_model(&spec(abs)));
        assert!(!spec("other/perception_base").same_model(&spec(abs)));
    }
}
