//! `fantasyvln model ...`: check a Qwen2.5-VL checkpoint against a fixture, and benchmark it.

use anyhow::{bail, Context, Result};
use candle_core::DType;
use qwen25vl::bench::{self, BenchShape};
use qwen25vl::check::{check_fixture_on, Tolerances};
use qwen25vl::device::DeviceSpec;
use qwen25vl::{Config, Qwen25VL};
use std::path::PathBuf;

/// Subcommands of `fantasyvln model`.
#[derive(clap::Subcommand)]
pub enum Cmd {
    /// Compare preprocessing, positions, image embeddings, logits and greedy ids with a fixture
    /// directory (config.json, model.safetensors, image*.png, expected.safetensors).
    Check {
        /// The fixture directory (no default: it holds the model too; the repository's
        /// `fixtures/qwen25vl_tiny` is the one made by transformers).
        #[arg(long)]
        model_dir: PathBuf,
        /// Where the model runs: cpu, cuda or cuda:N (a `--features cuda` build).
        #[arg(long, default_value = "cpu")]
        device: DeviceSpec,
        /// Weight dtype: f32 (at the f32 tolerance) or bf16 / f16 (at the half-precision
        /// tolerance, with top-5 agreement of the logits).
        #[arg(long, default_value = "f32")]
        dtype: String,
    },
    /// Time vision encode, prefill and generation on a FantasyVLN-shaped prompt.
    Bench {
        /// A checkpoint directory (config.json + safetensors).
        #[arg(long, conflicts_with = "config")]
        model_dir: Option<PathBuf>,
        /// A directory (or file) with config.json only; use with --random-init.
        #[arg(long)]
        config: Option<PathBuf>,
        /// Use seeded random weights (requires --config).
        #[arg(long, requires = "config")]
        random_init: bool,
        /// Number of images (3 current + history views).
        #[arg(long, default_value_t = 23, value_parser = crate::cmd::flags::count)]
        images: usize,
        /// Image side in pixels.
        #[arg(long, default_value_t = 224, value_parser = crate::cmd::flags::image_side)]
        image_side: usize,
        /// Text tokens before and after the images.
        #[arg(long, default_value_t = 60, value_parser = crate::cmd::flags::count)]
        text: usize,
        /// Tokens to generate.
        #[arg(long, default_value_t = 5, value_parser = crate::cmd::flags::count)]
        new_tokens: usize,
        /// Runs per figure (median reported).
        #[arg(long, default_value_t = 3, value_parser = crate::cmd::flags::count)]
        repeats: usize,
        /// Weight dtype: f32, bf16 or f16.
        #[arg(long, default_value = "f32")]
        dtype: String,
        /// Where the model runs: cpu, cuda or cuda:N (a `--features cuda` build).
        #[arg(long, default_value = "cpu")]
        device: DeviceSpec,
        /// Also print the figures as one JSON line at the end.
        #[arg(long)]
        json: bool,
    },
}

fn parse_dtype(s: &str) -> Result<DType> {
    Ok(match s {
        "f32" => DType::F32,
        "bf16" => DType::BF16,
        "f16" => DType::F16,
        other => bail!("unknown --dtype `{other}` (expected f32, bf16 or f16)"),
    })
}

