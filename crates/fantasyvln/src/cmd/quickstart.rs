//! `fantasyvln quickstart`: the whole pipeline on the embedded simulator in one command —
//! generate an arena dataset (160 one-room houses x 4 tasks), prepare UM-CoT samples of 112 of
//! its training trajectories (template annotator, the shipped domain VAR tokenizer), train the
//! `tiny` preset with cross-mode alignment (the CoT branches on every 4th iteration), and
//! evaluate `random`, `forward`, `oracle` and the trained policy on the 128 test episodes, each
//! ISR with its 95% bootstrap interval over episodes.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::Context;
use lhvln::eval::{evaluate, EvalOptions};
use lhvln::format::{Dataset, Split};
use lhvln::metrics::{compute_buckets, IsrMode};
use lhvln::results::ResultsWriter;
use lhvln::{Agent, Env, Episode};
use serde_json::json;
use umcot::navmodel::ModelSpec;
use umcot::policy::{PolicyAgent, PolicyOptions};
use umcot::train::{train, Alignment, DataConfig, RunOptions, TrainConfig, TrainSettings};

/// The domain VAR tokenizer shipped in the repository (trained on embedded-simulator views,
/// `assets/var_domain/`), built into the binary so that an installed `fantasyvln` has it
/// wherever it runs.
pub const DOMAIN_VQVAE: &[u8] = include_bytes!("../../../../assets/var_domain/vqvae.safetensors");

/// The name the built-in domain tokenizer goes by in messages and sample-store manifests.
pub const DOMAIN_VQVAE_NAME: &str = "built-in assets/var_domain/vqvae.safetensors";

/// The help text of the `--vqvae` flags that default to the built-in domain tokenizer.
pub const VQVAE_HELP: &str = "The VAR tokenizer for the V-CoT tokens (.pth or .safetensors); \
    default: the domain tokenizer built into this binary (assets/var_domain/vqvae.safetensors \
    of the source tree it was built from)";

/// The VAR tokenizer of `--vqvae` (VAR's full 10-scale schedule), or the built-in domain one
/// when the flag is absent.
pub fn vqvae_encoder(path: Option<&Path>) -> anyhow::Result<umcot::vcot::VqVaeEncoder> {
    let cpu = candle_core::Device::Cpu;
    match path {
        Some(p) => umcot::vcot::VqVaeEncoder::load(p, &cpu),
        None => umcot::vcot::VqVaeEncoder::from_safetensors_bytes(
            DOMAIN_VQVAE,
            Path::new(DOMAIN_VQVAE_NAME),
            &cpu,
            &umcot::vcot::VAR_PATCH_NUMS,
        ),
    }
}

/// The perception base shipped in the repository (`assets/perception_base/`: `fantasyvln
/// pretrain` on 1000 arena houses outside every dataset, its command and held-out scores in its
/// README), built into the binary file by file so that an installed `fantasyvln` has it.
pub const BUILTIN_BASE: [(&str, &[u8]); 5] = [
    (
        "adapter_config.json",
        include_bytes!("../../../../assets/perception_base/adapter_config.json"),
    ),
    (
        "adapter_model.safetensors",
        include_bytes!("../../../../assets/perception_base/adapter_model.safetensors"),
    ),
    (
        "base_config.json",
        include_bytes!("../../../../assets/perception_base/base_config.json"),
    ),
    (
        "nav_model.json",
        include_bytes!("../../../../assets/perception_base/nav_model.json"),
    ),
    (
        "tokenizer.json",
        include_bytes!("../../../../assets/perception_base/tokenizer.json"),
    ),
];

/// The help text of the `--base` flags.
pub const BASE_HELP: &str = "The base the policy is fine-tuned from: `none` (the random-init \
    tiny model), `builtin` (the perception base built into this binary, assets/perception_base/, \
    written to OUT/perception_base; navigation steps in 1000 other houses: 14.9 against \
    12.6 for `none` on the validation dataset, one run each, intervals overlapping, \
    docs/EXPERIMENTS.md) or a `fantasyvln pretrain` output (`P/base`)";

