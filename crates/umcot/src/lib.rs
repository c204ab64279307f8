//! The FantasyVLN method: UM-CoT sample preparation (slices, the one prompt builder shared by
//! training and inference, augmentation, textual-CoT annotators, VAR tokens for visual CoT, the
//! sample store and its exports).
//!
//! Data flow of `prepare` ([`prepare::run`]): an LH-VLN dataset directory is walked with
//! [`source`], each expert trajectory is cut into k = 5 action chunks by [`slice`], optionally
//! perturbed by [`augment`], annotated with a T-CoT text by an [`annotate::Annotator`], its future
//! front views are tokenised by a [`vcot::FutureEncoder`], and the result is appended to a
//! [`store::SampleStore`]. [`export`] writes ms-swift JSONL, [`stats`] measures token lengths.

pub mod annotate;
pub mod augment;
pub mod export;
pub mod mirror;
pub mod navmodel;
pub mod policy;
pub mod prepare;
pub mod pretrain;
pub mod progress;
pub mod prompt;
pub mod slice;
pub mod source;
pub mod stats;
pub mod store;
pub mod tiny_tokenizer;
pub mod tokens;
pub mod train;
pub mod vcot;
pub mod vocab;

pub use prompt::{build_answer, build_user_prompt, Mode, PromptInput, WINDOW_SIZE};
pub use slice::{RawSlice, SliceParams};
pub use store::{Sample, SampleStore};