/// Runs a `model` subcommand.
pub fn run(cmd: Cmd) -> Result<i32> {
    match cmd {
        Cmd::Check {
            model_dir,
            device,
            dtype,
        } => {
            let dtype = parse_dtype(&dtype)?;
            let dev = device.open()?;
            let rep = check_fixture_on(&model_dir, Tolerances::default(), &dev, dtype)
                .with_context(|| format!("model check on {}", model_dir.display()))?;
            for l in &rep.lines {
                println!("{l}");
            }
            if rep.passed() {
                println!("PASS");
                Ok(0)
            } else {
                println!("FAIL");
                Ok(1)
            }
        }
        Cmd::Bench {
            model_dir,
            config,
            random_init,
            images,
            image_side,
            text,
            new_tokens,
            repeats,
            dtype,
            device,
            json,
        } => {
            let dtype = parse_dtype(&dtype)?;
            let dev = device.open()?;
            let model = match (model_dir, config) {
                (Some(dir), _) => Qwen25VL::load(&dir, dtype, &dev)?,
                (None, Some(cfg)) => {
                    if !random_init {
                        bail!("--config needs --random-init (there are no weights to load)");
                    }
                    Qwen25VL::random(&Config::from_path(&cfg)?, 0, dtype, &dev)?
                }
                (None, None) => bail!("give --model-dir DIR or --config DIR --random-init"),
            };
            let shape = BenchShape {
                text_before: text,
                images,
                image_side,
                text_after: text,
                new_tokens,
                repeats,
            };
            let r = bench::run(&model, &shape)?;
            println!("threads            {}", rayon::current_num_threads());
            println!("prompt tokens      {}", r.prompt_tokens);
            println!(
                "vision encode      {:.1} ms for {images} images ({:.1} ms/image)",
                r.vision_ms, r.vision_per_image_ms
            );
            println!(
                "prefill            {:.1} ms (vision + LM, last-position logits)",
                r.prefill_ms
            );
            println!(
                "generate {new_tokens} tokens  {:.1} ms (vision + prefill + decode)",
                r.generate_ms
            );
            println!("decode             {:.1} tokens/s", r.decode_tok_per_s);
            println!(
                "APS                {:.2} actions/s ({new_tokens} actions per call)",
                r.aps
            );
            if json {
                // One line a script can parse (tools/gpu/check.sh), after the table.
                println!(
                    "{}",
                    serde_json::json!({
                        "device": device.to_string(),
                        "dtype": format!("{dtype:?}"),
                        "prompt_tokens": r.prompt_tokens,
                        "images": images,
                        "image_side": image_side,
                        "vision_ms": r.vision_ms,
                        "prefill_ms": r.prefill_ms,
                        "generate_ms": r.generate_ms,
                        "decode_tok_per_s": r.decode_tok_per_s,
                        "new_tokens": new_tokens,
                        "aps": r.aps,
                    })
                );
            }
            Ok(0)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;
    use std::path::Path;

    /// The upstream-made fixture at the repository root; panics naming the path when missing.
    fn upstream_tiny() -> PathBuf {
        let p = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../fixtures/qwen25vl_tiny");
        assert!(
            p.join("expected.safetensors").is_file(),
            "fixture missing: {}",
            p.display()
        );
        p
    }

    #[test]
    fn check_passes_on_the_upstream_fixture_and_fails_on_a_corrupted_one() {
        assert_eq!(
            run(Cmd::Check {
                model_dir: upstream_tiny(),
                device: DeviceSpec::Cpu,
                dtype: "f32".into(),
            })
            .unwrap(),
            0
        );
        // Same fixture with one expected logit moved by 1e-3: FAIL, exit status 1.
        let t = tempfile::tempdir().unwrap();
        for f in [
            "config.json",
            "model.safetensors",
            "image0.png",
            "image1.png",
        ] {
            std::fs::copy(upstream_tiny().join(f), t.path().join(f)).unwrap();
        }
        let mut exp = candle_core::safetensors::load(
            upstream_tiny().join("expected.safetensors"),
            &Device::Cpu,
        )
        .unwrap();
        let logits = &exp["logits"];
        let bump = candle_core::Tensor::zeros(logits.shape(), DType::F32, &Device::Cpu)
            .unwrap()
            .slice_assign(
                &[0..1, 3..4, 7..8],
                &candle_core::Tensor::full(1e-3f32, (1, 1, 1), &Device::Cpu).unwrap(),
            )
            .unwrap();
        let bumped = (logits + bump).unwrap();
        exp.insert("logits".into(), bumped);
        candle_core::safetensors::save(&exp, t.path().join("expected.safetensors")).unwrap();
        assert_eq!(
            run(Cmd::Check {
                model_dir: t.path().to_path_buf(),
                device: DeviceSpec::Cpu,
                dtype: "f32".into(),
            })
            .unwrap(),
            1
        );
    }

    /// bf16 weights on the CPU pass at the half-precision tolerance (the same check a GPU
    /// runs with `--device cuda --dtype bf16`).
    #[test]
    fn check_passes_in_bf16_at_the_half_precision_tolerance() {
        let code = run(Cmd::Check {
            model_dir: upstream_tiny(),
            device: DeviceSpec::Cpu,
            dtype: "bf16".into(),
        })
        .unwrap();
        assert_eq!(code, 0);
    }

    #[test]
    fn check_and_bench_input_errors_are_clear() {
        let e = format!(
            "{:#}",
            run(Cmd::Check {
                model_dir: Path::new("/nonexistent/fixture").into(),
                device: DeviceSpec::Cpu,
                dtype: "f32".into(),
            })
            .unwrap_err()
        );
        assert!(e.contains("/nonexistent/fixture"), "{e}");
        let bench = |random_init: bool, dtype: &str| Cmd::Bench {
            model_dir: None,
            config: Some(upstream_tiny()),
            random_init,
            images: 1,
            image_side: 56,
            text: 2,
            new_tokens: 1,
            repeats: 1,
            dtype: dtype.into(),
            device: DeviceSpec::Cpu,
            json: true,
        };
        let e = run(bench(false, "f32")).unwrap_err().to_string();
        assert!(e.contains("--random-init"), "{e}");
        let e = run(bench(true, "f8")).unwrap_err().to_string();
        assert!(e.contains("f8"), "{e}");
        assert_eq!(run(bench(true, "f32")).unwrap(), 0);
    }
}
