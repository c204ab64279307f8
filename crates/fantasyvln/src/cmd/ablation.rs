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

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::Context;
use lhvln::format::{Dataset, Split};
use lhvln::Episode;
use serde_json::{json, Value};
use umcot::policy::PolicyOptions;
use umcot::train::plots::read_metrics;
use umcot::train::{train, Alignment, RunOptions, TrainConfig};
use umcot::vcot::{VarScales, VAR_PATCH_NUMS};
use umcot::Mode;

use super::ablation_stats::{pooled_isr, verdict, SeedStats};
use super::quickstart::{
    base_adapter, eval_agent, metric_table, policy_options, quickstart_config, vqvae_encoder,
    DataPlan, Policy, BASE_HELP, VQVAE_HELP,
};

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
    /// Decoding temperature of the trained policies (0: arg-max).
    #[arg(long, default_value_t = 0.0, value_parser = super::flags::non_negative)]
    temperature: f64,
    /// Added to the trained policies' `stop` logit when they decode (0: plain arg-max).
    #[arg(long, default_value_t = super::quickstart::STOP_BIAS, allow_hyphen_values = true)]
    stop_bias: f32,
    #[arg(long, default_value = "none", help = BASE_HELP)]
    base: String,
    /// Iterations between checkpoints of a run (where an interrupted run resumes from).
    #[arg(long, default_value_t = 100, value_parser = super::flags::period)]
    checkpoint_every: usize,
    /// Stop the first run that reaches this many iterations in this process, as if the
    /// process were killed there (for tests of the resume); rerun the command to continue.
    #[arg(long, value_parser = super::flags::count)]
    stop_after: Option<usize>,
}

/// One trained configuration: which modes, which coupling, which V-CoT scales.
#[derive(Clone, Debug, PartialEq)]
struct Variant {
    name: String,
    what: String,
    modes: Vec<Mode>,
    alignment: Alignment,
    /// V-CoT tokens of scales 1..=k; `None`: the default store (scale 4 alone, 16 tokens).
    var_k: Option<usize>,
}

fn variant(name: &str, what: &str, modes: &[Mode], alignment: Alignment) -> Variant {
    Variant {
        name: name.into(),
        what: what.into(),
        modes: modes.to_vec(),
        alignment,
        var_k: None,
    }
}

fn paper() -> Variant {
    variant(
        "paper",
        "all four modes, alignment paper (Algorithm 1)",
        &Mode::ALL,
        Alignment::Paper,
    )
}

/// One row of a table: a variant decoded in a mode on the full or the CoT episode set.
#[derive(Clone, Debug)]
struct RowSpec {
    label: String,
    variant: String,
    decode: Mode,
    cot_subset: bool,
}

fn row(label: &str, v: &Variant, decode: Mode, cot_subset: bool) -> RowSpec {
    RowSpec {
        label: label.into(),
        variant: v.name.clone(),
        decode,
        cot_subset,
    }
}

/// One table: its id (`3`, `4`, `5`, `var`), title and rows.
#[derive(Clone, Debug)]
struct TableSpec {
    id: String,
    title: String,
    rows: Vec<RowSpec>,
}

/// The table ids `--tables` accepts.
const TABLE_IDS: [&str; 4] = ["3", "4", "5", "var"];

