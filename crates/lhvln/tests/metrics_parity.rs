//! `compute_buckets` against LH-VLN's own `NavigationMetrics` (fixtures written by
//! `tools/lhvln_metrics/parity.py replay`), to 1e-6.

use std::path::Path;

use lhvln::metrics::{compute_buckets, IsrMode};
use lhvln::results::read_results;

const KEYS: [&str; 9] = [
    "SR", "OSR", "SPL", "NE", "ISR", "CSR", "CGT", "TAR", "score",
];

fn check(name: &str) {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../fixtures/lhvln_metrics");
    let records = read_results(&dir.join(format!("{name}.jsonl"))).unwrap();
    let expected: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.join(format!("{name}.expected.json"))).unwrap())
            .unwrap();
    let got = serde_json::to_value(compute_buckets(&records, IsrMode::Micro)).unwrap();
    let exp = expected.as_object().unwrap();
    let got = got.as_object().unwrap();
    let mut ek: Vec<_> = exp.keys().collect();
    let mut gk: Vec<_> = got.keys().collect();
    ek.sort();
    gk.sort();
    assert_eq!(ek, gk, "{name}: bucket names");
    let computed = compute_buckets(&records, IsrMode::Micro);
    for (bucket, e) in exp {
        let c = &computed[bucket];
        assert_eq!(
            e["episodes"].as_u64().unwrap() as usize,
            c.episodes,
            "{name}/{bucket}/episodes"
        );
        let vals = [
            c.sr, c.osr, c.spl, c.ne, c.isr, c.csr, c.cgt, c.tar, c.score,
        ];
        for (k, v) in KEYS.iter().zip(vals) {
            match e[*k].as_f64() {
                Some(want) => assert!(
                    (want - v).abs() <= 1e-6,
                    "{name}/{bucket}/{k}: expected {want}, got {v}"
                ),
                None => assert!(
                    !v.is_finite(),
                    "{name}/{bucket}/{k}: expected non-finite, got {v}"
                ),
            }
        }
    }
}

#[test]
fn parity_small() {
    check("small");
}

#[test]
fn parity_mixed() {
    check("mixed");
}

#[test]
fn parity_unreachable() {
    check("unreachable");
}

/// Records generated with a fresh seed after the metric code was written (never used to develop
/// it): 150 episodes of every shape, all buckets finite.
#[test]
fn parity_unseen() {
    check("unseen");
}

/// Records written by `fantasyvln eval` itself on an embedded dataset (oracle from random
/// starts with a 150-action budget, random, forward with a 40-action budget; LH and step tasks),
/// never used to develop the metric code.
#[test]
fn parity_eval_runs() {
    check("eval_runs");
}
