//! The LH-VLN metrics exactly as `utils/metrics.py::NavigationMetrics` computes them and as
//! `train.py::validate_one_epoch` feeds them: SR, OSR, SPL (in steps), NE, ISR (micro-average, or
//! the paper's macro-average by switch), CSR, CGT (weights `gt_step`), TAR (D_s = 1 m) and the
//! challenge score `0.4 TAR + 0.2 (ISR + CSR + CGT)`, in the buckets `result`, `2`/`3`/`4`,
//! `spot`/`stretch` and `step`.
//!
//! The files: `record` (one episode's outcome, a line of `results.jsonl`, and its checks),
//! `navigation` (the accumulator of one bucket and its metrics) and `buckets` (the buckets of a
//! set of records and their table).

mod buckets;
mod navigation;
mod record;

pub use buckets::{accumulate, bucket_rank, compute_buckets, format_table};
pub use navigation::{challenge_score, tar_term, BucketMetrics, IsrMode, NavigationMetrics};
pub use record::{EpisodeRecord, MAX_COUNT};
