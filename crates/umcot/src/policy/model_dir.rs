//! The model directory a `--checkpoint` path names: a model directory, a checkpoint step, the
//! `latest` pointer, the checkpoints directory or the run directory.

use std::path::Path;

use anyhow::{Context, Result};

/// The model directory a `--checkpoint` path names (see
/// [`PolicyAgent::load`](super::PolicyAgent::load)).
pub fn model_dir_of(path: &Path) -> Result<std::path::PathBuf> {
    use crate::navmodel::SPEC_FILE;
    use crate::train::checkpoint::CheckpointDir;
    let step = if path.is_file() && path.file_name().is_some_and(|n| n == "latest") {
        // The pointer names a step directory beside it.
        let root = path.parent().unwrap_or(Path::new("."));
        CheckpointDir::new(root).latest()?
    } else if path.join(SPEC_FILE).exists() || path.join("model").join(SPEC_FILE).exists() {
        Some(path.to_path_buf())
    } else if path.join("latest").is_file() {
        CheckpointDir::new(path).latest()?
    } else if path.join("checkpoints").is_dir() {
        CheckpointDir::new(path.join("checkpoints")).latest()?
    } else {
        Some(path.to_path_buf())
    };
    let step = step.with_context(|| format!("{}: no complete checkpoint", path.display()))?;
    Ok(if step.join(SPEC_FILE).exists() {
        step
    } else {
        step.join("model")
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `--checkpoint` accepts a step, its model directory, the `latest` pointer, the
    /// checkpoints directory and the run directory; the last three mean the newest step.
    #[test]
    fn checkpoint_paths_resolve_to_a_model_directory() -> Result<()> {
        let tmp = tempfile::tempdir()?;
        let ckpts = tmp.path().join("run/checkpoints");
        for step in ["step-00000002", "step-00000004"] {
            std::fs::create_dir_all(ckpts.join(step).join("model"))?;
            std::fs::write(
                ckpts
                    .join(step)
                    .join("model")
                    .join(crate::navmodel::SPEC_FILE),
                "{}",
            )?;
        }
        std::fs::write(ckpts.join("latest"), "step-00000004\n")?;
        let newest = ckpts.join("step-00000004/model");
        for p in [
            ckpts.join("latest"),
            ckpts.clone(),
            tmp.path().join("run"),
            ckpts.join("step-00000004"),
            newest.clone(),
        ] {
            assert_eq!(model_dir_of(&p)?, newest, "{}", p.display());
        }
        assert_eq!(
            model_dir_of(&ckpts.join("step-00000002"))?,
            ckpts.join("step-00000002/model")
        );
        std::fs::write(ckpts.join("latest"), "step-00000009\n")?;
        let e = format!("{:#}", model_dir_of(&ckpts).unwrap_err());
        assert!(e.contains("step-00000009"), "{e}");
        Ok(())
    }
}
