//! The learning-rate schedule: cosine decay to zero after a linear warmup.

/// Cosine decay to zero after a linear warmup (transformers' `get_cosine_schedule_with_warmup`).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct CosineSchedule {
    /// Optimizer steps of linear warmup from 0 to the peak.
    pub warmup_steps: usize,
    /// Total optimizer steps.
    pub total_steps: usize,
}

impl CosineSchedule {
    /// A schedule over `total_steps` with `warmup_ratio` of them warming up (rounded up, as
    /// `math.ceil(total * ratio)` in transformers).
    pub fn with_ratio(total_steps: usize, warmup_ratio: f64) -> Self {
        let warmup_steps = (total_steps as f64 * warmup_ratio).ceil() as usize;
        Self {
            warmup_steps,
            total_steps,
        }
    }

    /// The learning-rate multiplier at optimizer step `step` (0-based, before the update).
    pub fn factor(&self, step: usize) -> f64 {
        if step < self.warmup_steps {
            return step as f64 / self.warmup_steps.max(1) as f64;
        }
        let span = self.total_steps.saturating_sub(self.warmup_steps).max(1);
        let progress = (step - self.warmup_steps) as f64 / span as f64;
        (0.5 * (1.0 + (std::f64::consts::PI * progress.min(1.0)).cos())).max(0.0)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cosine_schedule_warms_up_then_decays_to_zero() {
        let s = CosineSchedule::with_ratio(100, 0.05);
        assert_eq!(s.warmup_steps, 5);
        assert_eq!(s.factor(0), 0.0);
        assert!((s.factor(5) - 1.0).abs() < 1e-12);
        assert!((s.factor(5 + 95 / 2) - 0.5).abs() < 0.02);
        assert!(s.factor(100) < 1e-12);
    }
}
