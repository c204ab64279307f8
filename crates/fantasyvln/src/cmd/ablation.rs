//! `fantasyvln ablation`: the paper's Table 3 questions on the embedded benchmark — does training
//! with the CoT modes help the non-CoT policy, and does the cross-mode alignment — as one
//! resumable command. Every variant trains the `tiny` preset with the quickstart's settings on the
//! same samples and is evaluated on the same test episodes, beside the random, forward and oracle
//! baselines; the table goes to `DIR/ablation.md` and `DIR/ablation.json`.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::Context;
use lhvln::format::{Dataset, Split};
use serde_json::json;
use umcot::train::plots::read_metrics;
use umcot::train::{train, Alignment, RunOptions};

use super::quickstart::{
    base_adapter, eval_agent, metric_table, policy_options, quickstart_config, vqvae_encoder,
    DataPlan, Policy, VQVAE_HELP,
};

/// Arguments of `fantasyvln ablation`.
#[derive(clap::Args)]
pub struct Args {
    /// Output directory (dataset, samples, one run per variant, results); resumed if present.
    #[arg(long, default_value = "out/ablation")]
    out: PathBuf,
    /// Scenes of the generated dataset (70/10/20 train/val/test by scene id).
    #[arg(long, default_value_t = 24)]
    scenes: usize,
    /// Tasks per scene.
    #[arg(long, default_value_t = 4)]
    tasks_per_scene: usize,
    /// Dataset seed.
    #[arg(long, default_value_t = 7)]
    seed: u64,
    /// Training iterations per variant.
    #[arg(long, default_value_t = 150)]
    steps: usize,
    /// Test episodes evaluated (in dataset order; 0: all).
    #[arg(long, default_value_t = 12)]
    episodes: usize,
    /// Variants to run, comma-separated (default: all): non_cot_only, paper, none, mean.
    #[arg(long, value_delimiter = ',')]
    only: Vec<String>,
    #[arg(long, help = VQVAE_HELP)]
    vqvae: Option<PathBuf>,
    /// House preset of the generated dataset: small, arena, studio or default.
    #[arg(long, default_value = "small")]
    preset: String,
    /// The CoT branches train on every k-th iteration (1: the paper).
    #[arg(long, default_value_t = 1)]
    cot_every: usize,
    /// Decoding temperature of the trained policies (0: arg-max).
    #[arg(long, default_value_t = 0.0)]
    temperature: f64,
    /// The base every variant is fine-tuned from: `none` (random init) or a `fantasyvln
    /// pretrain` output (`P/base`).
    #[arg(long, default_value = "none")]
    base: String,
}

/// One row of the ablation: which modes, which coupling.
struct Variant {
    name: &'static str,
    what: &'static str,
    modes: &'static [&'static str],
    alignment: Alignment,
}

const ALL_MODES: &[&str] = &["non_cot", "t_cot", "v_cot", "mm_cot"];

const VARIANTS: &[Variant] = &[
    Variant {
        name: "non_cot_only",
        what: "non-CoT only",
        modes: &["non_cot"],
        alignment: Alignment::Paper,
    },
    Variant {
        name: "paper",
        what: "4 modes, aligned (paper, Algorithm 1)",
        modes: ALL_MODES,
        alignment: Alignment::Paper,
    },
    Variant {
        name: "none",
        what: "4 modes, two steps, no alignment",
        modes: ALL_MODES,
        alignment: Alignment::None,
    },
    Variant {
        name: "mean",
        what: "4 modes, mean loss (official release)",
        modes: ALL_MODES,
        alignment: Alignment::Mean,
    },
];

/// Mean of the last `n` values (or of all when fewer).
fn tail_mean(xs: &[f64], n: usize) -> Option<f64> {
    let t = &xs[xs.len().saturating_sub(n)..];
    (!t.is_empty()).then(|| t.iter().sum::<f64>() / t.len() as f64)
}

