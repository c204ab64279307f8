//! AdamW in a data-parallel group: the gradients averaged over the ranks before each step (one
//! flat all-reduce, with a flag per parameter) and rank 0's parameters given to every rank.

use anyhow::{Context, Result};
use candle_core::{DType, Tensor};

use super::{AdamW, Grads};

impl AdamW {
    /// Averages the gradients over the ranks of `c` before every [`AdamW::clipped_step`]
    /// (data-parallel training, [`crate::train::dist`]); at world size 1 nothing changes.
    pub fn set_collective(&mut self, c: Box<dyn crate::train::dist::Collective>) {
        self.collective = Some(c);
    }

    /// The data-parallel group set by [`AdamW::set_collective`], if any.
    pub fn collective_mut(
        &mut self,
    ) -> Option<&mut (dyn crate::train::dist::Collective + 'static)> {
        self.collective.as_deref_mut()
    }

    /// Gives every rank rank 0's parameter values (a no-op without a group of several ranks):
    /// seeded initialisation agrees anyway, this makes it certain.
    pub fn broadcast_params_from_rank0(&mut self) -> Result<()> {
        let Some(c) = self.collective.as_deref_mut() else {
            return Ok(());
        };
        if c.world_size() == 1 {
            return Ok(());
        }
        let keep = if c.rank() == 0 { 1.0 } else { 0.0 };
        for (name, slot) in &self.slots {
            let p = slot.var.as_tensor();
            let mine = (p.to_dtype(DType::F32)? * keep)?;
            let p0 = c
                .all_reduce_sum(&mine)
                .with_context(|| format!("broadcasting {name} from rank 0"))?;
            slot.var.set(&p0.to_dtype(p.dtype())?)?;
        }
        Ok(())
    }

    /// The mean over the group's ranks of each rank's `grads` (summed over its micro-batches),
    /// in f32, as one flat buffer per step. A parameter keeps a gradient when any rank had one
    /// (a flag per parameter travels with the buffer); the others get none, as on one process.
    pub(super) fn reduce_grads(&mut self, grads: &Grads) -> Result<Option<Grads>> {
        let Some(c) = self.collective.as_deref_mut() else {
            return Ok(None);
        };
        let world = c.world_size();
        if c.is_single() {
            return Ok(None);
        }
        let dev = match self.slots.values().next() {
            Some(s) => s.var.device().clone(),
            None => return Ok(Some(Grads::new())),
        };
        let mut parts = Vec::with_capacity(self.slots.len() + 1);
        let mut flags = Vec::with_capacity(self.slots.len());
        for (name, slot) in &self.slots {
            match grads.get(name) {
                Some(g) => {
                    parts.push(g.to_dtype(DType::F32)?.flatten_all()?);
                    flags.push(1f32);
                }
                None => {
                    parts.push(Tensor::zeros(slot.var.elem_count(), DType::F32, &dev)?);
                    flags.push(0f32);
                }
            }
        }
        let n_flags = flags.len();
        parts.push(Tensor::from_vec(flags, n_flags, &dev)?);
        let flat = Tensor::cat(&parts, 0)?;
        let sum = c
            .all_reduce_sum(&flat)
            .context("all-reducing the gradients")?;
        let total = sum.dim(0)?;
        let present = sum.narrow(0, total - n_flags, n_flags)?.to_vec1::<f32>()?;
        let mean = (sum / world as f64)?;
        let mut out = Grads::new();
        let mut off = 0;
        for ((name, slot), flag) in self.slots.iter().zip(present) {
            let n = slot.var.elem_count();
            if flag > 0.0 {
                out.insert(
                    name.clone(),
                    mean.narrow(0, off, n)?.reshape(slot.var.dims())?,
                );
            }
            off += n;
        }
        Ok(Some(out))
    }
}
