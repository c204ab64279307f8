//! Confusion of the first action of every non-CoT sample of a store under a checkpoint:
//! `cargo run --release -p umcot --example first_action_confusion -- CHECKPOINT_MODEL STORE [N]`.
//! Prints the counts of (truth, argmax) and the mean probability of each truth's action.

use anyhow::{Context, Result};
use umcot::navmodel::NavModel;

fn main() -> Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let model = args.get(1).context("usage: MODEL_DIR STORE [N]")?;
    let store = umcot::SampleStore::open(std::path::Path::new(
        args.get(2).context("usage: MODEL_DIR STORE [N]")?,
    ))?;
    let limit: usize = args.get(3).map(|s| s.parse()).transpose()?.unwrap_or(400);
    let mut nav = NavModel::load(std::path::Path::new(model), &candle_core::Device::Cpu)?;
    let mut confusion = [[0usize; 4]; 4];
    let mut prob_sum = [0f64; 4];
    let step = (store.len() / limit).max(1);
    for s in store.samples().iter().step_by(step).take(limit) {
        let f = nav.first_action(&store, s, umcot::Mode::NonCot)?;
        confusion[f.truth][f.best] += 1;
        prob_sum[f.truth] += var::sample::softmax(&f.logits)[f.truth] as f64;
    }
    println!("rows: truth, columns: argmax, both in the order stop, left, forward, right");
    for (k, row) in confusion.iter().enumerate() {
        let n: usize = row.iter().sum();
        println!(
            "{k}: {row:?}  mean p(truth) {:.3}",
            prob_sum[k] / n.max(1) as f64
        );
    }
    Ok(())
}
