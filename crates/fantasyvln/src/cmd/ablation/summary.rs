//! The ablation's summary: each table's rows aggregated over seeds, the paper's orderings
//! stated from their intervals, `ablation.md`, `ablation.json` and the ISR plots.

use std::path::Path;

use anyhow::Context;
use serde_json::{json, Value};
use umcot::train::Alignment;
use umcot::Mode;

use super::plan::{iterations, passes, TableSpec};
use super::{Args, Budget};
use crate::cmd::ablation_stats::{pooled_isr, verdict, SeedStats};
use crate::cmd::quickstart::{metric_table, quickstart_config, RANDOM_DRAWS};

/// The metrics aggregated per row (mean over seeds etc.).
const METRICS: [&str; 8] = ["ISR", "SR", "CSR", "CGT", "TAR", "OSR", "SPL", "NE"];

/// What the tables summarise: every run's evaluations and the baselines'.
pub(super) struct Outcome<'a> {
    /// The training seeds.
    pub(super) seeds: &'a [u64],
    /// The VAR family's k values (sorted, without repeats).
    pub(super) var_k: &'a [usize],
    /// The tables asked for.
    pub(super) tables: &'a [TableSpec],
    /// Test episodes evaluated.
    pub(super) n_full: usize,
    /// Test episodes of the rows that decode explicit CoT.
    pub(super) n_cot: usize,
    /// Per baseline: its name, metrics and APS.
    pub(super) baseline_rows: &'a [(String, lhvln::BucketMetrics, f64)],
    /// Per baseline: its test metrics.
    pub(super) baselines: &'a serde_json::Map<String, Value>,
    /// Per evaluation of a run: its settings, training summary and test metrics.
    pub(super) runs: &'a [Value],
    /// The agents of the report (the baselines and the first seed's evaluations).
    pub(super) variants: &'a [Value],
}

/// Aggregates the runs per table row into `DIR/ablation.md`, `DIR/ablation.json` and
/// `DIR/plots/*.png`; returns the Markdown and the JSON.
pub(super) fn write_summary(args: &Args, outcome: &Outcome) -> anyhow::Result<(String, Value)> {
    let Outcome {
        seeds,
        var_k,
        tables,
        n_full,
        n_cot,
        baseline_rows: table,
        baselines,
        runs,
        variants: report_summary,
    } = *outcome;
    // Aggregation per table row.
    let interval_kind = if seeds.len() >= 2 {
        "t-interval of the mean over training seeds"
    } else {
        "bootstrap over test episodes (one seed: no seed interval)"
    };
    let mut out_tables = Vec::new();
    let mut md = header(
        args,
        seeds,
        n_full,
        n_cot,
        interval_kind,
        &metric_table(table),
    );
    let plots = args.out.join("plots");
    std::fs::create_dir_all(&plots).with_context(|| format!("creating {}", plots.display()))?;
    for t in tables {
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
    Ok((md, out))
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
         Training: the tiny preset (the quickstart's settings), seeds {:?} (train and model seed), \
         each iteration's {b} samples split between {} data-parallel ranks.\n\n\
         Budget: {budget}.\n\n\
         The trained policies as evaluated: WiSE-FT {} (1: as trained), temperature {}, stop bias {}, {} actions per call. \
         Random: the mean of {RANDOM_DRAWS} seeded draws of every episode.\n\n\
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
        args.ranks.ranks,
        args.decoding.wise,
        args.decoding.temperature,
        args.decoding.stop_bias,
        args.decoding.actions_per_call,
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
                        crate::cmd::ablation_stats::order(*bc, stats[e].2)
                            == crate::cmd::ablation_stats::Order::Above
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