/// The variants to train (each once) and the tables, in `TABLE_IDS` order.
fn plan(tables: &[String], var_k: &[usize]) -> (Vec<Variant>, Vec<TableSpec>) {
    use Mode::*;
    let mut out = Vec::new();
    let p = paper();
    for id in TABLE_IDS
        .iter()
        .filter(|id| tables.iter().any(|t| t == *id))
    {
        let (title, rows) = match *id {
            "3" => {
                let n = variant(
                    "non_cot_only",
                    "non-CoT only",
                    &[NonCot],
                    Alignment::Paper,
                );
                let t = variant(
                    "non_cot+t_cot",
                    "non-CoT + T-CoT",
                    &[NonCot, TCot],
                    Alignment::Paper,
                );
                let v = variant(
                    "non_cot+v_cot",
                    "non-CoT + V-CoT",
                    &[NonCot, VCot],
                    Alignment::Paper,
                );
                let m = variant(
                    "non_cot+mm_cot",
                    "non-CoT + MM-CoT",
                    &[NonCot, MmCot],
                    Alignment::Paper,
                );
                (
                    "Table 3: reasoning modes in training (alignment paper, decoded non-CoT)",
                    vec![
                        (n.clone(), row("non-CoT only", &n, NonCot, false)),
                        (t.clone(), row("non-CoT + T-CoT", &t, NonCot, false)),
                        (v.clone(), row("non-CoT + V-CoT", &v, NonCot, false)),
                        (m.clone(), row("non-CoT + MM-CoT", &m, NonCot, false)),
                        (p.clone(), row("all four modes", &p, NonCot, false)),
                    ],
                )
            }
            "4" => {
                let none = variant(
                    "none",
                    "all four modes, two steps, CoT on ground truth (no alignment)",
                    &Mode::ALL,
                    Alignment::None,
                );
                let mean = variant(
                    "mean",
                    "all four modes, mean loss (official release)",
                    &Mode::ALL,
                    Alignment::Mean,
                );
                (
                    "Table 4: coupling of the modes (all four modes, decoded non-CoT)",
                    vec![
                        (p.clone(), row("alignment paper", &p, NonCot, false)),
                        (none.clone(), row("alignment none", &none, NonCot, false)),
                        (mean.clone(), row("alignment mean", &mean, NonCot, false)),
                    ],
                )
            }
            "5" => (
                "Table 5: implicit vs explicit reasoning at inference (the all-four paper checkpoint)",
                [
                    ("implicit (non-CoT)", NonCot),
                    ("explicit T-CoT", TCot),
                    ("explicit V-CoT", VCot),
                    ("explicit MM-CoT", MmCot),
                ]
                .iter()
                .map(|&(l, m)| (p.clone(), row(l, &p, m, true)))
                .collect(),
            ),
            _ => {
                let mut rows = vec![(
                    p.clone(),
                    row("scale 4 alone (the other tables' store)", &p, NonCot, false),
                )];
                for &k in var_k {
                    let v = Variant {
                        name: format!("var1-{k}"),
                        what: format!("all four modes, alignment paper, V-CoT scales 1..{k}"),
                        var_k: Some(k),
                        ..paper()
                    };
                    let label = format!("scales 1..{k}");
                    rows.push((v.clone(), row(&label, &v, NonCot, false)));
                }
                (
                    "VAR scales of the V-CoT tokens (all four modes, alignment paper, decoded non-CoT)",
                    rows,
                )
            }
        };
        out.push((id.to_string(), title.to_string(), rows));
    }
    let mut variants: Vec<Variant> = Vec::new();
    let mut specs = Vec::new();
    for (id, title, rows) in out {
        for (v, _) in &rows {
            if !variants.iter().any(|w| w.name == v.name) {
                variants.push(v.clone());
            }
        }
        specs.push(TableSpec {
            id,
            title,
            rows: rows.into_iter().map(|(_, r)| r).collect(),
        });
    }
    (variants, specs)
}

/// Sample-passes per sample of `n` iterations with `m` modes, the CoT branches on every
/// `k`-th (iterations 1, 1 + k, ...).
fn passes(m: usize, n: usize, k: usize) -> usize {
    n + (m - 1) * n.div_ceil(k)
}

/// Iterations of a variant with `m` modes under `budget` (`steps`: a four-mode run's).
fn iterations(budget: Budget, m: usize, steps: usize, k: usize) -> usize {
    match budget {
        Budget::EqualIterations => steps,
        Budget::EqualPasses => {
            let target = passes(Mode::ALL.len(), steps, k);
            let mut n = target * k / (k + m - 1);
            while passes(m, n, k) < target {
                n += 1;
            }
            n.max(1)
        }
    }
}

fn mode_names(modes: &[Mode]) -> Vec<&'static str> {
    modes.iter().map(|m| m.name()).collect()
}

fn alignment_name(a: Alignment) -> &'static str {
    match a {
        Alignment::Paper => "paper",
        Alignment::Mean => "mean",
        Alignment::None => "none",
    }
}

/// Prepares the train split with V-CoT scales 1..=k into `samples` unless a complete store is
/// there (the quickstart's preparation otherwise).
fn ensure_var_samples(
    data: &Path,
    samples: &Path,
    plan: &DataPlan,
    k: usize,
    say: &dyn Fn(String),
) -> anyhow::Result<()> {
    super::quickstart::ensure_samples(
        data,
        samples,
        plan,
        Some(VarScales((1..=k).collect())),
        true,
        say,
    )
}

