//! The base a policy network starts from: the preset's model (the `tiny` random init or a model
//! directory), the tokenizer and architecture a saved directory holds, and a domain base
//! (`model.base_adapter`) merged into the weights.

use std::path::Path;

use anyhow::{bail, Context, Result};
use candle_core::{Device, Tensor};
use qwen25vl::peft::read_adapter;
use qwen25vl::preprocess::ImageProcessor;
use qwen25vl::tokenizer::QwenTokenizer;
use qwen25vl::vocab::ExtendedVocab;
use qwen25vl::{Config, Qwen25VL};

use super::tiny::tiny_config_value;
use super::{tiny_tokenizer, ModelSpec, Preset, BASE_CONFIG_FILE, SPEC_FILE, TOKENIZER_FILE};

/// The tokenizer and, for `tiny`, the base architecture a directory written by
/// [`NavModel::save`] holds; `None` for a directory from before they were saved.
pub(super) fn saved_base(
    dir: &Path,
    spec: &ModelSpec,
) -> Result<Option<(QwenTokenizer, Option<serde_json::Value>)>> {
    let tok_path = dir.join(TOKENIZER_FILE);
    if !tok_path.is_file() {
        return Ok(None);
    }
    let tok = QwenTokenizer::from_file(&tok_path)?;
    let cfg = if spec.preset == Preset::Tiny {
        let path = dir.join(BASE_CONFIG_FILE);
        let text = std::fs::read_to_string(&path).with_context(|| {
            format!(
                "reading {} (saved beside {})",
                path.display(),
                tok_path.display()
            )
        })?;
        Some(serde_json::from_str(&text).with_context(|| format!("parsing {}", path.display()))?)
    } else {
        None
    };
    Ok(Some((tok, cfg)))
}

/// The base model of `spec`, its tokenizer and processor, and (for `tiny`) the architecture it
/// was built from. The tokenizer and architecture come from `saved` when that directory holds
/// them (a checkpoint, a domain base), else from the preset (for `tiny`, the tokenizer trained
/// in-process).
pub(super) fn base_model(
    spec: &ModelSpec,
    device: &Device,
    saved: Option<&Path>,
) -> Result<(
    Qwen25VL,
    QwenTokenizer,
    ImageProcessor,
    Option<serde_json::Value>,
)> {
    let dtype = spec.dtype.candle();
    let base = match &spec.base_adapter {
        Some(dir) => Some(base_spec(dir, spec)?),
        None => None,
    };
    let saved = match saved {
        Some(dir) => saved_base(dir, spec)?,
        None => None,
    };
    let (model, tokenizer, mut processor, base_config) = match spec.preset {
        Preset::Tiny => {
            let (tok, cfg_value) = match saved {
                Some((tok, Some(v))) => (tok, v),
                _ => {
                    let tok = tiny_tokenizer()?;
                    let v = tiny_config_value(&tok)?;
                    (tok, v)
                }
            };
            let cfg = Config::from_value(&cfg_value).context("the tiny base config")?;
            // A domain base was pretrained from the random weights of its own seed and init.
            let (seed, init) = match &base {
                Some(b) => (b.seed, b.init),
                None => (spec.seed, spec.init),
            };
            let model = Qwen25VL::random_init(&cfg, seed, init.random_init(), dtype, device)?;
            (model, tok, ImageProcessor::default(), Some(cfg_value))
        }
        Preset::Dir => {
            let dir = spec
                .model_dir
                .as_ref()
                .context("preset `dir` needs model_dir")?;
            let model = Qwen25VL::load(dir, dtype, device)?;
            let tok = match saved {
                Some((tok, _)) => tok,
                None => QwenTokenizer::from_model_dir(dir)?,
            };
            let pp = dir.join("preprocessor_config.json");
            let proc = if pp.exists() {
                ImageProcessor::from_json_file(&pp)?
            } else {
                ImageProcessor::default()
            };
            (model, tok, proc, None)
        }
    };
    let mut model = model;
    if let Some(dir) = &spec.base_adapter {
        merge_base_adapter(&mut model, dir)?;
    }
    let factor = processor.patch_size * processor.merge_size;
    if spec.image_side < factor || !spec.image_side.is_multiple_of(factor) {
        bail!(
            "image_side {} must be a positive multiple of {factor}",
            spec.image_side
        );
    }
    processor.max_pixels = spec.image_side * spec.image_side;
    processor.min_pixels = processor.min_pixels.min(processor.max_pixels);
    Ok((model, tokenizer, processor, base_config))
}