/// The `--base` value: `builtin` (the shipped perception base, written into
/// `out/perception_base` where the run's checkpoints find it), `none` (the random-init tiny
/// model) or a `fantasyvln pretrain` output directory (its `base/`, or one of its checkpoints'
/// `model/`).
pub fn base_adapter(value: &str, out: &Path) -> anyhow::Result<Option<PathBuf>> {
    match value {
        "none" => return Ok(None),
        "builtin" => return write_builtin_base(&out.join("perception_base")).map(Some),
        _ => {}
    }
    let dir = PathBuf::from(value);
    if !dir.join(umcot::navmodel::SPEC_FILE).exists() {
        anyhow::bail!(
            "--base {value}: not `builtin`, `none` or a `fantasyvln pretrain` base directory (no {})",
            umcot::navmodel::SPEC_FILE
        );
    }
    Ok(Some(dir))
}

/// Writes the built-in perception base into `dir` (each file atomically, and only where it
/// differs, so a rerun leaves a good copy alone and mends a damaged one).
pub fn write_builtin_base(dir: &Path) -> anyhow::Result<PathBuf> {
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    for (name, bytes) in BUILTIN_BASE {
        let path = dir.join(name);
        if std::fs::read(&path).ok().as_deref() != Some(bytes) {
            durable::write_atomic(&path, bytes)?;
        }
    }
    Ok(dir.to_path_buf())
}

/// Arguments of `fantasyvln quickstart`.
#[derive(clap::Args)]
pub struct Args {
    /// Output directory (dataset, samples, run, results); reused and resumed if present.
    #[arg(long, default_value = "out/quickstart")]
    out: PathBuf,
    /// Print one JSON object (`agents`, `train`) instead of the table.
    #[arg(long)]
    json: bool,
    #[command(flatten)]
    data: DataArgs,
    /// Training iterations (2000: chosen on a validation dataset, where 1000 left the stop
    /// decision unlearnt; docs/EXPERIMENTS.md).
    #[arg(long, default_value_t = 2000, value_parser = super::flags::steps)]
    steps: usize,
    #[arg(long, help = VQVAE_HELP)]
    vqvae: Option<PathBuf>,
    /// Alignment of the CoT branches: paper, mean or none.
    #[arg(long, default_value = "paper")]
    alignment: String,
    /// The CoT branches train on every k-th iteration, the non-CoT step alone in between
    /// (1: the paper's Algorithm 1 on every iteration; a four-mode iteration costs several
    /// non-CoT ones on a CPU).
    #[arg(long, default_value_t = 4)]
    cot_every: usize,
    /// Decoding temperature of the trained policy (0: arg-max).
    #[arg(long, default_value_t = 0.0)]
    temperature: f64,
    /// Added to the trained policy's `stop` logit when it decodes (0: plain arg-max, the
    /// paper's decoding).
    #[arg(long, default_value_t = STOP_BIAS, allow_hyphen_values = true)]
    stop_bias: f32,
    #[arg(long, default_value = "none", help = BASE_HELP)]
    base: String,
}

/// Parses an alignment name (`paper`, `mean`, `none`).
pub fn alignment(name: &str) -> anyhow::Result<Alignment> {
    Ok(match name {
        "paper" => Alignment::Paper,
        "mean" => Alignment::Mean,
        "none" => Alignment::None,
        other => anyhow::bail!("--alignment {other:?} is not one of paper, mean, none"),
    })
}

