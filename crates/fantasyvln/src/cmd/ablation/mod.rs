//! `fantasyvln ablation`: the paper's questions on the embedded benchmark, as one resumable
//! command over several training seeds.
//!
//! - Table 3 (modes): non-CoT only; non-CoT + T-CoT; non-CoT + V-CoT; non-CoT + MM-CoT; all
//!   four — alignment `paper`, decoded non-CoT.
//! - Table 4 (coupling): all four modes with alignment `paper` / `none` / `mean`.
//! - Table 5 (implicit vs explicit): each seed's all-four `paper` checkpoint decoded non-CoT,
//!   T-CoT, V-CoT and MM-CoT (no extra training), every row on the same first
//!   `--cot-episodes` test episodes.
//! - VAR scales: all four modes, `paper`, V-CoT tokens of scales 1..k (one sample store per k).
//!
//! A training run is one variant and one seed under `DIR/runs/<variant>/seed-<s>/`; a run shared
//! by several tables is trained once. A run is finished when its `train_done.json` is there
//! (written atomically after the last checkpoint), an evaluation when its `eval_*.json` is;
//! anything else is resumed or redone by the same command. `DIR/ablation.json`,
//! `DIR/ablation.md` and `DIR/plots/*.png` are written at the end, then the HTML report.
//!
//! The files: `plan` (the variants, the tables' rows and the training budget), `runs` (training
//! and evaluating one run, each skipped when its result is there) and `summary` (the tables in
//! Markdown and JSON, the orderings and the plots); this one holds the arguments and the command.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::Context;
use lhvln::format::{Dataset, Split};
use serde_json::{json, Value};
use umcot::policy::PolicyOptions;
use umcot::train::TrainConfig;
use umcot::vcot::VAR_PATCH_NUMS;
use umcot::Mode;

use super::quickstart::{
    base_adapter, ensure_base, quickstart_config, vqvae_encoder, DecodingArgs, Policy, RanksArgs,
    BASE_HELP, VQVAE_HELP,
};
use plan::{alignment_name, iterations, mode_names, passes, plan, Variant, TABLE_IDS};
use runs::{decoding_tag, ensure_eval, ensure_trained, ensure_var_samples, eval_stem, EvalAt};

mod plan;
mod runs;
mod summary;

/// How the variants share the training budget.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum Budget {
    /// Every variant gets the sample-passes of a four-mode run of `--steps` iterations (one
    /// sample in one mode, forward and backward, is one pass): a variant with fewer modes runs
    /// more iterations.
    EqualPasses,
    /// Every variant runs `--steps` iterations (fewer modes: fewer sample-passes).
    EqualIterations,
}

impl Budget {
    fn name(self) -> &'static str {
        match self {
            Budget::EqualPasses => "equal-passes",
            Budget::EqualIterations => "equal-iterations",
        }
    }
}

/// Arguments of `fantasyvln ablation`.
#[derive(clap::Args)]
pub struct Args {
    /// Output directory (dataset, sample stores, one run per variant and seed, results,
    /// tables); resumed if present.
    #[arg(long, default_value = "out/ablation")]
    out: PathBuf,
    /// Experiment families, comma-separated: 3 (modes), 4 (coupling), 5 (implicit vs explicit
    /// decoding), var (VAR scales).
    #[arg(long, value_delimiter = ',', default_value = "3,4,5,var")]
    tables: Vec<String>,
    /// Training seeds (each sets `train.seed` and the model seed; the dataset stays `--seed`).
    #[arg(long, value_delimiter = ',', default_value = "0,1,2")]
    seeds: Vec<u64>,
    #[command(flatten)]
    data: super::quickstart::DataArgs,
    /// Training iterations of a four-mode variant: the budget every variant gets (see
    /// `--budget`); the quickstart's 2000 by default.
    #[arg(long, default_value_t = 2000, value_parser = super::flags::steps)]
    steps: usize,
    /// How variants with fewer modes spend the budget: equal-passes (more iterations, the same
    /// sample-passes as a four-mode run) or equal-iterations.
    #[arg(long, value_enum, default_value = "equal-passes")]
    budget: Budget,
    /// The CoT branches train on every k-th iteration (1: the paper; the quickstart's 4 by
    /// default, so that a four-mode run costs what the quickstart's does).
    #[arg(long, default_value_t = 4, value_parser = super::flags::steps)]
    cot_every: usize,
    /// Test episodes evaluated (in dataset order; 0: all).
    #[arg(long, default_value_t = 0, value_parser = super::flags::count0)]
    episodes: usize,
    /// Table 5 decodes explicit CoT, tens of times slower than non-CoT: all its rows (the
    /// implicit one too) are evaluated on the first N test episodes (0: all).
    #[arg(long, default_value_t = 8, value_parser = super::flags::count0)]
    cot_episodes: usize,
    /// Token budget of one explicit CoT answer in Table 5 (reasoning + actions).
    #[arg(long, default_value_t = 768, value_parser = super::flags::count)]
    max_cot_tokens: usize,
    /// The VAR family's k values: V-CoT tokens of scales 1..k (k in 1..=10).
    #[arg(long, value_delimiter = ',', default_value = "2,4,6")]
    var_k: Vec<usize>,
    #[arg(long, help = VQVAE_HELP)]
    vqvae: Option<PathBuf>,
    #[command(flatten)]
    decoding: DecodingArgs,
    #[command(flatten)]
    ranks: RanksArgs,
    #[arg(long, default_value = "builtin", help = BASE_HELP)]
    base: String,
    /// Iterations between checkpoints of a run (where an interrupted run resumes from).
    #[arg(long, default_value_t = 100, value_parser = super::flags::period)]
    checkpoint_every: usize,
    /// Stop the first run that reaches this many iterations in this process, as if the
    /// process were killed there (for tests of the resume); rerun the command to continue.
    #[arg(long, value_parser = super::flags::count)]
    stop_after: Option<usize>,
}