/// The spec a domain base was pretrained with; its preset must be `spec`'s.
pub(super) fn base_spec(dir: &Path, spec: &ModelSpec) -> Result<ModelSpec> {
    let path = dir.join(SPEC_FILE);
    let text = std::fs::read_to_string(&path).with_context(|| {
        format!(
            "model.base_adapter: reading {} (a `fantasyvln pretrain` output directory)",
            path.display()
        )
    })?;
    let base: ModelSpec =
        serde_json::from_str(&text).with_context(|| format!("parsing {}", path.display()))?;
    if base.preset != spec.preset {
        bail!(
            "model.base_adapter {} was pretrained on preset {}, not {}",
            dir.display(),
            base.preset,
            spec.preset
        );
    }
    if base.base_adapter.is_some() {
        bail!(
            "model.base_adapter {}: a base built on another base is not supported",
            dir.display()
        );
    }
    if base.image_side != spec.image_side {
        tracing::warn!(
            "model.base_adapter {} was pretrained on {}-pixel views, this model uses {}",
            dir.display(),
            base.image_side,
            spec.image_side
        );
    }
    Ok(base)
}

/// Folds the domain base in `dir` into `model`: its LoRA factors are merged into the weights
/// and its trained `lm_head` rows (PEFT trainable tokens covering the base vocabulary, see
/// [`crate::pretrain`]) replace the base rows. Its rows for the FantasyVLN tokens are installed
/// after the vocabulary is extended ([`base_token_rows`]).
pub(super) fn merge_base_adapter(model: &mut Qwen25VL, dir: &Path) -> Result<()> {
    let what = || format!("model.base_adapter {}", dir.display());
    let adapter = read_adapter(dir, model.device()).with_context(what)?;
    adapter.apply(model.linears_mut()).with_context(what)?;
    for (_, layer) in model.linears_mut() {
        layer.take_adapter(true)?;
    }
    let head = model.lm_head().weight.clone();
    let n_vocab = head.dim(0)?;
    if let Some(rows) = adapter.token_rows("lm_head", &head).with_context(what)? {
        if rows.n_base() < n_vocab {
            let w = rows.weight()?;
            if w.dim(0)? < n_vocab {
                bail!(
                    "{}: its lm_head rows end before the vocabulary's {n_vocab}",
                    what()
                );
            }
            model.lm_head_mut().weight = w.narrow(0, 0, n_vocab)?.contiguous()?;
        }
    }
    Ok(())
}

/// The domain base's rows for the tokens `vocab` adds (the gating pairs, `<|NAV|>`, the action
/// and VAR tokens), in the order `embed_tokens`, then `lm_head` when untied; `None` when the base
/// holds no rows for that whole range (a base of another vocabulary). A policy built on the base
/// then starts from the base's own function: a base pretrained inside the navigation prompt
/// (`pretrain --locate-form act`) reads its gating pair and `<|NAV|>` and writes its action
/// tokens with the rows it learnt them with, not with rows at the mean of the old ones.
pub(super) fn base_token_rows(dir: &Path, vocab: &ExtendedVocab) -> Result<Option<Vec<Tensor>>> {
    let what = || format!("model.base_adapter {}", dir.display());
    let matrices = [
        Some(("embed_tokens", &vocab.embed_tokens)),
        vocab.lm_head.as_ref().map(|r| ("lm_head", r)),
    ];
    let adapter = read_adapter(dir, vocab.embed_tokens.base.device()).with_context(what)?;
    let mut out = Vec::with_capacity(2);
    for (module, rows) in matrices.into_iter().flatten() {
        let full = rows.weight()?;
        let Some(saved) = adapter.token_rows(module, &full).with_context(what)? else {
            return Ok(None);
        };
        let (n_new, n_base) = (rows.rows(), rows.n_base());
        if saved.rows() != n_new || saved.n_base() > n_base {
            return Ok(None);
        }
        let w = saved.weight()?.to_dtype(candle_core::DType::F32)?;
        out.push(w.narrow(0, n_base, n_new - n_base)?.contiguous()?);
    }
    Ok(Some(out))
}
