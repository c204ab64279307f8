//! A raw pointer that parallel tasks may share for disjoint writes.

/// A raw pointer that rayon tasks may share, for kernels whose tasks each write elements no
/// other task touches (disjoint rows, column blocks or output segments of one buffer). The
/// caller's `unsafe` blocks carry the proof of disjointness.
#[derive(Clone, Copy)]
pub struct SyncPtr(pub *mut f32);
// SAFETY: used only for disjoint writes inside one parallel loop (see the type's doc).
unsafe impl Send for SyncPtr {}
// SAFETY: as above.
unsafe impl Sync for SyncPtr {}
impl SyncPtr {
    /// The pointer (a method, so that closures capture the whole `Sync` wrapper).
    pub fn get(self) -> *mut f32 {
        self.0
    }
}
