//! `--device` on every model command: one parser, and without a GPU (or on a build without the
//! `cuda` feature) a clean one-line error that names the device, never a panic.

mod common;

use std::path::{Path, PathBuf};

fn fixtures() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../fixtures")
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

/// Runs `args`; returns (exit code, stderr).
fn outcome(args: &[&str]) -> (Option<i32>, String) {
    let out = common::bin()
        .args(args)
        .output()
        .expect("running fantasyvln");
    (
        out.status.code(),
        String::from_utf8_lossy(&out.stderr).to_string(),
    )
}

/// Whether this machine can open `cuda:0` with this build (then the commands would run).
fn gpu_here() -> bool {
    qwen25vl::device::DeviceSpec::Cuda(0).open().is_ok()
}

/// Every command with `--device cuda` exits with status 2 and one line naming the device and
/// what is missing (the `cuda` feature, or a usable GPU).
#[test]
fn cuda_without_a_gpu_is_one_clear_line_on_every_command() {
    if gpu_here() {
        eprintln!("a GPU is present: the commands would run; nothing to check here");
        return;
    }
    let fx = fixtures();
    let qwen = fx.join("qwen25vl_tiny");
    let var = fx.join("var");
    let tmp = tempfile::tempdir().unwrap();
    let cfg = tmp.path().join("train.toml");
    std::fs::write(
        &cfg,
        format!(
            "[data]\nsamples = \"{}\"\n[train]\ndevice = \"cuda\"\nout = \"{}\"\n",
            s(&tmp.path().join("no-samples")),
            s(&tmp.path().join("run"))
        ),
    )
    .unwrap();
    let results = tmp.path().join("results.jsonl");
    let commands: Vec<Vec<&str>> = vec![
        vec![
            "model",
            "check",
            "--model-dir",
            s(&qwen),
            "--device",
            "cuda",
        ],
        vec![
            "model",
            "bench",
            "--config",
            s(&qwen),
            "--random-init",
            "--device",
            "cuda",
        ],
        vec!["train", "bench", "--preset", "tiny", "--device", "cuda"],
        vec!["train", "--config", s(&cfg)],
        vec![
            "eval",
            "--data",
            "/nonexistent",
            "--agent",
            "random",
            "--out",
            s(&results),
            "--device",
            "cuda",
        ],
        vec![
            "policy",
            "bench",
            "--checkpoint",
            "/nonexistent",
            "--device",
            "cuda",
        ],
        vec!["var", "check", "--dir", s(&var), "--device", "cuda"],
    ];
    for args in &commands {
        let (code, err) = outcome(args);
        let line = err.trim_end();
        assert_eq!(code, Some(2), "{}: {err}", args.join(" "));
        assert!(!err.contains("panicked"), "{err}");
        assert_eq!(
            line.lines().count(),
            1,
            "{}: not one line:\n{err}",
            args.join(" ")
        );
        assert!(line.contains("cuda:0"), "{}: {line}", args.join(" "));
        if cfg!(feature = "cuda") {
            assert!(line.contains("no usable CUDA GPU"), "{line}");
        } else {
            assert!(line.contains("built without CUDA"), "{line}");
        }
    }
}

/// A malformed device is refused while parsing, with the value and the accepted forms.
#[test]
fn a_malformed_device_is_refused_with_its_value() {
    for args in [
        vec![
            "model",
            "bench",
            "--config",
            "x",
            "--random-init",
            "--device",
            "cuda:x",
        ],
        vec!["train", "bench", "--preset", "tiny", "--device", "gpu"],
        vec!["var", "check", "--device", "cuda:x"],
    ] {
        let (code, err) = outcome(&args);
        assert_eq!(code, Some(2), "{}: {err}", args.join(" "));
        let bad = args[args.iter().position(|a| *a == "--device").unwrap() + 1];
        assert!(err.contains(&format!("\"{bad}\"")), "{err}");
        assert!(err.contains("cuda:N"), "{err}");
    }
}

/// The 7B config `tools/gpu/check.sh` benchmarks parses, and its parameter counts are the
/// README memory plan's: 8.29 B in all, 80.7 M LoRA r32 parameters on the 7 linears of each
/// language-model layer, 29.5 M in the 4112 new rows of `embed_tokens` and `lm_head`.
#[test]
fn the_7b_config_has_the_memory_plans_counts() {
    let path =
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../../tools/gpu/qwen25vl_7b/config.json");
    let c = qwen25vl::Config::from_path(&path).unwrap();
    let (t, v) = (&c.text, &c.vision);
    let (h, i, kv) = (
        t.hidden_size,
        t.intermediate_size,
        t.num_key_value_heads * t.head_dim(),
    );
    let attn = h * h + h + 2 * (h * kv + kv) + h * h;
    let layer = attn + 3 * h * i + 2 * h;
    let lm = 2 * t.vocab_size * h + t.num_hidden_layers * layer + h;
    let (vh, vi) = (v.hidden_size, v.intermediate_size);
    let block = 3 * vh * vh + 3 * vh + vh * vh + vh + 3 * vh * vi + 2 * vi + vh + 2 * vh;
    let merged = vh * v.merge_unit();
    let vision = v.patch_dim() * vh
        + v.depth * block
        + vh
        + merged * merged
        + merged
        + merged * v.out_hidden_size
        + v.out_hidden_size;
    let total = lm + vision;
    assert!((8.28e9..8.30e9).contains(&(total as f64)), "{total}");
    let r = 32;
    let lora: usize = [(h, h), (h, kv), (h, kv), (h, h), (h, i), (h, i), (i, h)]
        .iter()
        .map(|(a, b)| r * (a + b))
        .sum::<usize>()
        * t.num_hidden_layers;
    assert!((80.6e6..80.8e6).contains(&(lora as f64)), "{lora}");
    let rows = 2 * 4112 * h;
    assert!((29.4e6..29.6e6).contains(&(rows as f64)), "{rows}");
}