/// Runs `fantasyvln ablation`.
pub fn run(mut args: Args) -> anyhow::Result<i32> {
    // Absolute, so that the run's config (the base's folder above all) and so its checkpoints
    // name the same files from any working directory.
    args.out =
        std::path::absolute(&args.out).with_context(|| format!("--out {}", args.out.display()))?;
    let t0 = Instant::now();
    let say = |msg: String| eprintln!("[{:>7.1}s] {msg}", t0.elapsed().as_secs_f64());

    // Every setting checked before anything is written.
    for t in &args.tables {
        anyhow::ensure!(
            TABLE_IDS.contains(&t.as_str()),
            "--tables {t:?} is not one of 3, 4, 5, var"
        );
    }
    anyhow::ensure!(!args.tables.is_empty(), "--tables is empty");
    anyhow::ensure!(!args.seeds.is_empty(), "--seeds is empty");
    let seeds = args.seeds.clone();
    let mut seen = std::collections::BTreeSet::new();
    anyhow::ensure!(
        seeds.iter().all(|s| seen.insert(*s)),
        "--seeds {:?} repeats a seed",
        args.seeds
    );
    for &k in &args.var_k {
        anyhow::ensure!(
            (1..=VAR_PATCH_NUMS.len()).contains(&k),
            "--var-k {k} is out of range (1..={})",
            VAR_PATCH_NUMS.len()
        );
    }
    let mut var_k = args.var_k.clone();
    var_k.sort_unstable();
    var_k.dedup();
    let (variants, tables) = plan(&args.tables, &var_k);
    let vqvae = vqvae_encoder(args.vqvae.as_deref())?;
    let data_plan = args.data.plan(&vqvae)?;
    let options = args.decoding.options(args.data.seed)?;
    let base = base_adapter(&args.base, &args.out)?;
    let store_of = |v: &Variant| match v.var_k {
        None => args.out.join("samples"),
        Some(k) => args.out.join(format!("samples_var1-{k}")),
    };
    let config = |v: &Variant, seed: u64| -> anyhow::Result<TrainConfig> {
        let steps = iterations(args.budget, v.modes.len(), args.steps, args.cot_every);
        let dir = args
            .out
            .join("runs")
            .join(&v.name)
            .join(format!("seed-{seed}"));
        let mut cfg = quickstart_config(&store_of(v), &dir, steps, v.alignment, base.clone());
        cfg.data.modes = mode_names(&v.modes).iter().map(|m| m.to_string()).collect();
        cfg.train.cot_every = args.cot_every;
        cfg.train.seed = seed;
        cfg.model.seed = seed;
        cfg.train.checkpoint_every = args.checkpoint_every;
        args.ranks.apply(&mut cfg)?;
        cfg.validate()
            .with_context(|| format!("variant {} seed {seed}", v.name))?;
        Ok(cfg)
    };
    for v in &variants {
        config(v, seeds[0])?;
    }

    let _lock = durable::OutputLock::dir(&args.out, "ablation")?;
    ensure_base(&args.base, &args.out)?;
    let data = args.out.join("data");
    data_plan.ensure(&data, &args.out.join("samples"), true, &say)?;
    for v in &variants {
        if let Some(k) = v.var_k {
            ensure_var_samples(&data, &store_of(v), &data_plan, k, &say)?;
        }
    }
    let dataset = Dataset::open(&data)?;
    let mut episodes = dataset.episodes(Split::Test, false)?;
    if args.episodes > 0 {
        episodes.truncate(args.episodes);
    }
    let n_full = episodes.len();
    let n_cot = if args.cot_episodes == 0 {
        n_full
    } else {
        args.cot_episodes.min(n_full)
    };

    // The baselines, once.
    let mut baselines = serde_json::Map::new();
    let mut table = Vec::new();
    let mut results = Vec::new();
    let mut report_summary = Vec::new();
    for name in ["random", "forward", "oracle"] {
        let dir = args.out.join("baselines");
        let res = dir.join(format!("results_{name}.jsonl"));
        let policy = Policy {
            model_dir: &args.out,
            options,
        };
        let summary = dir.join(format!("eval_{name}.json"));
        let at = EvalAt {
            results: &res,
            summary: &summary,
        };
        let e = ensure_eval(&data, &episodes, name, &policy, args.data.seed, at, &|| {
            say(format!(
                "evaluating {name} on {} test episodes",
                episodes.len()
            ))
        })?;
        let m: lhvln::BucketMetrics = serde_json::from_value(e["test"].clone())?;
        table.push((name.to_string(), m, e["APS"].as_f64().unwrap_or(f64::NAN)));
        report_summary.push(json!({"variant": name, "test": e["test"], "APS": e["APS"]}));
        results.push(res);
        baselines.insert(name.into(), e["test"].clone());
    }

    // Every run and its evaluations, seed by seed.
    let mut runs: Vec<Value> = Vec::new();
    let mut report_runs = Vec::new();
    for &seed in &seeds {
        for v in &variants {
            let cfg = config(v, seed)?;
            let what = format!(
                "training {} seed {seed} ({}; {} iterations)",
                v.name, v.what, cfg.train.steps
            );
            let Some(done) = ensure_trained(&cfg, &args.ranks, args.stop_after, &what, &say)?
            else {
                say(format!(
                    "stopped {} seed {seed} after --stop-after {} iterations; rerun the same command to continue",
                    v.name,
                    args.stop_after.unwrap_or(0)
                ));
                return Ok(0);
            };
            let trained = PathBuf::from(done["model_dir"].as_str().context("model_dir")?);
            let model_dir = args
                .decoding
                .policy_dir(&trained, &args.decoding.wise_dir(&cfg.train.out))?;
            let mut evals: Vec<(Mode, usize)> = Vec::new();
            for r in tables.iter().flat_map(|t| &t.rows) {
                let n = if r.cot_subset { n_cot } else { n_full };
                if r.variant == v.name && !evals.contains(&(r.decode, n)) {
                    evals.push((r.decode, n));
                }
            }
            for (decode, n) in evals {
                let policy = Policy {
                    model_dir: &model_dir,
                    options: PolicyOptions {
                        mode: decode,
                        max_cot_tokens: args.max_cot_tokens,
                        ..options
                    },
                };
                let stem = eval_stem(&v.name, seed, &policy.options, args.decoding.wise, n);
                let what = format!(
                    "evaluating {} seed {seed}, decoded {}, on {n} test episodes",
                    v.name,
                    decode.name()
                );
                let res = cfg.train.out.join(format!("results_{stem}.jsonl"));
                let summary = cfg.train.out.join(format!(
                    "eval_{}_{n}ep{}.json",
                    decode.name(),
                    decoding_tag(&policy.options, args.decoding.wise)
                ));
                let at = EvalAt {
                    results: &res,
                    summary: &summary,
                };
                let e = ensure_eval(
                    &data,
                    &episodes[..n],
                    "fantasyvln",
                    &policy,
                    args.data.seed,
                    at,
                    &|| say(what.clone()),
                )?;
                if seed == seeds[0] {
                    results.push(res.clone());
                    report_summary
                        .push(json!({"variant": stem, "test": e["test"], "APS": e["APS"]}));
                }
                runs.push(json!({
                    "variant": v.name,
                    "seed": seed,
                    "decode": decode.name(),
                    "episodes": n,
                    "modes": mode_names(&v.modes),
                    "alignment": alignment_name(v.alignment),
                    "var_scales": v.var_k.map(|k| (1..=k).collect::<Vec<_>>()).unwrap_or(vec![4]),
                    "iterations": cfg.train.steps,
                    "sample_passes": cfg.train.batch_size * args.ranks.ranks * passes(v.modes.len(), cfg.train.steps, args.cot_every),
                    "run_dir": cfg.train.out,
                    "results": res,
                    "train": {
                        "initial_loss": done["initial_loss"],
                        "final_loss": done["final_loss"],
                        "cot_updates": done["cot_updates"],
                        "non_cot_action_acc_last10": done["non_cot_action_acc_last10"],
                        "align_kl_last10": done["align_kl_last10"],
                        "train_seconds": done["train_seconds"],
                    },
                    "test": e["test"],
                    "subtasks": e["subtasks"],
                }));
            }
            if seed == seeds[0] {
                report_runs.push(cfg.train.out.clone());
            }
        }
    }

    let outcome = summary::Outcome {
        seeds: &seeds,
        var_k: &var_k,
        tables: &tables,
        n_full,
        n_cot,
        baseline_rows: &table,
        baselines: &baselines,
        runs: &runs,
        variants: &report_summary,
    };
    let (md, out) = summary::write_summary(&args, &outcome)?;
    print!("{md}");
    say(format!("wrote {}", args.out.join("ablation.md").display()));
    let summary = json!({ "variants": out["variants"] });
    let files = super::report::ReportFiles {
        runs: &report_runs,
        results: &results,
        data: Some(&data),
        summary: Some((&summary, &args.out.join("ablation.json"))),
    };
    super::report::report_at_end(&args.out, &files, "fantasyvln ablation", false)?;
    Ok(0)
}