/// Runs `fantasyvln quickstart`.
pub fn run(args: Args) -> anyhow::Result<i32> {
    let t0 = Instant::now();
    let data = args.out.join("data");
    let say = |msg: String| {
        if !args.json {
            eprintln!("[{:>6.1}s] {msg}", t0.elapsed().as_secs_f64());
        }
    };

    // 1-2. Dataset and samples (every setting checked before anything is written).
    let vqvae = vqvae_encoder(args.vqvae.as_deref())?;
    let plan = args.data.plan(&vqvae)?;
    let options = policy_options(args.temperature, args.stop_bias, args.data.seed)?;
    let samples = args.out.join("samples");
    let mut cfg = quickstart_config(
        &samples,
        &args.out.join("run"),
        args.steps,
        alignment(&args.alignment)?,
        base_adapter(&args.base, &args.out)?,
    );
    cfg.train.cot_every = args.cot_every;
    cfg.validate()?;
    plan.ensure(&data, &samples, !args.json, &say)?;

    // 3. Training.
    say(format!(
        "training the tiny preset for {} iterations (alignment {})",
        args.steps, args.alignment
    ));
    let report = train(
        &cfg,
        RunOptions {
            resume: true,
            progress: !args.json,
            stop_after: None,
            allow_config_change: false,
        },
    )?;
    let model_dir = report
        .model_dir
        .clone()
        .context("training wrote no checkpoint")?;
    say(format!(
        "loss {:.3} -> {:.3}",
        report.initial_loss, report.final_loss
    ));

    // 4. Evaluation on the test split.
    let policy = Policy {
        model_dir: &model_dir,
        options,
    };
    let dataset = Dataset::open(&data)?;
    let episodes = dataset.episodes(Split::Test, false)?;
    let mut agents = BTreeMap::new();
    let mut table = Vec::new();
    let mut results = Vec::new();
    for name in ["random", "forward", "oracle", "fantasyvln"] {
        say(format!(
            "evaluating {name} on {} test episodes",
            episodes.len()
        ));
        let out = args.out.join(format!("results_{name}.jsonl"));
        let e = eval_agent(
            &data,
            &episodes,
            name,
            &policy,
            args.data.seed,
            &out,
            !args.json,
        )?;
        results.push(out);
        table.push((name, e.metrics, e.aps));
        agents.insert(name.to_string(), e.to_json()?);
    }
    let cot_updates = cot_updates(&report.metrics)?;
    if args.json {
        let out = json!({
            "agents": agents,
            "train": {
                "steps": report.steps,
                "initial_loss": report.initial_loss,
                "final_loss": report.final_loss,
                "cot_every": args.cot_every,
                "cot_updates": cot_updates,
            },
        });
        println!("{}", serde_json::to_string_pretty(&out)?);
    } else {
        print!("{}", metric_table(&table));
        for (name, v) in &agents {
            if let Some(ci) = v["ISR_ci"].as_array() {
                println!(
                    "{name:<24} ISR 95% interval over episodes: [{:.1}, {:.1}]",
                    100.0 * ci[0].as_f64().unwrap_or(f64::NAN),
                    100.0 * ci[1].as_f64().unwrap_or(f64::NAN)
                );
            }
        }
        println!(
            "CoT branches trained on {cot_updates} of {} iterations (every {})",
            report.steps, args.cot_every
        );
        println!(
            "train: {} iterations, loss {:.3} -> {:.3}; everything is under {} ({:.0} s)",
            report.steps,
            report.initial_loss,
            report.final_loss,
            args.out.display(),
            t0.elapsed().as_secs_f64()
        );
    }
    let summary = json!({ "agents": agents });
    let files = super::report::ReportFiles {
        runs: &[args.out.join("run")],
        results: &results,
        data: Some(&data),
        summary: Some((&summary, Path::new("the quickstart's agents"))),
    };
    super::report::report_at_end(&args.out, &files, "fantasyvln quickstart", args.json)?;
    Ok(0)
}