/// Mean of the last `n` values (or of all when fewer).
fn tail_mean(xs: &[f64], n: usize) -> Option<f64> {
    let t = &xs[xs.len().saturating_sub(n)..];
    (!t.is_empty()).then(|| t.iter().sum::<f64>() / t.len() as f64)
}

/// Trains `cfg` unless its `train_done.json` records this config; `None` when `stop_after`
/// stopped it early.
fn ensure_trained(
    cfg: &TrainConfig,
    stop_after: Option<usize>,
    what: &str,
    say: &dyn Fn(String),
) -> anyhow::Result<Option<Value>> {
    let marker = cfg.train.out.join("train_done.json");
    let config = serde_json::to_value(cfg)?;
    if let Ok(text) = std::fs::read_to_string(&marker) {
        let done: Value =
            serde_json::from_str(&text).with_context(|| format!("parsing {}", marker.display()))?;
        if done["config"] == config {
            return Ok(Some(done));
        }
        say(format!(
            "{} records another config: resuming the run (which checks it)",
            marker.display()
        ));
    }
    say(what.to_string());
    let report = train(
        cfg,
        RunOptions {
            resume: true,
            progress: true,
            stop_after,
            allow_config_change: false,
        },
    )?;
    if report.steps < cfg.train.steps {
        return Ok(None);
    }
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
    let done = json!({
        "config": config,
        "steps": report.steps,
        "initial_loss": report.initial_loss,
        "final_loss": report.final_loss,
        "model_dir": model_dir,
        "cot_updates": super::quickstart::cot_updates(&report.metrics)?,
        "non_cot_action_acc_last10": tail_mean(&acc, 10),
        "align_kl_last10": tail_mean(&kl, 10),
        "train_seconds": secs,
    });
    Ok(Some(write_json(&marker, &done)?))
}

/// Where an evaluation writes: its results file and, once complete, its summary.
struct EvalAt<'a> {
    results: &'a Path,
    summary: &'a Path,
}

/// Evaluates one agent unless `summary` holds its result; the summary (metrics with `ISR_ci`,
/// APS, per-episode subtask counts) is written atomically once the evaluation is complete.
fn ensure_eval(
    data: &Path,
    episodes: &[Episode],
    agent: &str,
    policy: &Policy,
    seed: u64,
    at: EvalAt,
    starting: &dyn Fn(),
) -> anyhow::Result<Value> {
    let EvalAt { results, summary } = at;
    if let Ok(text) = std::fs::read_to_string(summary) {
        return serde_json::from_str(&text)
            .with_context(|| format!("parsing {}", summary.display()));
    }
    starting();
    let e = eval_agent(data, episodes, agent, policy, seed, results, true)?;
    let records = lhvln::results::read_results(results)?;
    let counts = lhvln::interval::subtask_counts(&records);
    let v = json!({
        "test": e.to_json()?,
        "APS": e.aps,
        "episodes": episodes.len(),
        "subtasks": counts,
    });
    write_json(summary, &v)
}

/// Writes `v` to `path` atomically and returns it as read back, so that a fresh result and one
/// reused by a later run are the same numbers (a JSON float may not parse back to its last bit).
fn write_json(path: &Path, v: &Value) -> anyhow::Result<Value> {
    let text = serde_json::to_string_pretty(v)?;
    durable::write_atomic(path, text.as_bytes())?;
    Ok(serde_json::from_str(&text)?)
}

/// The file stem of an evaluation: variant, seed, decoding, episodes.
fn eval_stem(v: &str, seed: u64, decode: Mode, n: usize) -> String {
    format!("{v}_s{seed}_{}_{n}ep", decode.name())
}

/// The metrics aggregated per row (mean over seeds etc.).
const METRICS: [&str; 8] = ["ISR", "SR", "CSR", "CGT", "TAR", "OSR", "SPL", "NE"];

