//! The assets built into the binary: the domain VAR tokenizer and the perception base, the
//! `--vqvae` and `--base` flags that default to them, and the writing of the base to disk.

use std::path::{Path, PathBuf};

use anyhow::Context;

/// The domain VAR tokenizer shipped in the repository (trained on embedded-simulator views,
/// `assets/var_domain/`), built into the binary so that an installed `fantasyvln` has it
/// wherever it runs.
pub const DOMAIN_VQVAE: &[u8] =
    include_bytes!("../../../../../assets/var_domain/vqvae.safetensors");

/// The name the built-in domain tokenizer goes by in messages and sample-store manifests.
pub const DOMAIN_VQVAE_NAME: &str = "built-in assets/var_domain/vqvae.safetensors";

/// The help text of the `--vqvae` flags that default to the built-in domain tokenizer.
pub const VQVAE_HELP: &str = "The VAR tokenizer for the V-CoT tokens (.pth or .safetensors); \
    default: the domain tokenizer built into this binary (assets/var_domain/vqvae.safetensors \
    of the source tree it was built from)";

/// The VAR tokenizer of `--vqvae` (VAR's full 10-scale schedule), or the built-in domain one
/// when the flag is absent.
pub fn vqvae_encoder(path: Option<&Path>) -> anyhow::Result<umcot::vcot::VqVaeEncoder> {
    let cpu = candle_core::Device::Cpu;
    match path {
        Some(p) => umcot::vcot::VqVaeEncoder::load(p, &cpu),
        None => umcot::vcot::VqVaeEncoder::from_safetensors_bytes(
            DOMAIN_VQVAE,
            Path::new(DOMAIN_VQVAE_NAME),
            &cpu,
            &umcot::vcot::VAR_PATCH_NUMS,
        ),
    }
}

/// The perception base shipped in the repository (`assets/perception_base/`: `fantasyvln
/// pretrain` on 1000 arena houses outside every dataset, its command and held-out scores in its
/// README), built into the binary file by file so that an installed `fantasyvln` has it.
pub const BUILTIN_BASE: [(&str, &[u8]); 5] = [
    (
        "adapter_config.json",
        include_bytes!("../../../../../assets/perception_base/adapter_config.json"),
    ),
    (
        "adapter_model.safetensors",
        include_bytes!("../../../../../assets/perception_base/adapter_model.safetensors"),
    ),
    (
        "base_config.json",
        include_bytes!("../../../../../assets/perception_base/base_config.json"),
    ),
    (
        "nav_model.json",
        include_bytes!("../../../../../assets/perception_base/nav_model.json"),
    ),
    (
        "tokenizer.json",
        include_bytes!("../../../../../assets/perception_base/tokenizer.json"),
    ),
];

/// The help text of the `--base` flags.
pub const BASE_HELP: &str = "The base the policy is fine-tuned from: `builtin` (the default: the \
    perception base built into this binary, assets/perception_base/, written to \
    OUT/perception_base; navigation steps in 1000 other houses; chosen on the validation \
    dataset, where the policy fine-tuned from it scores ISR 14.9 / 15.2 at its last two \
    checkpoints against 12.6 from `none`, docs/EXPERIMENTS.md), `none` (the random-init tiny \
    model) or a `fantasyvln pretrain` output (`P/base`)";

/// The folder of the `--base` value, checked but nothing written: `builtin` (the shipped
/// perception base, to be written into `out/perception_base` by [`ensure_base`], where the
/// run's checkpoints find it), `none` (the random-init tiny model) or a `fantasyvln pretrain`
/// output directory (its `base/`, or one of its checkpoints' `model/`).
pub fn base_adapter(value: &str, out: &Path) -> anyhow::Result<Option<PathBuf>> {
    match value {
        "none" => return Ok(None),
        "builtin" => return Ok(Some(builtin_base_dir(out))),
        _ => {}
    }
    let dir = PathBuf::from(value);
    if !dir.join(umcot::navmodel::SPEC_FILE).exists() {
        anyhow::bail!(
            "--base {value}: not `builtin`, `none` or a `fantasyvln pretrain` base directory (no {})",
            umcot::navmodel::SPEC_FILE
        );
    }
    Ok(Some(dir))
}

