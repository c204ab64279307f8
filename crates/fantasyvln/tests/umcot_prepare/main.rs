//! End-to-end checks of `umcot::prepare` on a fresh embedded dataset (issue 5, "What it must
//! show"): the export against an independent re-derivation of every slice, the per-mode record
//! contents, resumption, the `openai` annotator against a local server (interrupted and
//! resumed without re-asking), garbage answers, and bad input.
//!
//! These live in the binary's crate, not in `umcot`'s, because they generate their dataset
//! with the embedded simulator: the method crate does not depend on `housesim`, not even for
//! its tests.
//!
//! The files: `prepare_support` (the embedded dataset, the stand-in encoder, the local server
//! and the re-derivation), `export` (the export and the records), `annotate` (the `openai`
//! annotator), `bad_input` and `encoders` (the V-CoT encoders).

mod annotate;
mod bad_input;
mod encoders;
mod export;
mod prepare_support;

use std::path::Path;

use umcot::prepare::PrepareOptions;
use umcot::source::Split;

/// Options of a run over the tiny dataset: every split, 32 px stored images, VAR batches of 8.
pub fn opts(data: &Path, out: &Path) -> PrepareOptions {
    let mut o = PrepareOptions::new(data, Split::All, out);
    o.image_size = 32;
    o.var_batch = 8;
    o
}
