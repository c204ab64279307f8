//! Renders a synthetic training-loss chart: `cargo run -p plot --example loss_curve -- out.png`.

use std::path::PathBuf;

use plot::{save_png, smooth, Chart, Series};

fn main() -> anyhow::Result<()> {
    let out = std::env::args()
        .nth(1)
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from("loss_curve.png"));
    let log_y = std::env::args().any(|a| a == "--log");
    // A decaying loss with deterministic pseudo-noise.
    let mut state = 12345u64;
    let loss: Vec<f64> = (0..2000)
        .map(|i| {
            state = state
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            let noise = ((state >> 33) as f64 / (1u64 << 31) as f64 - 0.5) * 0.3;
            2.5 * (-(i as f64) / 400.0).exp()
                + 0.2
                + noise * (1.0 + 2.0 * (-(i as f64) / 300.0).exp())
        })
        .collect();
    let raw = Series::from_values("train loss", &loss);
    let avg = Series::new("train loss (avg 50)", smooth(&raw.points, 50));
    let val = Series::new(
        "val loss",
        (0..=20)
            .map(|k| (k as f64 * 100.0, 2.4 * (-(k as f64) / 4.0).exp() + 0.3))
            .collect(),
    );
    let mut chart = Chart::new("FantasyVLN training", "step", "loss")
        .with_series(raw)
        .with_series(avg)
        .with_series(val);
    chart.log_y = log_y;
    save_png(&chart, 800, 500, &out)?;
    println!("wrote {}", out.display());
    Ok(())
}
