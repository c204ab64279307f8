//! One trajectory's samples: its slices and their augmented copies (those not stored yet), every
//! view used stored once, the V-CoT tokens of the future views, the T-CoT annotations, and the
//! records appended in one write.

use std::collections::{HashMap, HashSet};
use std::io::Cursor;
use std::sync::{Arc, Mutex};

use anyhow::{Context, Result};
use image::RgbImage;
use rayon::prelude::*;

use super::{image_hash, slice_id, PrepareOptions, PrepareReport, RunFailure};
use crate::annotate::{
    annotate_batch, AnnotationCache, AnnotationInput, Annotator, TrajectoryMeta,
};
use crate::augment::perturbed_histories;
use crate::slice::{slice_actions, RawSlice, SliceParams};
use crate::source::{split_name, Split, Trajectory};
use crate::store::{image_path, write_atomic, ImageRef, Sample, StoreWriter};
use crate::vcot::{FutureEncoder, VarCache};

fn resize_png(img: &RgbImage, size: u32) -> Result<Vec<u8>> {
    let resized;
    let out = if size > 0 && (img.width() != size || img.height() != size) {
        resized = image::imageops::resize(img, size, size, image::imageops::FilterType::CatmullRom);
        &resized
    } else {
        img
    };
    let mut buf = Cursor::new(Vec::new());
    out.write_to(&mut buf, image::ImageFormat::Png)
        .context("encoding a stored image")?;
    Ok(buf.into_inner())
}

/// One loaded view: its content hash and (for front views needed by VAR) the source image.
struct LoadedView {
    hash: String,
    image: Option<RgbImage>,
}

