//! Access to a CPU tensor's f32 storage without a copy.

use candle_core::{CpuStorage, Layout, Result, Storage, Tensor};

/// The contiguous f32 slice of a CPU storage seen through `layout`, or an error naming `what`.
pub(crate) fn f32_slice<'a>(s: &'a CpuStorage, layout: &Layout, what: &str) -> Result<&'a [f32]> {
    let CpuStorage::F32(v) = s else {
        candle_core::bail!(
            "{what}: expected f32, got {:?}",
            candle_core::backend::BackendStorage::dtype(s)
        );
    };
    match layout.contiguous_offsets() {
        Some((a, b)) => Ok(&v[a..b]),
        None => candle_core::bail!("{what}: expected a contiguous tensor"),
    }
}

/// Runs `f` on the f32 elements of a CPU tensor (made contiguous first if it is not), without
/// copying a contiguous one.
pub(crate) fn with_f32<R>(t: &Tensor, what: &str, f: impl FnOnce(&[f32]) -> R) -> Result<R> {
    let t = t.contiguous()?;
    let (storage, layout) = t.storage_and_layout();
    let Storage::Cpu(cpu) = &*storage else {
        candle_core::bail!("{what}: expected a CPU tensor");
    };
    Ok(f(f32_slice(cpu, layout, what)?))
}

/// Runs `f` on the f32 elements of several CPU tensors at once (see [`with_f32`]).
pub(crate) fn with_f32s<const N: usize, R>(
    ts: [&Tensor; N],
    what: &str,
    f: impl FnOnce([&[f32]; N]) -> R,
) -> Result<R> {
    let cont = ts
        .iter()
        .map(|t| t.contiguous())
        .collect::<Result<Vec<_>>>()?;
    let guards: Vec<_> = cont.iter().map(|t| t.storage_and_layout()).collect();
    let mut slices: [&[f32]; N] = [&[]; N];
    for (slot, (storage, layout)) in slices.iter_mut().zip(&guards) {
        let Storage::Cpu(cpu) = &**storage else {
            candle_core::bail!("{what}: expected CPU tensors");
        };
        *slot = f32_slice(cpu, layout, what)?;
    }
    Ok(f(slices))
}
