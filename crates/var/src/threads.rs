//! Whether the tokenizer's CPU kernels may spread one call over rayon's threads.
//!
//! [`crate::VqVae::encode_tensor`] runs the images of a batch as one sub-batch per thread, each
//! start to finish on its thread (every op of the encoder and the quantizer, candle's
//! element-wise ones included, which `qwen25vl::runtime::tune` keeps on one thread). Inside such
//! a sub-batch the kernels of [`crate::conv`], [`crate::norm`] and [`crate::quant`] run serially:
//! the threads are already busy, and splitting again only adds task overhead.

use std::cell::Cell;

thread_local! {
    static SERIAL: Cell<bool> = const { Cell::new(false) };
}

/// Runs `f` with this thread's kernels kept serial (see the module docs); nests, and restores
/// the previous setting on return or unwind.
pub fn serial<R>(f: impl FnOnce() -> R) -> R {
    struct Restore(bool);
    impl Drop for Restore {
        fn drop(&mut self) {
            SERIAL.with(|s| s.set(self.0));
        }
    }
    let _restore = Restore(SERIAL.with(|s| s.replace(true)));
    f()
}

/// The threads a kernel called here may use: 1 inside [`serial`], else rayon's pool size.
pub fn available() -> usize {
    if SERIAL.with(|s| s.get()) {
        1
    } else {
        rayon::current_num_threads()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn serial_nests_and_restores() {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(2)
            .build()
            .unwrap();
        pool.install(|| {
            assert_eq!(available(), 2);
            serial(|| {
                assert_eq!(available(), 1);
                serial(|| assert_eq!(available(), 1));
                assert_eq!(available(), 1);
            });
            assert_eq!(available(), 2);
            let r = std::panic::catch_unwind(|| serial(|| panic!("unwinds")));
            assert!(r.is_err());
            assert_eq!(available(), 2);
        });
    }
}
