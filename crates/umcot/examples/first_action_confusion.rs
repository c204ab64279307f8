//! Confusion of the first action of every non-CoT sample of a store under a checkpoint:
//! `cargo run --release -p umcot --example first_action_confusion -- CHECKPOINT_MODEL STORE [N]`.
//! Prints the counts of (truth, argmax) and the mean probability of each truth's action.

use anyhow::{Context, Result};
use image::RgbImage;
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
        let frames = store.load_images(s)?;
        let refs: Vec<&RgbImage> = frames.iter().collect();
        let (truth, logits) = nav.first_action_logits(s, &refs, umcot::Mode::NonCot)?;
        let best = (0..4)
            .max_by(|&a, &b| logits[a].total_cmp(&logits[b]))
            .unwrap_or(0);
        confusion[truth][best] += 1;
        prob_sum[truth] += var::sample::softmax(&logits)[truth] as f64;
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