/// The generated dataset and its preparation: the quickstart's and the ablation's flags.
#[derive(clap::Args, Debug, Clone)]
pub struct DataArgs {
    /// Scenes of the generated dataset (70/10/20 train/val/test by scene id: 160 scenes x 4
    /// tasks give 128 test episodes, so that one subtask is about a third of an ISR point and
    /// the verdict does not hinge on a few houses; only the first `--train-trajectories` of the
    /// train split are prepared, so more scenes cost generation and evaluation time only).
    #[arg(long, default_value_t = 160, value_parser = super::flags::steps)]
    pub scenes: usize,
    /// Tasks per scene.
    #[arg(long, default_value_t = 4, value_parser = super::flags::steps)]
    pub tasks_per_scene: usize,
    /// Training trajectories prepared into samples (the first N of the train split; 0: all).
    /// Preparation (rendering, VAR-encoding the future views) costs about as much per
    /// trajectory as training on it, so the default keeps it to a few minutes.
    #[arg(long, default_value_t = 112, value_parser = super::flags::count0)]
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

/// The quickstart's and the ablation's `--stop-bias` default.
pub const STOP_BIAS: f32 = 0.0;

/// The policy's decoding settings from `--temperature` (checked: finite, >= 0), `--stop-bias`
/// (finite) and the seed.
pub fn policy_options(
    temperature: f64,
    stop_bias: f32,
    seed: u64,
) -> anyhow::Result<PolicyOptions> {
    let opts = PolicyOptions {
        temperature,
        stop_bias,
        seed,
        ..PolicyOptions::default()
    };
    opts.validate().context("--temperature / --stop-bias")?;
    Ok(opts)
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
    let parent = data.parent().unwrap_or(Path::new("."));
    std::fs::create_dir_all(parent).with_context(|| format!("creating {}", parent.display()))?;
    let tmp = parent.join(".data.tmp");
    let _ = std::fs::remove_dir_all(&tmp);
    housesim::dataset::generate(&tmp, &opts, &|_| {})?;
    // Every file on disk before the rename publishes the folder (as for checkpoints).
    durable::sync_tree(&tmp)?;
    std::fs::rename(&tmp, data)
        .with_context(|| format!("moving the dataset into {}", data.display()))?;
    Ok(())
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

/// The metric table of the agents (percentages, NE in metres, APS), one line per agent.
pub fn metric_table<S: AsRef<str>>(rows: &[(S, lhvln::BucketMetrics, f64)]) -> String {
    let mut out = format!(
        "{:<24} {:>6} {:>6} {:>6} {:>6} {:>6} {:>6} {:>6} {:>7} {:>9}\n",
        "agent", "SR", "ISR", "CSR", "CGT", "TAR", "OSR", "SPL", "NE(m)", "APS"
    );
    for (name, m, aps) in rows {
        out.push_str(&format!(
            "{:<24} {:>6.1} {:>6.1} {:>6.1} {:>6.1} {:>6.1} {:>6.1} {:>6.1} {:>7.2} {:>9.1}\n",
            name.as_ref(),
            100.0 * m.sr,
            100.0 * m.isr,
            100.0 * m.csr,
            100.0 * m.cgt,
            100.0 * m.tar,
            100.0 * m.osr,
            100.0 * m.spl,
            m.ne,
            aps
        ));
    }
    out
}

/// The quickstart's training config: the `tiny` preset on 56-pixel views (from the domain base
/// `base`, or random init), all four modes.
pub fn quickstart_config(
    samples: &Path,
    out: &Path,
    steps: usize,
    alignment: Alignment,
    base: Option<PathBuf>,
) -> TrainConfig {
    TrainConfig {
        model: ModelSpec {
            image_side: 56,
            base_adapter: base,
            ..ModelSpec::tiny(0)
        },
        data: DataConfig {
            samples: samples.to_path_buf(),
            modes: umcot::Mode::ALL
                .iter()
                .map(|m| m.name().to_string())
                .collect(),
        },
        train: TrainSettings {
            out: out.to_path_buf(),
            steps,
            batch_size: 8,
            grad_accum: 1,
            lr: 2e-3,
            weight_decay: 0.1,
            warmup_ratio: 0.05,
            max_grad_norm: 1.0,
            alignment,
            cot_every: 1,
            seed: 0,
            checkpoint_every: 100,
            keep_checkpoints: 2,
            device: "cpu".into(),
            ..TrainSettings::default()
        },
    }
}

/// The trained policy an evaluation runs: its checkpoint and decoding settings.
pub struct Policy<'a> {
    /// The checkpoint (a run's `checkpoints/step-N` or its `model` directory).
    pub model_dir: &'a Path,
    /// Mode, temperature, seed.
    pub options: PolicyOptions,
}

/// One agent's evaluation: the `result` bucket, APS and the ISR interval.
pub struct AgentEval {
    /// The metrics of every long-horizon episode.
    pub metrics: lhvln::BucketMetrics,
    /// Actions per second of the agent's calls.
    pub aps: f64,
    /// 95% percentile-bootstrap interval of ISR over episodes (seeded).
    pub isr_ci: [f64; 2],
}

impl AgentEval {
    /// The metrics as JSON with `APS` and `ISR_ci` added.
    pub fn to_json(&self) -> anyhow::Result<serde_json::Value> {
        let mut v = serde_json::to_value(self.metrics)?;
        v["APS"] = json!(self.aps);
        v["ISR_ci"] = json!(self.isr_ci);
        Ok(v)
    }
}

/// Iterations of a run's `metrics.jsonl` that trained a CoT branch.
pub fn cot_updates(metrics: &Path) -> anyhow::Result<usize> {
    Ok(umcot::train::plots::read_metrics(metrics)?
        .iter()
        .filter(|r| r.modes.keys().any(|k| k != "non_cot"))
        .count())
}

/// Evaluates one agent on `episodes` (`fantasyvln` is `policy`); returns the `result` bucket,
/// the APS and the ISR interval (bootstrap seeded by `seed`).
pub fn eval_agent(
    data: &Path,
    episodes: &[Episode],
    name: &str,
    policy: &Policy,
    seed: u64,
    out: &Path,
    progress: bool,
) -> anyhow::Result<AgentEval> {
    let make_env = |ep: &Episode| -> anyhow::Result<Box<dyn Env>> {
        Ok(Box::new(housesim::HouseEnv::for_scene(data, &ep.scene)?))
    };
    let make_agent = || -> anyhow::Result<Box<dyn Agent>> {
        if name == "fantasyvln" {
            Ok(Box::new(PolicyAgent::load(
                policy.model_dir,
                policy.options,
            )?))
        } else {
            lhvln::agents::make_agent(name, seed)
        }
    };
    // Staged: a run that fails leaves an earlier `out` as it was.
    let writer = std::sync::Mutex::new(ResultsWriter::create_staged(out)?);
    let bar = indicatif::ProgressBar::new(episodes.len() as u64);
    if !progress {
        bar.set_draw_target(indicatif::ProgressDrawTarget::hidden());
    }
    let jobs = if name == "fantasyvln" {
        1
    } else {
        rayon::current_num_threads()
    };
    let summary = evaluate(
        episodes,
        &make_env,
        &make_agent,
        &EvalOptions::default(),
        jobs,
        Some(&bar),
        &|r| writer.lock().unwrap_or_else(|e| e.into_inner()).append(r),
    )?;
    bar.finish_and_clear();
    writer
        .into_inner()
        .unwrap_or_else(|e| e.into_inner())
        .commit()?;
    let buckets = compute_buckets(&summary.records, IsrMode::Micro);
    let m = buckets
        .get("result")
        .cloned()
        .context("no LH episode in the test split")?;
    Ok(AgentEval {
        metrics: m,
        aps: summary.aps(),
        isr_ci: lhvln::interval::isr_interval(&summary.records, IsrMode::Micro, seed),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use umcot::vcot::FutureEncoder;

    /// `--base builtin` writes the shipped files, a rerun mends a damaged copy, and the result
    /// is a base the tiny policy builds on.
    #[test]
    fn the_built_in_base_is_written_mended_and_usable() -> anyhow::Result<()> {
        let tmp = tempfile::tempdir()?;
        let dir = base_adapter("builtin", tmp.path())?.expect("a base");
        assert_eq!(dir, tmp.path().join("perception_base"));
        let asset = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../assets/perception_base");
        for (name, bytes) in BUILTIN_BASE {
            assert_eq!(
                std::fs::read(dir.join(name))?,
                std::fs::read(asset.join(name))?,
                "{name}"
            );
            assert_eq!(std::fs::read(dir.join(name))?, bytes, "{name}");
        }
        std::fs::write(dir.join("nav_model.json"), b"{")?;
        base_adapter("builtin", tmp.path())?;
        let spec = BUILTIN_BASE
            .iter()
            .find(|(name, _)| *name == "nav_model.json");
        assert_eq!(
            std::fs::read(dir.join("nav_model.json"))?,
            spec.expect("listed").1
        );
        let cfg = quickstart_config(
            &tmp.path().join("s"),
            &tmp.path().join("r"),
            1,
            Alignment::Paper,
            Some(dir),
        );
        umcot::navmodel::NavModel::new(&cfg.model, &candle_core::Device::Cpu)?;
        assert!(base_adapter("nowhere", tmp.path()).is_err());
        assert_eq!(base_adapter("none", tmp.path())?, None);
        Ok(())
    }

    #[test]
    fn the_built_in_domain_tokenizer_is_the_shipped_asset() {
        let built_in = vqvae_encoder(None).unwrap();
        let asset =
            Path::new(env!("CARGO_MANIFEST_DIR")).join("../../assets/var_domain/vqvae.safetensors");
        let file = vqvae_encoder(Some(&asset)).unwrap();
        let hash = |e: &umcot::vcot::VqVaeEncoder| {
            let d = e.describe();
            d[d.find("sha256 ").expect("a hash") + 7..].to_string()
        };
        assert!(
            built_in.describe().starts_with(DOMAIN_VQVAE_NAME),
            "{}",
            built_in.describe()
        );
        assert_eq!(hash(&built_in), hash(&file));
        assert_eq!(built_in.image_size(), file.image_size());
        let Err(e) = vqvae_encoder(Some(Path::new("/no/such/vqvae.pth"))) else {
            panic!("a missing --vqvae file loads");
        };
        let e = format!("{e:#}");
        assert!(e.contains("/no/such/vqvae.pth"), "{e}");
    }
}
