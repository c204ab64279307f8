//! Draws a run's curves: `cargo run --release -p umcot --example plot_run -- RUN_DIR`
//! (reads `RUN_DIR/metrics.jsonl`, writes `RUN_DIR/plots/*.png`).

fn main() -> anyhow::Result<()> {
    let run = std::path::PathBuf::from(
        std::env::args()
            .nth(1)
            .ok_or_else(|| anyhow::anyhow!("usage: plot_run RUN_DIR"))?,
    );
    for p in umcot::train::write_plots(&run.join("metrics.jsonl"), &run.join("plots"))? {
        println!("{}", p.display());
    }
    Ok(())
}
