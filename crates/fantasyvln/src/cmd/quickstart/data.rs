//! The generated dataset and its UM-CoT samples: the flags, the plan they describe, and the
//! steps that make each unless it is already complete.

use std::path::Path;

use anyhow::Context;
use lhvln::format::Split;

/// The generated dataset and its preparation: the quickstart's and the ablation's flags.
#[derive(clap::Args, Debug, Clone)]
pub struct DataArgs {
    /// Scenes of the generated dataset (70/10/20 train/val/test by scene id: 160 scenes x 4
    /// tasks give 128 test episodes, so that one subtask is about a third of an ISR point and
    /// the verdict does not hinge on a few houses; only the first `--train-trajectories` of the
    /// train split are prepared, so more scenes cost generation and evaluation time only).
    #[arg(long, default_value_t = 160, value_parser = crate::cmd::flags::steps)]
    pub scenes: usize,
    /// Tasks per scene.
    #[arg(long, default_value_t = 4, value_parser = crate::cmd::flags::steps)]
    pub tasks_per_scene: usize,
    /// Training trajectories prepared into samples (the first N of the train split; 0: all).
    /// Preparation (rendering, VAR-encoding the future views) costs about as much per
    /// trajectory as training on it, so the default keeps it to a few minutes.
    #[arg(long, default_value_t = 112, value_parser = crate::cmd::flags::count0)]
    pub train_trajectories: usize,
    /// Dataset seed (also the decoding and bootstrap seed).
    #[arg(long, default_value_t = 7)]
    pub seed: u64,
    /// House preset of the generated dataset: small (3-5 rooms), arena (one room, six distinct
    /// pieces of furniture), studio (3 rooms, large targets) or default.
    #[arg(long, default_value = "arena")]
    pub preset: String,
}

impl DataArgs {
    /// The plan these flags describe, with the V-CoT tokenizer `vqvae` (checked before
    /// anything is written).
    pub fn plan<'a>(&self, vqvae: &'a umcot::vcot::VqVaeEncoder) -> anyhow::Result<DataPlan<'a>> {
        Ok(DataPlan {
            scenes: self.scenes,
            tasks_per_scene: self.tasks_per_scene,
            seed: self.seed,
            preset: self.preset.parse().context("--preset")?,
            vqvae,
            train_trajectories: (self.train_trajectories > 0).then_some(self.train_trajectories),
        })
    }
}

/// What the quickstart and the ablation generate and prepare.
pub struct DataPlan<'a> {
    /// Scenes of the generated dataset.
    pub scenes: usize,
    /// Tasks per scene.
    pub tasks_per_scene: usize,
    /// Dataset and augmentation seed.
    pub seed: u64,
    /// House preset.
    pub preset: housesim::Preset,
    /// The VAR tokenizer for the V-CoT tokens (loaded before anything is written).
    pub vqvae: &'a umcot::vcot::VqVaeEncoder,
    /// Prepare only the first N training trajectories (`None`: all).
    pub train_trajectories: Option<usize>,
}

impl DataPlan<'_> {
    /// Generates the dataset into `data` and prepares its train split into `samples`, each
    /// unless already complete there.
    pub fn ensure(
        &self,
        data: &Path,
        samples: &Path,
        progress: bool,
        say: &dyn Fn(String),
    ) -> anyhow::Result<()> {
        ensure_dataset(
            data,
            self.scenes,
            self.tasks_per_scene,
            self.seed,
            self.preset,
            say,
        )?;
        ensure_samples(data, samples, self, None, progress, say)
    }
}

/// Generates the dataset (houses of `preset`, views of 112 px) into `data` unless it is there;
/// the dataset appears whole or not at all (written beside it, then renamed).
pub fn ensure_dataset(
    data: &Path,
    scenes: usize,
    tasks_per_scene: usize,
    seed: u64,
    preset: housesim::Preset,
    say: &dyn Fn(String),
) -> anyhow::Result<()> {
    if data.join("fantasyvln_sim.json").exists() {
        return Ok(());
    }
    say(format!(
        "generating {scenes} {} houses x {tasks_per_scene} tasks into {}",
        preset.name(),
        data.display()
    ));
    let opts = housesim::dataset::GenOptions {
        scenes,
        tasks_per_scene,
        seed,
        size: 112,
        preset,
    };
    durable::publish_dir(data, |tmp| {
        housesim::dataset::generate(tmp, &opts, &|_| {}).map(drop)
    })
}

/// Prepares the train split's UM-CoT samples (template annotator, `plan`'s VAR tokenizer, seed
/// and trajectory limit, 112-px images; V-CoT tokens of `scales`, or prepare's default) into `samples` unless a complete store is there; an interrupted run resumes.
pub fn ensure_samples(
    data: &Path,
    samples: &Path,
    plan: &DataPlan,
    scales: Option<umcot::vcot::VarScales>,
    progress: bool,
    say: &dyn Fn(String),
) -> anyhow::Result<()> {
    let done = umcot::SampleStore::open(samples)
        .map(|s| s.manifest().complete)
        .unwrap_or(false);
    if done {
        return Ok(());
    }
    let mut opts = umcot::prepare::PrepareOptions::new(data, Split::Train, samples);
    if let Some(s) = scales {
        opts.scales = s;
    }
    say(format!(
        "preparing UM-CoT samples (V-CoT scales {:?}) into {}",
        opts.scales.0,
        samples.display()
    ));
    opts.image_size = 112;
    opts.seed = plan.seed;
    opts.progress = progress;
    opts.limit = plan.train_trajectories;
    let annotator = umcot::annotate::template::TemplateAnnotator { seed: plan.seed };
    let rep = umcot::prepare::run(&opts, Some(&annotator), plan.vqvae)?;
    say(format!(
        "{} samples from {} trajectories",
        rep.samples, rep.trajectories
    ));
    Ok(())
}
