//! The frames a run feeds the model, prepared once: the frozen tower's merged embeddings or,
//! with trainable vision adapters, the preprocessed patches.

use std::collections::HashMap;

use anyhow::Result;
use candle_core::Tensor;
use qwen25vl::Grid;

use super::runloop::progress_bar;
use crate::navmodel::NavModel;
use crate::store::SampleStore;

/// What the batches feed the model per frame hash, with the frame's grid: merged embeddings
/// of the frozen tower, or (`pixels`) preprocessed patches for a trainable one.
pub(super) struct Frames {
    pub(super) by_hash: HashMap<String, (Tensor, Grid)>,
    pub(super) pixels: bool,
}

/// Every usable sample's unique frame keys, deduplicated, in first-use order; with `mirror`
/// each frame's mirror image too ([`crate::mirror::MIRROR_KEY`]).
fn unique_frames(store: &SampleStore, usable: &[usize], mirror: bool) -> Vec<String> {
    let mut keys = Vec::new();
    let mut seen = std::collections::HashSet::new();
    for &i in usable {
        for r in store.samples()[i].images() {
            if seen.insert(r.hash.as_str()) {
                keys.push(r.hash.clone());
            }
        }
    }
    if mirror {
        let mirrored: Vec<String> = keys
            .iter()
            .map(|k| format!("{k}{}", crate::mirror::MIRROR_KEY))
            .collect();
        keys.extend(mirrored);
    }
    keys
}

/// The frame a key names: a stored image, or the mirror image of one.
fn load_frame(store: &SampleStore, key: &str) -> Result<image::RgbImage> {
    let (hash, mirrored) = crate::mirror::base_key(key);
    let img = store.load_image(&crate::store::ImageRef {
        hash: hash.to_string(),
        src: String::new(),
    })?;
    Ok(if mirrored {
        crate::mirror::mirror_image(&img)
    } else {
        img
    })
}

/// Prepares every frame once: with a frozen tower its merged embeddings, with trainable vision
/// adapters (`lora_vision`) its patches `[n_patches, patch_dim]`, encoded in each step's graph.
/// With `mirror`, every frame's mirror image as well ([`crate::mirror`]).
pub(super) fn frame_store(
    nav: &mut NavModel,
    store: &SampleStore,
    usable: &[usize],
    mirror: bool,
    progress: bool,
) -> Result<Frames> {
    let pixels = nav.spec.lora_vision;
    let refs = unique_frames(store, usable, mirror);
    let bar = progress_bar(
        progress,
        refs.len(),
        if pixels { "patches" } else { "vision" },
        "{prefix} [{bar:30}] {pos}/{len} frames {per_sec}",
    );
    // Rows per grid cell: one per patch, or one per merged token.
    let per_row = if pixels {
        1
    } else {
        nav.model.config().vision.merge_unit()
    };
    let mut by_hash = HashMap::with_capacity(refs.len());
    for chunk in refs.chunks(64) {
        let imgs: Vec<image::RgbImage> = chunk
            .iter()
            .map(|k| load_frame(store, k))
            .collect::<Result<_>>()?;
        let (rows, grids) = if pixels {
            nav.processor.preprocess_batch(&imgs, nav.model.device())?
        } else {
            let views: Vec<&image::RgbImage> = imgs.iter().collect();
            let out = nav.embed_frames(&views)?;
            nav.clear_cache();
            out
        };
        let mut off = 0;
        for (r, g) in chunk.iter().zip(grids) {
            let n = g[0] * g[1] * g[2] / per_row;
            by_hash.insert(r.clone(), (rows.narrow(0, off, n)?, g));
            off += n;
        }
        bar.inc(chunk.len() as u64);
    }
    bar.finish_and_clear();
    Ok(Frames { by_hash, pixels })
}