/// Runs `fantasyvln ablation`.
pub fn run(args: Args) -> anyhow::Result<i32> {
    let t0 = Instant::now();
    let say = |msg: String| eprintln!("[{:>7.1}s] {msg}", t0.elapsed().as_secs_f64());
    for name in &args.only {
        anyhow::ensure!(
            VARIANTS.iter().any(|v| v.name == name),
            "--only {name:?} is not one of non_cot_only, paper, none, mean"
        );
    }
    let plan = DataPlan {
        scenes: args.scenes,
        tasks_per_scene: args.tasks_per_scene,
        seed: args.seed,
        preset: args.preset.parse().context("--preset")?,
        vqvae: &vqvae_encoder(args.vqvae.as_deref())?,
        train_trajectories: None,
    };
    let options = policy_options(args.temperature, args.seed)?;
    let base = base_adapter(&args.base)?;
    let _lock = durable::OutputLock::dir(&args.out, "ablation")?;
    let data = args.out.join("data");
    let samples = args.out.join("samples");
    plan.ensure(&data, &samples, true, &say)?;

    let dataset = Dataset::open(&data)?;
    let mut episodes = dataset.episodes(Split::Test, false)?;
    if args.episodes > 0 {
        episodes.truncate(args.episodes);
    }
    let mut table = Vec::new();
    let mut rows = Vec::new();
    let (mut results, mut runs) = (Vec::new(), Vec::new());
    for name in ["random", "forward", "oracle"] {
        let out = args.out.join(format!("results_{name}.jsonl"));
        results.push(out.clone());
        let baseline = Policy {
            model_dir: &args.out,
            options,
        };
        let e = eval_agent(&data, &episodes, name, &baseline, args.seed, &out, true)?;
        table.push((name.to_string(), e.metrics, e.aps));
    }
    for v in VARIANTS
        .iter()
        .filter(|v| args.only.is_empty() || args.only.iter().any(|o| o == v.name))
    {
        let mut cfg = quickstart_config(
            &samples,
            &args.out.join(format!("run_{}", v.name)),
            args.steps,
            v.alignment,
            base.clone(),
        );
        cfg.data.modes = v.modes.iter().map(|m| m.to_string()).collect();
        cfg.train.cot_every = args.cot_every;
        cfg.validate()?;
        say(format!("training {} ({})", v.name, v.what));
        let report = train(
            &cfg,
            RunOptions {
                resume: true,
                progress: true,
                stop_after: None,
                allow_config_change: false,
            },
        )?;
        let model_dir = report.model_dir.clone().context("no checkpoint written")?;
        let recs = read_metrics(&report.metrics)?;
        let acc: Vec<f64> = recs
            .iter()
            .filter_map(|r| r.modes.get("non_cot").map(|s| s.action_acc))
            .collect();
        let kl: Vec<f64> = recs.iter().filter_map(|r| r.align_kl).collect();
        let secs: f64 = recs
            .iter()
            .map(|r| (cfg.train.batch_size * cfg.train.grad_accum) as f64 / r.samples_per_s)
            .sum();
        say(format!(
            "evaluating {} on {} test episodes",
            v.name,
            episodes.len()
        ));
        let out = args.out.join(format!("results_{}.jsonl", v.name));
        results.push(out.clone());
        runs.push(cfg.train.out.clone());
        let policy = Policy {
            model_dir: &model_dir,
            options,
        };
        let e = eval_agent(
            &data,
            &episodes,
            "fantasyvln",
            &policy,
            args.seed,
            &out,
            true,
        )?;
        rows.push(json!({
            "variant": v.name,
            "description": v.what,
            "modes": v.modes,
            "alignment": cfg.train.alignment,
            "steps": report.steps,
            "initial_loss": report.initial_loss,
            "final_loss": report.final_loss,
            "non_cot_action_acc_last10": tail_mean(&acc, 10),
            "align_kl_last10": tail_mean(&kl, 10),
            "train_seconds": secs,
            "test": e.to_json()?,
            "APS": e.aps,
        }));
        table.push((format!("fantasyvln:{}", v.name), e.metrics, e.aps));
    }

    // The two tables: training figures per variant, then the test metrics of every agent.
    let mut md = String::from(
        "| variant | modes / coupling | final loss | non-CoT action acc (last 10) | KL to non-CoT targets (last 10) | train s |\n|---|---|---|---|---|---|\n",
    );
    for r in &rows {
        let show = |k: &str, sci: bool| match r[k].as_f64() {
            Some(x) if sci => format!("{x:.2e}"),
            Some(x) => format!("{x:.3}"),
            None => "–".into(),
        };
        let f = |k: &str| show(k, false);
        md.push_str(&format!(
            "| {} | {} | {} | {} | {} | {:.0} |\n",
            r["variant"].as_str().unwrap_or(""),
            r["description"].as_str().unwrap_or(""),
            f("final_loss"),
            f("non_cot_action_acc_last10"),
            show("align_kl_last10", true),
            r["train_seconds"].as_f64().unwrap_or(f64::NAN)
        ));
    }
    let metrics = metric_table(&table);
    md.push_str(&format!(
        "\nTest split, {} episodes ({} scenes x {} tasks, seed {}, {} iterations per variant):\n\n```\n{metrics}```\n",
        episodes.len(),
        args.scenes,
        args.tasks_per_scene,
        args.seed,
        args.steps
    ));
    umcot::store::write_atomic(&args.out.join("ablation.md"), md.as_bytes())?;
    umcot::store::write_atomic(
        &args.out.join("ablation.json"),
        serde_json::to_string_pretty(&json!({ "variants": rows }))?.as_bytes(),
    )?;
    print!("{md}");
    say(format!("wrote {}", args.out.join("ablation.md").display()));
    let summary = json!({ "variants": rows });
    let files = super::report::ReportFiles {
        runs: &runs,
        results: &results,
        data: Some(&data),
        summary: Some((&summary, &args.out.join("ablation.json"))),
    };
    super::report::report_at_end(&args.out, &files, "fantasyvln ablation", false)?;
    Ok(0)
}