/// Runs `fantasyvln ablation`.
pub fn run(args: Args) -> anyhow::Result<i32> {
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
    let options = policy_options(args.temperature, args.stop_bias, args.data.seed)?;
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
        cfg.validate()
            .with_context(|| format!("variant {} seed {seed}", v.name))?;
        Ok(cfg)
    };
    for v in &variants {
        config(v, seeds[0])?;
    }

    let _lock = durable::OutputLock::dir(&args.out, "ablation")?;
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
            let Some(done) = ensure_trained(&cfg, args.stop_after, &what, &say)? else {
                say(format!(
                    "stopped {} seed {seed} after --stop-after {} iterations; rerun the same command to continue",
                    v.name,
                    args.stop_after.unwrap_or(0)
                ));
                return Ok(0);
            };
            let model_dir = PathBuf::from(done["model_dir"].as_str().context("model_dir")?);
            let mut evals: Vec<(Mode, usize)> = Vec::new();
            for r in tables.iter().flat_map(|t| &t.rows) {
                let n = if r.cot_subset { n_cot } else { n_full };
                if r.variant == v.name && !evals.contains(&(r.decode, n)) {
                    evals.push((r.decode, n));
                }
            }
            for (decode, n) in evals {
                let stem = eval_stem(&v.name, seed, decode, n);
                let what = format!(
                    "evaluating {} seed {seed}, decoded {}, on {n} test episodes",
                    v.name,
                    decode.name()
                );
                let res = cfg.train.out.join(format!("results_{stem}.jsonl"));
                let summary = cfg
                    .train
                    .out
                    .join(format!("eval_{}_{n}ep.json", decode.name()));
                let policy = Policy {
                    model_dir: &model_dir,
                    options: PolicyOptions {
                        mode: decode,
                        max_cot_tokens: args.max_cot_tokens,
                        ..options
                    },
                };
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
                    "sample_passes": cfg.train.batch_size * passes(v.modes.len(), cfg.train.steps, args.cot_every),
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

    // Aggregation per table row.
    let interval_kind = if seeds.len() >= 2 {
        "t-interval of the mean over training seeds"
    } else {
        "bootstrap over test episodes (one seed: no seed interval)"
    };
    let mut out_tables = Vec::new();
    let mut md = header(
        &args,
        &seeds,
        n_full,
        n_cot,
        interval_kind,
        &metric_table(&table),
    );
    let plots = args.out.join("plots");
    std::fs::create_dir_all(&plots).with_context(|| format!("creating {}", plots.display()))?;
    for t in &tables {
        let mut rows = Vec::new();
        for r in &t.rows {
            let n = if r.cot_subset { n_cot } else { n_full };
            let mine: Vec<&Value> = runs
                .iter()
                .filter(|x| {
                    x["variant"] == r.variant.as_str()
                        && x["decode"] == r.decode.name()
                        && x["episodes"] == n
                })
                .collect();
            let mut row = json!({
                "label": r.label,
                "variant": r.variant,
                "decode": r.decode.name(),
                "episodes": n,
                "seeds": mine.iter().map(|x| x["seed"].clone()).collect::<Vec<_>>(),
                "iterations": mine.first().map(|x| x["iterations"].clone()),
                "sample_passes": mine.first().map(|x| x["sample_passes"].clone()),
            });
            for m in METRICS {
                let vals: Vec<f64> = mine
                    .iter()
                    .map(|x| x["test"][m].as_f64().unwrap_or(f64::NAN))
                    .collect();
                row[m] = serde_json::to_value(SeedStats::of(&vals))?;
            }
            let counts: Vec<(usize, usize)> = mine
                .iter()
                .flat_map(|x| {
                    serde_json::from_value::<Vec<(usize, usize)>>(x["subtasks"].clone())
                        .unwrap_or_default()
                })
                .collect();
            let (pooled, pooled_ci) = pooled_isr(&counts, args.data.seed);
            row["ISR_pooled"] = json!(pooled);
            row["ISR_pooled_ci"] = json!(pooled_ci);
            row["interval"] = row["ISR"]["t95"].clone();
            if row["interval"].is_null() {
                row["interval"] = json!(pooled_ci);
            }
            rows.push(row);
        }
        let verdicts = verdicts(&t.id, &rows);
        md.push_str(&table_md(t, &rows, &verdicts, interval_kind));
        if t.rows.iter().any(|r| r.cot_subset) && n_cot < n_full {
            md.push_str(&format!(
                "\nEvery row of this table, the implicit one too, is evaluated on the first {n_cot} of the {n_full} test episodes only (`--cot-episodes`): explicit CoT decoding is slow.\n"
            ));
        }
        let png = plots.join(format!("table{}_isr.png", t.id));
        write_plot(t, &rows, interval_kind, &png)?;
        md.push_str(&format!(
            "\n![ISR per row]({})\n",
            png.strip_prefix(&args.out).unwrap_or(&png).display()
        ));
        out_tables.push(json!({
            "id": t.id,
            "title": t.title,
            "interval": interval_kind,
            "rows": rows,
            "verdicts": verdicts,
        }));
    }
    let out = json!({
        "settings": {
            "tables": tables.iter().map(|t| t.id.clone()).collect::<Vec<_>>(),
            "seeds": seeds,
            "dataset_seed": args.data.seed,
            "preset": args.data.preset,
            "scenes": args.data.scenes,
            "tasks_per_scene": args.data.tasks_per_scene,
            "train_trajectories": args.data.train_trajectories,
            "steps": args.steps,
            "budget": args.budget.name(),
            "cot_every": args.cot_every,
            "test_episodes": n_full,
            "cot_episodes": n_cot,
            "var_k": var_k,
        },
        "baselines": baselines,
        "runs": runs,
        "tables": out_tables,
        "variants": report_summary,
    });
    durable::write_atomic(&args.out.join("ablation.md"), md.as_bytes())?;
    durable::write_atomic(
        &args.out.join("ablation.json"),
        serde_json::to_string_pretty(&out)?.as_bytes(),
    )?;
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

/// The settings, budget and baselines above the tables.
fn header(
    args: &Args,
    seeds: &[u64],
    n_full: usize,
    n_cot: usize,
    interval_kind: &str,
    baselines: &str,
) -> String {
    let k = args.cot_every;
    // The batch every variant trains with (the quickstart's).
    let b = quickstart_config(Path::new(""), Path::new(""), 1, Alignment::Paper, None)
        .train
        .batch_size;
    let every = if k == 1 {
        "on every iteration".to_string()
    } else {
        format!("on every {k}th iteration")
    };
    let four = b * passes(Mode::ALL.len(), args.steps, k);
    let budget = match args.budget {
        Budget::EqualPasses => format!(
            "equal-passes: every variant gets the {four} sample-passes of a four-mode run of {} iterations \
             (batch {b}; a sample in one mode, forward and backward, is one pass; the CoT branches {every}): \
             non-CoT only spends them on {} iterations, a two-mode variant on {}",
            args.steps,
            iterations(args.budget, 1, args.steps, k),
            iterations(args.budget, 2, args.steps, k)
        ),
        Budget::EqualIterations => format!(
            "equal-iterations: every variant runs {} iterations (batch {b}, the CoT branches {every}), so non-CoT only \
             gets {} sample-passes against a four-mode run's {four}",
            args.steps,
            b * passes(1, args.steps, k)
        ),
    };
    format!(
        "# fantasyvln ablation\n\n\
         Dataset: {} houses x {} tasks (preset {}, seed {}), {} training trajectories prepared; {n_full} test episodes. \
         Training: the tiny preset (the quickstart's settings), seeds {:?} (train and model seed).\n\n\
         Budget: {budget}.\n\n\
         Intervals: per row, mean ± sample std over seeds and the 95% {interval_kind}; \
         `pooled` is the ISR of every seed's episodes together with its 95% bootstrap over those episodes \
         (the test split's spread only). An ordering holds when the intervals are disjoint.\n\n\
         Baselines on the {n_full} test episodes:\n\n```\n{baselines}```\n{}",
        args.data.scenes,
        args.data.tasks_per_scene,
        args.data.preset,
        args.data.seed,
        if args.data.train_trajectories == 0 {
            "all".to_string()
        } else {
            args.data.train_trajectories.to_string()
        },
        seeds,
        if n_cot < n_full {
            format!(
                "\nTable 5 decodes explicit CoT, tens of times slower than non-CoT: every row of it (the implicit one too) \
                 is evaluated on the first {n_cot} of the {n_full} test episodes only.\n"
            )
        } else {
            String::new()
        }
    )
}

fn pct(v: &Value) -> String {
    v.as_f64()
        .map(|x| format!("{:.1}", 100.0 * x))
        .unwrap_or_else(|| "–".into())
}

fn interval_pct(v: &Value) -> String {
    match v.as_array().map(|a| a.as_slice()) {
        Some([lo, hi]) => format!("[{}, {}]", pct(lo), pct(hi)),
        _ => "–".into(),
    }
}

/// One table in Markdown.
fn table_md(t: &TableSpec, rows: &[Value], verdicts: &[String], interval_kind: &str) -> String {
    let mut md = format!(
        "\n## {}\n\n| row | variant | iterations | seeds | ISR mean ± std | ISR 95% ({interval_kind}) | ISR pooled [bootstrap] | SR | CSR | TAR | NE (m) |\n|---|---|---|---|---|---|---|---|---|---|---|\n",
        t.title
    );
    for r in rows {
        let isr = &r["ISR"];
        let std = isr["std"]
            .as_f64()
            .map(|s| format!(" ± {:.1}", 100.0 * s))
            .unwrap_or_default();
        md.push_str(&format!(
            "| {} | {} ({}) | {} | {} | {}{std} | {} | {} {} | {} | {} | {} | {} |\n",
            r["label"].as_str().unwrap_or(""),
            r["variant"].as_str().unwrap_or(""),
            r["decode"].as_str().unwrap_or(""),
            r["iterations"],
            r["seeds"].as_array().map(|a| a.len()).unwrap_or(0),
            pct(&isr["mean"]),
            interval_pct(&r["interval"]),
            pct(&r["ISR_pooled"]),
            interval_pct(&r["ISR_pooled_ci"]),
            pct(&r["SR"]["mean"]),
            pct(&r["CSR"]["mean"]),
            pct(&r["TAR"]["mean"]),
            r["NE"]["mean"]
                .as_f64()
                .map(|x| format!("{x:.2}"))
                .unwrap_or_else(|| "–".into()),
        ));
    }
    md.push('\n');
    for v in verdicts {
        md.push_str(&format!("- {v}\n"));
    }
    md
}

/// A row's ISR mean and interval.
fn isr_of_row(r: &Value) -> (f64, [f64; 2]) {
    let mean = r["ISR"]["mean"].as_f64().unwrap_or(f64::NAN);
    let ci = serde_json::from_value::<[f64; 2]>(r["interval"].clone()).unwrap_or([mean, mean]);
    (mean, ci)
}

/// The paper's ordering for table `id`, stated from the rows' intervals.
fn verdicts(id: &str, rows: &[Value]) -> Vec<String> {
    let find = |variant: &str, decode: &str| {
        rows.iter()
            .find(|r| r["variant"] == variant && r["decode"] == decode)
    };
    let named = |r: &Value| {
        let (m, ci) = isr_of_row(r);
        (r["label"].as_str().unwrap_or("").to_string(), m, ci)
    };
    let cmp = |claim: &str, a: &Value, b: &Value, strict: bool| {
        let (an, am, ac) = named(a);
        let (bn, bm, bc) = named(b);
        format!(
            "Paper's ordering, ISR: {}",
            verdict(claim, (&an, am, ac), (&bn, bm, bc), strict)
        )
    };
    let mut out = Vec::new();
    match id {
        "3" => {
            if let (Some(a), Some(b)) = (find("paper", "non_cot"), find("non_cot_only", "non_cot"))
            {
                out.push(cmp("all modes > non-CoT only", a, b, true));
            }
        }
        "4" => {
            if let (Some(a), Some(b)) = (find("paper", "non_cot"), find("none", "non_cot")) {
                out.push(cmp("alignment > none", a, b, true));
            }
        }
        "5" => {
            if let Some(a) = find("paper", "non_cot") {
                for m in ["t_cot", "v_cot", "mm_cot"] {
                    if let Some(b) = find("paper", m) {
                        let claim = format!("implicit >= {}", b["label"].as_str().unwrap_or(m));
                        out.push(cmp(&claim, a, b, false));
                    }
                }
            }
        }
        _ => {
            let ks: Vec<&Value> = rows
                .iter()
                .filter(|r| {
                    r["variant"]
                        .as_str()
                        .is_some_and(|v| v.starts_with("var1-"))
                })
                .collect();
            if ks.len() < 3 {
                out.push(format!(
                    "Paper's ordering, ISR: a middle VAR scale best: needs at least three k values (--var-k), {} here",
                    ks.len()
                ));
            } else {
                let stats: Vec<(String, f64, [f64; 2])> = ks.iter().map(|r| named(r)).collect();
                let best = (0..stats.len())
                    .max_by(|&a, &b| stats[a].1.total_cmp(&stats[b].1))
                    .unwrap_or(0);
                let (bn, bm, bc) = &stats[best];
                let last = stats.len() - 1;
                let line = if best == 0 || best == last {
                    format!(
                        "a middle VAR scale best: does not hold by the means: the best is an end, {bn} ({:.1})",
                        100.0 * bm
                    )
                } else {
                    let clear = [0, last].iter().all(|&e| {
                        super::ablation_stats::order(*bc, stats[e].2)
                            == super::ablation_stats::Order::Above
                    });
                    if clear {
                        format!(
                            "a middle VAR scale best: holds: {bn} ({:.1}) lies above both ends",
                            100.0 * bm
                        )
                    } else {
                        format!(
                            "a middle VAR scale best: by the means only, {bn} ({:.1}); not distinguishable from an end (intervals overlap)",
                            100.0 * bm
                        )
                    }
                };
                let all: Vec<String> = stats
                    .iter()
                    .map(|(n, m, c)| {
                        format!(
                            "{n} {:.1} [{:.1}, {:.1}]",
                            100.0 * m,
                            100.0 * c[0],
                            100.0 * c[1]
                        )
                    })
                    .collect();
                out.push(format!("Paper's ordering, ISR: {line}; {}", all.join(", ")));
            }
        }
    }
    out
}

/// ISR per row with its interval as a bar (lowest to highest, a tick at the mean), one colour
/// per row (x: the row's number in the table).
fn write_plot(
    t: &TableSpec,
    rows: &[Value],
    interval_kind: &str,
    path: &Path,
) -> anyhow::Result<()> {
    let mut chart = plot::Chart::new(
        format!(
            "{}: ISR, mean and 95% interval",
            t.title.split(':').next().unwrap_or("")
        ),
        format!("row ({interval_kind})"),
        "ISR (%)",
    );
    for (i, r) in rows.iter().enumerate() {
        let x = (i + 1) as f64;
        let (m, [lo, hi]) = isr_of_row(r);
        let (m, lo, hi) = (100.0 * m, 100.0 * lo, 100.0 * hi);
        chart = chart.with_series(plot::Series::new(
            format!("{} {} ({:.1})", i + 1, r["label"].as_str().unwrap_or(""), m),
            vec![(x, lo), (x, hi), (x, m), (x - 0.15, m), (x + 0.15, m)],
        ));
    }
    plot::save_png(&chart, 900, 480, path)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shared_runs_are_planned_once() {
        let all: Vec<String> = TABLE_IDS.iter().map(|s| s.to_string()).collect();
        let (variants, tables) = plan(&all, &[2, 4, 6]);
        let names: Vec<&str> = variants.iter().map(|v| v.name.as_str()).collect();
        assert_eq!(
            names,
            [
                "non_cot_only",
                "non_cot+t_cot",
                "non_cot+v_cot",
                "non_cot+mm_cot",
                "paper",
                "none",
                "mean",
                "var1-2",
                "var1-4",
                "var1-6"
            ]
        );
        assert_eq!(tables.len(), 4);
        let (variants, tables) = plan(&["5".to_string()], &[]);
        assert_eq!(variants.len(), 1);
        assert_eq!(tables[0].rows.len(), 4);
    }

    #[test]
    fn equal_passes_give_fewer_modes_more_iterations() {
        // Four modes, CoT every 4th of 1000 iterations: 1000 + 3 * 250 = 1750 passes.
        assert_eq!(passes(4, 1000, 4), 1750);
        assert_eq!(iterations(Budget::EqualPasses, 4, 1000, 4), 1000);
        assert_eq!(iterations(Budget::EqualPasses, 1, 1000, 4), 1750);
        // Two modes: n + ceil(n / 4) >= 1750 -> n = 1400.
        assert_eq!(iterations(Budget::EqualPasses, 2, 1000, 4), 1400);
        // Every iteration four-mode: non-CoT only runs four times as many.
        assert_eq!(iterations(Budget::EqualPasses, 1, 10, 1), 40);
        assert_eq!(iterations(Budget::EqualIterations, 1, 10, 1), 10);
    }
}