#[allow(clippy::too_many_arguments)]
pub(super) fn prepare_trajectory(
    opts: &PrepareOptions,
    params: &SliceParams,
    traj: &Trajectory,
    store: &mut StoreWriter,
    var_cache: &mut VarCache,
    tcot_cache: &Mutex<AnnotationCache>,
    annotator: Option<&dyn Annotator>,
    encoder: &dyn FutureEncoder,
) -> Result<PrepareReport> {
    let mut report = PrepareReport::default();
    let actions: Vec<_> = traj.steps.iter().map(|s| s.action).collect();
    let raw = slice_actions(&actions, params);
    let retry = opts.retry_failed && annotator.is_some();
    // Base slices with their augmented histories, ids first (cheap), to skip finished work.
    struct Planned {
        raw: RawSlice,
        id: String,
        copies: Vec<Vec<usize>>,
    }
    let planned: Vec<Planned> = raw
        .into_iter()
        .map(|r| {
            let id = slice_id(&traj.task_dir, r.current, r.end());
            let copies = if opts.history_augment {
                perturbed_histories(&r.history, opts.seed, &id)
            } else {
                Vec::new()
            };
            Planned { raw: r, id, copies }
        })
        .filter(|p| {
            !store.has_sample(&p.id)
                || (1..=p.copies.len()).any(|k| !store.has_sample(&format!("{}-a{k}", p.id)))
                || (retry && store.tcot_failed(&p.id))
        })
        .collect();
    if planned.is_empty() {
        return Ok(report);
    }

    // Images: every (folder, view) used, decoded, hashed, resized and stored once.
    let mut needed: HashSet<(usize, usize)> = HashSet::new();
    let mut futures: HashSet<usize> = HashSet::new();
    for p in &planned {
        needed.extend(p.raw.history.iter().map(|&f| (f, 1)));
        needed.extend((0..3).map(|v| (p.raw.current, v)));
        needed.extend(p.raw.future.iter().map(|&f| (f, 1)));
        futures.extend(p.raw.future.iter().copied());
    }
    let mut needed: Vec<(usize, usize)> = needed.into_iter().collect();
    needed.sort_unstable();
    let dir = store.dir().to_path_buf();
    let loaded: Vec<Result<((usize, usize), LoadedView)>> = needed
        .par_iter()
        .map(|&(f, v)| {
            let path = traj.view_path(f, v);
            let img = image::open(&path)
                .with_context(|| format!("reading image {}", path.display()))?
                .to_rgb8();
            let hash = image_hash(&img);
            let target = image_path(&dir, &hash);
            if !target.is_file() {
                let png = resize_png(&img, opts.image_size)?;
                write_atomic(&target, &png).context(RunFailure("writing a stored image"))?;
            }
            let keep = v == 1 && futures.contains(&f);
            Ok((
                (f, v),
                LoadedView {
                    hash,
                    image: keep.then_some(img),
                },
            ))
        })
        .collect();
    let mut views: HashMap<(usize, usize), LoadedView> = HashMap::with_capacity(loaded.len());
    for r in loaded {
        let (k, lv) = r?;
        store.note_image(&lv.hash);
        views.insert(k, lv);
    }
    let href = |f: usize, v: usize| ImageRef {
        hash: views[&(f, v)].hash.clone(),
        src: traj.view_rel(f, v),
    };

    // V-CoT: encode the future front views missing from the cache, batched.
    let mut fut: Vec<usize> = futures.into_iter().collect();
    fut.sort_unstable();
    let to_encode: Vec<(String, &RgbImage)> = fut
        .iter()
        .map(|f| {
            let lv = &views[&(*f, 1)];
            (
                lv.hash.clone(),
                lv.image.as_ref().expect("future front views are kept"),
            )
        })
        .collect();
    report.var_encoded = var_cache
        .encode_missing(encoder, &opts.scales, &to_encode, opts.var_batch)
        .context(RunFailure("VAR encoding of the future views"))?;

    // T-CoT for the base slices.
    let tcot: Vec<Option<Result<String, String>>> = match annotator {
        None => vec![None; planned.len()],
        Some(a) => {
            let folders: Vec<String> = traj.steps.iter().map(|s| s.name.clone()).collect();
            let meta = match traj.meta_path() {
                Some(p) => Some(Arc::new(TrajectoryMeta::load(&p, &folders)?)),
                None => None,
            };
            let inputs: Vec<AnnotationInput> = planned
                .iter()
                .map(|p| AnnotationInput {
                    slice_id: p.id.clone(),
                    instruction: traj.instruction.clone(),
                    targets: traj.targets.clone(),
                    stop_count: p.raw.stop_count,
                    history: p
                        .raw
                        .history
                        .iter()
                        .map(|&f| traj.view_path(f, 1))
                        .collect(),
                    history_folders: p.raw.history.iter().map(|&f| folders[f].clone()).collect(),
                    current: (0..3).map(|v| traj.view_path(p.raw.current, v)).collect(),
                    current_folder: folders[p.raw.current].clone(),
                    future_folders: p.raw.future.iter().map(|&f| folders[f].clone()).collect(),
                    actions: p.raw.actions.clone(),
                    meta: meta.clone(),
                })
                .collect();
            let (outcomes, stats) = annotate_batch(
                a,
                &inputs,
                tcot_cache,
                opts.concurrency,
                opts.retry_failed,
                None,
            )
            .context(RunFailure("writing the annotation cache"))?;
            report.annotated = stats.annotated;
            report.annotations_cached = stats.cached;
            report.annotation_failures = outcomes.iter().filter(|o| o.is_err()).count();
            outcomes.into_iter().map(Some).collect()
        }
    };

    // Records.
    let split = match lhvln::format::scene_number(&traj.scene) {
        Ok(n) => split_name(Split::of(n)).to_string(),
        Err(_) => split_name(opts.split).to_string(),
    };
    let mut samples = Vec::new();
    for (p, t) in planned.iter().zip(tcot) {
        let vcot: Vec<Vec<u32>> = p
            .raw
            .future
            .iter()
            .map(|f| {
                var_cache
                    .get(&views[&(*f, 1)].hash)
                    .cloned()
                    .expect("encoded above")
            })
            .collect();
        let (tcot, tcot_error) = match t {
            None => (None, None),
            Some(Ok(text)) => (Some(text), None),
            Some(Err(e)) => (None, Some(e)),
        };
        let base = Sample {
            slice_id: p.id.clone(),
            base_id: p.id.clone(),
            split: split.clone(),
            task_dir: traj.task_dir.clone(),
            scene: traj.scene.clone(),
            instruction: traj.instruction.clone(),
            offset: p.raw.offset,
            aug: 0,
            history: p.raw.history.iter().map(|&f| href(f, 1)).collect(),
            current: (0..3).map(|v| href(p.raw.current, v)).collect(),
            future: p.raw.future.iter().map(|&f| href(f, 1)).collect(),
            actions: p.raw.actions.clone(),
            stop_count: p.raw.stop_count,
            current_folder: traj.steps[p.raw.current].name.clone(),
            end_folder: traj.steps[p.raw.end()].name.clone(),
            tcot,
            tcot_error,
            vcot: Some(vcot),
        };
        for (k, h) in p.copies.iter().enumerate() {
            let mut c = base.clone();
            c.slice_id = format!("{}-a{}", p.id, k + 1);
            c.aug = k + 1;
            c.history = h.iter().map(|&f| href(f, 1)).collect();
            samples.push(c);
        }
        samples.insert(samples.len() - p.copies.len(), base);
    }
    report.slices = samples
        .iter()
        .filter(|s| s.aug == 0 && !store.has_sample(&s.slice_id))
        .count();
    report.samples = store
        .append(&samples)
        .context(RunFailure("appending to samples.jsonl"))?;
    Ok(report)
}
