//! WiSE-FT (Wortsman et al., 2022, "Robust fine-tuning of zero-shot models"): a fine-tuned
//! policy moved part of the way back to the policy it started from. On the quickstart's tiny
//! model, fine-tuning on one dataset's houses overwrites part of what the base learnt in many
//! others; halfway back keeps more of it (docs/EXPERIMENTS.md, thirteenth session).

use std::path::Path;

use anyhow::{ensure, Context, Result};
use candle_core::Device;

use super::NavModel;

impl NavModel {
    /// Moves this policy the fraction `1 - alpha` of the way back to `start`, the fresh policy
    /// of the same spec ([`NavModel::new`]): every LoRA `B` factor and every new token row
    /// becomes `start + alpha * (self - start)`. LoRA `A` keeps its trained value, so each
    /// adapted layer's delta `B A` is exactly `alpha` times the fine-tuned one (`B` starts at
    /// zero). `alpha` = 1 leaves the policy as trained, 0 gives `start`.
    pub fn interpolate_towards(&mut self, start: &mut NavModel, alpha: f64) -> Result<()> {
        ensure!(
            (0.0..=1.0).contains(&alpha),
            "WiSE-FT alpha {alpha} must lie in [0, 1]"
        );
        let start: std::collections::HashMap<String, candle_core::Var> =
            start.trainable().into_iter().collect();
        for (name, var) in self.trainable() {
            if name.ends_with(".lora_A.weight") {
                continue;
            }
            let from = start
                .get(&name)
                .with_context(|| format!("WiSE-FT: the fresh policy has no parameter {name}"))?;
            ensure!(
                from.shape() == var.shape(),
                "WiSE-FT: {name} is {:?} in the policy but {:?} in the fresh one",
                var.shape(),
                from.shape()
            );
            let from = from.as_tensor().to_dtype(var.dtype())?;
            let moved = (&from + ((var.as_tensor() - &from)? * alpha)?)?;
            var.set(&moved)?;
        }
        self.sync_vocab()
    }
}

/// Writes the WiSE-FT policy of the checkpoint `model_dir` (a [`NavModel::save`] directory) at
/// `alpha` into `out`, a loadable checkpoint directory (published whole by
/// [`durable::publish_dir`]: `out` is either absent or complete).
pub fn write_wise_checkpoint(model_dir: &Path, alpha: f64, out: &Path) -> Result<()> {
    let device = Device::Cpu;
    let mut tuned = NavModel::load(model_dir, &device)?;
    let mut start = NavModel::new(&tuned.spec, &device)
        .with_context(|| format!("WiSE-FT: the fresh policy of {}", model_dir.display()))?;
    tuned.interpolate_towards(&mut start, alpha)?;
    // The policy is rewritten on every call (its checkpoint may have moved on).
    if out.exists() {
        std::fs::remove_dir_all(out).with_context(|| format!("removing {}", out.display()))?;
    }
    durable::publish_dir(out, |tmp| tuned.save(tmp))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::navmodel::ModelSpec;

    fn values(nav: &mut NavModel) -> Vec<(String, Vec<f32>)> {
        let mut v: Vec<(String, Vec<f32>)> = nav
            .trainable()
            .into_iter()
            .map(|(n, var)| {
                let t = var.as_tensor().flatten_all().unwrap();
                (n, t.to_vec1::<f32>().unwrap())
            })
            .collect();
        v.sort_by(|a, b| a.0.cmp(&b.0));
        v
    }

    /// Halfway: `B` halves (it starts at zero), the token rows meet in the middle, `A` stays;
    /// the checkpoint written at 1 is the policy as trained.
    #[test]
    fn wise_moves_b_and_the_rows_but_not_a() {
        let spec = ModelSpec {
            image_side: 28,
            ..ModelSpec::tiny(3)
        };
        let device = Device::Cpu;
        let mut tuned = NavModel::new(&spec, &device).unwrap();
        for (i, (_, var)) in tuned.trainable().into_iter().enumerate() {
            let shifted = (var.as_tensor() + (0.25 + i as f64 * 0.01)).unwrap();
            var.set(&shifted).unwrap();
        }
        tuned.sync_vocab().unwrap();
        let before = values(&mut tuned);
        let mut start = NavModel::new(&spec, &device).unwrap();
        let fresh = values(&mut start);
        assert!(tuned.interpolate_towards(&mut start, 1.5).is_err());
        tuned.interpolate_towards(&mut start, 0.5).unwrap();
        let after = values(&mut tuned);
        let mut saw = [0usize; 3];
        for ((name, t), ((_, s), (_, a))) in before.iter().zip(fresh.iter().zip(&after)) {
            for ((t, s), a) in t.iter().zip(s).zip(a) {
                let want = if name.ends_with(".lora_A.weight") {
                    *t
                } else {
                    s + 0.5 * (t - s)
                };
                assert!((a - want).abs() < 1e-5, "{name}: {a} vs {want}");
            }
            let kind = if name.ends_with(".lora_A.weight") {
                0
            } else if name.ends_with(".lora_B.weight") {
                assert!(s.iter().all(|&x| x == 0.0), "{name} starts at zero");
                1
            } else {
                2
            };
            saw[kind] += 1;
        }
        assert!(saw.iter().all(|&n| n > 0), "A, B and token rows: {saw:?}");

        let dir = tempfile::tempdir().unwrap();
        tuned.save(&dir.path().join("tuned")).unwrap();
        let out = dir.path().join("wise");
        write_wise_checkpoint(&dir.path().join("tuned"), 1.0, &out).unwrap();
        let mut back = NavModel::load(&out, &device).unwrap();
        assert_eq!(values(&mut back), after);
        assert!(!dir.path().join(".wise.tmp").exists());
    }
}
