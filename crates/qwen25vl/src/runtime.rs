//! Process-wide settings that make candle's CPU path fast; call [`tune`] once, first thing in
//! `main` (before any tensor work), as the `fantasyvln` binary does.
//!
//! Measured on the tiny preset (README, "Engine speed"):
//! - glibc's malloc returns the large temporaries of every op to the kernel and faults fresh,
//!   zeroed pages in again on the next op (a third of T-CoT training time went to
//!   `clear_page_erms`). Raising the mmap and trim thresholds keeps freed memory in the heap;
//!   a single arena per two threads keeps the heap from fragmenting across rayon workers.
//!   mimalloc was measured too and was slower here than glibc tuned this way.
//! - candle 0.11 runs element-wise ops on its own barrier pool whose caller spin-waits for the
//!   workers; on a machine with other load the spinning thread burns the slice the worker
//!   needed (training 2-3x slower under load). One thread for element-wise ops (they are
//!   memory-bound) avoids it; matrix products and the fused ops still use every rayon thread.
//!   A user's own `CANDLE_NUM_THREADS` is kept.
//!
//! For A/B measurements, `FANTASYVLN_MALLOC=default` skips the malloc settings and
//! `FANTASYVLN_ATTENTION=composed` ([`composed_attention_forced`]) puts training back on the
//! composed attention with right-padded batches, the engine as it was before the fused op.

/// Whether `FANTASYVLN_ATTENTION=composed` asks for the composed attention (A/B runs only).
pub fn composed_attention_forced() -> bool {
    // Read once: every training forward asks.
    static FORCED: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    *FORCED.get_or_init(|| std::env::var("FANTASYVLN_ATTENTION").is_ok_and(|v| v == "composed"))
}

/// Applies the settings above. Idempotent; must run before candle starts its thread pools.
pub fn tune() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    if std::env::var("FANTASYVLN_MALLOC").map_or(true, |v| v != "default") {
        // SAFETY: mallopt only changes allocator parameters; called before other threads exist.
        unsafe {
            libc::mallopt(libc::M_MMAP_THRESHOLD, i32::MAX);
            libc::mallopt(libc::M_TRIM_THRESHOLD, i32::MAX);
            libc::mallopt(libc::M_ARENA_MAX, 2);
        }
    }
    if std::env::var_os("CANDLE_NUM_THREADS").is_none() {
        // Edition 2021: a safe call; done before any thread that reads the environment.
        std::env::set_var("CANDLE_NUM_THREADS", "1");
    }
}
