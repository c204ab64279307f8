//! The ablation's plan: the variants to train (each once, however many tables share it), the
//! rows of each table, and the iterations a variant gets under the budget.

use umcot::train::Alignment;
use umcot::Mode;

use super::Budget;

/// One trained configuration: which modes, which coupling, which V-CoT scales.
#[derive(Clone, Debug, PartialEq)]
pub(super) struct Variant {
    pub(super) name: String,
    pub(super) what: String,
    pub(super) modes: Vec<Mode>,
    pub(super) alignment: Alignment,
    /// V-CoT tokens of scales 1..=k; `None`: the default store (scale 4 alone, 16 tokens).
    pub(super) var_k: Option<usize>,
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
pub(super) struct RowSpec {
    pub(super) label: String,
    pub(super) variant: String,
    pub(super) decode: Mode,
    pub(super) cot_subset: bool,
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
pub(super) struct TableSpec {
    pub(super) id: String,
    pub(super) title: String,
    pub(super) rows: Vec<RowSpec>,
}

/// The table ids `--tables` accepts.
pub(super) const TABLE_IDS: [&str; 4] = ["3", "4", "5", "var"];

/// The variants to train (each once) and the tables, in `TABLE_IDS` order.
pub(super) fn plan(tables: &[String], var_k: &[usize]) -> (Vec<Variant>, Vec<TableSpec>) {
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
pub(super) fn passes(m: usize, n: usize, k: usize) -> usize {
    n + (m - 1) * n.div_ceil(k)
}

/// Iterations of a variant with `m` modes under `budget` (`steps`: a four-mode run's).
pub(super) fn iterations(budget: Budget, m: usize, steps: usize, k: usize) -> usize {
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

pub(super) fn mode_names(modes: &[Mode]) -> Vec<&'static str> {
    modes.iter().map(|m| m.name()).collect()
}

pub(super) fn alignment_name(a: Alignment) -> &'static str {
    match a {
        Alignment::Paper => "paper",
        Alignment::Mean => "mean",
        Alignment::None => "none",
    }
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