/// Where `--base builtin` puts the shipped base under the output folder `out`.
fn builtin_base_dir(out: &Path) -> PathBuf {
    out.join("perception_base")
}

/// Writes the built-in base where [`base_adapter`] put it when `value` is `builtin` (nothing
/// otherwise): called once every setting is checked, so a bad flag writes nothing.
pub fn ensure_base(value: &str, out: &Path) -> anyhow::Result<()> {
    if value == "builtin" {
        write_builtin_base(&builtin_base_dir(out))?;
    }
    Ok(())
}

/// Writes the built-in perception base into `dir` (each file atomically, and only where it
/// differs, so a rerun leaves a good copy alone and mends a damaged one).
pub fn write_builtin_base(dir: &Path) -> anyhow::Result<PathBuf> {
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    for (name, bytes) in BUILTIN_BASE {
        let path = dir.join(name);
        if std::fs::read(&path).ok().as_deref() != Some(bytes) {
            durable::write_atomic(&path, bytes)?;
        }
    }
    Ok(dir.to_path_buf())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::cmd::quickstart::quickstart_config;
    use umcot::train::Alignment;
    use umcot::vcot::FutureEncoder;

    /// `--base builtin` writes the shipped files, a rerun mends a damaged copy, and the result
    /// is a base the tiny policy builds on.
    #[test]
    fn the_built_in_base_is_written_mended_and_usable() -> anyhow::Result<()> {
        let tmp = tempfile::tempdir()?;
        let dir = base_adapter("builtin", tmp.path())?.expect("a base");
        assert_eq!(dir, tmp.path().join("perception_base"));
        assert!(
            !dir.exists(),
            "resolving --base builtin wrote {}",
            dir.display()
        );
        ensure_base("builtin", tmp.path())?;
        let asset = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../assets/perception_base");
        for (name, bytes) in BUILTIN_BASE {
            assert_eq!(
                std::fs::read(dir.join(name))?,
                std::fs::read(asset.join(name))?,
                "{name}"
            );
            assert_eq!(std::fs::read(dir.join(name))?, bytes, "{name}");
        }
        std::fs::write(dir.join("nav_model.json"), b"{")?;
        ensure_base("builtin", tmp.path())?;
        let spec = BUILTIN_BASE
            .iter()
            .find(|(name, _)| *name == "nav_model.json");
        assert_eq!(
            std::fs::read(dir.join("nav_model.json"))?,
            spec.expect("listed").1
        );
        let cfg = quickstart_config(
            &tmp.path().join("s"),
            &tmp.path().join("r"),
            1,
            Alignment::Paper,
            Some(dir),
        );
        umcot::navmodel::NavModel::new(&cfg.model, &candle_core::Device::Cpu)?;
        assert!(base_adapter("nowhere", tmp.path()).is_err());
        assert_eq!(base_adapter("none", tmp.path())?, None);
        Ok(())
    }

    #[test]
    fn the_built_in_domain_tokenizer_is_the_shipped_asset() {
        let built_in = vqvae_encoder(None).unwrap();
        let asset =
            Path::new(env!("CARGO_MANIFEST_DIR")).join("../../assets/var_domain/vqvae.safetensors");
        let file = vqvae_encoder(Some(&asset)).unwrap();
        let hash = |e: &umcot::vcot::VqVaeEncoder| {
            let d = e.describe();
            d[d.find("sha256 ").expect("a hash") + 7..].to_string()
        };
        assert!(
            built_in.describe().starts_with(DOMAIN_VQVAE_NAME),
            "{}",
            built_in.describe()
        );
        assert_eq!(hash(&built_in), hash(&file));
        assert_eq!(built_in.image_size(), file.image_size());
        let Err(e) = vqvae_encoder(Some(Path::new("/no/such/vqvae.pth"))) else {
            panic!("a missing --vqvae file loads");
        };
        let e = format!("{e:#}");
        assert!(e.contains("/no/such/vqvae.pth"), "{e}");
    }
}
