//! Perception pretraining on the embedded simulator's views: the houses, poses and views of
//! [`housesim::perception`] as a [`umcot::pretrain::PerceptionSource`], and the run
//! (`fantasyvln pretrain`) that feeds them to the method's pretraining
//! ([`umcot::pretrain::pretrain`]).
//!
//! It sits above both: the method knows no simulator, the simulator no model. The houses come
//! from their own seed namespace, not from any `sim gen` dataset; held-out houses from another
//! seed.
#![warn(missing_docs)]

use std::path::Path;

use anyhow::{ensure, Context, Result};
use housesim::perception::{perception_samples, PerceptionPlan, PerceptionSample};
use housesim::Preset;
use serde::{Deserialize, Serialize};
use umcot::pretrain::{
    ExpertChunk, PerceptionSource, PretrainConfig, PretrainReport, Seen, ViewSample,
};
use umcot::train::RunOptions;

/// Which simulator houses and views a run draws (written into `OUT/pretrain.json` beside the
/// method's settings).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct HouseViews {
    /// House preset of the perception houses.
    pub preset: String,
    /// Training houses.
    pub houses: usize,
    /// Held-out houses (another seed), scored at the end.
    pub heldout_houses: usize,
    /// Poses per house.
    pub poses_per_house: usize,
    /// Rendered view side (pixels) before the processor's resize to `model.image_side`.
    pub view_size: u32,
}

impl Default for HouseViews {
    fn default() -> Self {
        HouseViews {
            preset: "arena".into(),
            houses: 200,
            heldout_houses: 20,
            poses_per_house: 24,
            view_size: 112,
        }
    }
}

impl HouseViews {
    /// Checks the values.
    pub fn validate(&self) -> Result<()> {
        self.preset().context("preset")?;
        for (field, value) in [
            ("houses", self.houses),
            ("heldout_houses", self.heldout_houses),
            ("poses_per_house", self.poses_per_house),
        ] {
            ensure!(
                value <= housesim::dataset::MAX_SCENES,
                "{field} = {value} is out of range (at most {})",
                housesim::dataset::MAX_SCENES
            );
        }
        ensure!(self.houses > 0, "houses must be > 0");
        ensure!(self.poses_per_house > 0, "poses_per_house must be > 0");
        ensure!(self.view_size >= 28, "view_size must be >= 28");
        housesim::scene::check_view_size(self.view_size, "view_size")
    }

    fn preset(&self) -> Result<Preset> {
        self.preset.parse()
    }

    /// The perception plan of the training houses (`heldout` false) or the held-out ones.
    pub fn plan(&self, seed: u64, heldout: bool) -> Result<PerceptionPlan> {
        Ok(PerceptionPlan {
            preset: self.preset()?,
            // Held-out houses: a seed no training run of this config uses.
            seed: if heldout {
                seed ^ 0x6865_6c64_6f75_7400
            } else {
                seed
            },
            houses: if heldout {
                self.heldout_houses
            } else {
                self.houses
            },
            poses_per_house: self.poses_per_house,
            size: self.view_size,
            ..PerceptionPlan::default()
        })
    }
}

/// The houses of a run with the seed that draws them: the [`PerceptionSource`].
#[derive(Debug, Clone, PartialEq)]
pub struct HouseSource {
    /// Which houses and views.
    pub views: HouseViews,
    /// Seed of the houses and poses (the run's seed).
    pub seed: u64,
}

/// A simulator sample as the method sees it.
fn view_sample(s: PerceptionSample) -> ViewSample {
    ViewSample {
        views: s.views,
        seen: s.seen.map(|v| {
            v.into_iter()
                .map(|o| Seen {
                    category: o.category,
                    pixels: o.pixels,
                    distance: o.distance,
                })
                .collect()
        }),
        expert: s
            .expert
            .into_iter()
            .map(|c| ExpertChunk {
                category: c.category,
                actions: c.actions,
            })
            .collect(),
    }
}

impl PerceptionSource for HouseSource {
    fn samples(&self, heldout: bool) -> Result<Vec<ViewSample>> {
        let plan = self.views.plan(self.seed, heldout)?;
        let samples = perception_samples(&plan);
        ensure!(
            !samples.is_empty(),
            "the plan drew no samples (houses {}, poses {})",
            plan.houses,
            plan.poses_per_house
        );
        Ok(samples.into_iter().map(view_sample).collect())
    }

    fn has_heldout(&self) -> bool {
        self.views.heldout_houses > 0
    }

    fn settings(&self) -> Result<serde_json::Value> {
        Ok(serde_json::to_value(&self.views)?)
    }
}

/// Everything a pretraining run on simulator views depends on.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Config {
    /// The method's settings (network, steps, optimiser; its seed also draws the houses).
    pub method: PretrainConfig,
    /// The houses and views.
    pub houses: HouseViews,
}

impl Config {
    /// Checks the values.
    pub fn validate(&self) -> Result<()> {
        self.houses.validate()?;
        self.method.validate()
    }

    /// The perception source of this config.
    pub fn source(&self) -> HouseSource {
        HouseSource {
            views: self.houses.clone(),
            seed: self.method.seed,
        }
    }
}

/// Runs (or, with `run.resume`, continues) a pretraining run on simulator views under `out`.
pub fn pretrain(cfg: &Config, out: &Path, run: RunOptions) -> Result<PretrainReport> {
    cfg.validate()?;
    umcot::pretrain::pretrain(&cfg.method, &cfg.source(), out, run)
}
