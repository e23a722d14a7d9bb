//! Learning-rate schedule: linear warm-up then cosine decay, as openpi's
//! `CosineDecaySchedule` (optax `warmup_cosine_decay_schedule`).

use serde::{Deserialize, Serialize};

#[derive(Debug, Clone, Copy, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Schedule {
    pub warmup_steps: u64,
    pub peak_lr: f64,
    /// Step at which the cosine reaches `end_lr` (openpi: 30 000); constant after.
    pub decay_steps: u64,
    pub end_lr: f64,
}

impl Schedule {
    /// Learning rate of update `step` (0-based): from `peak / (warmup + 1)` linearly to
    /// `peak` over the warm-up, then `end + (peak - end) (1 + cos(pi f)) / 2`.
    pub fn lr(&self, step: u64) -> f64 {
        let init = self.peak_lr / (self.warmup_steps as f64 + 1.0);
        if step < self.warmup_steps {
            return init + (self.peak_lr - init) * step as f64 / self.warmup_steps as f64;
        }
        let span = self.decay_steps.saturating_sub(self.warmup_steps).max(1);
        let f = (step - self.warmup_steps).min(span) as f64 / span as f64;
        self.end_lr + (self.peak_lr - self.end_lr) * 0.5 * (1.0 + (std::f64::consts::PI * f).cos())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn warms_up_linearly_then_decays_to_the_end_value() {
        let s = Schedule { warmup_steps: 10, peak_lr: 1e-3, decay_steps: 110, end_lr: 1e-5 };
        assert!((s.lr(0) - 1e-3 / 11.0).abs() < 1e-12);
        assert!(s.lr(5) > s.lr(4) && s.lr(9) < 1e-3);
        assert!((s.lr(10) - 1e-3).abs() < 1e-12);
        assert!((s.lr(60) - (1e-5 + (1e-3 - 1e-5) * 0.5)).abs() < 1e-12, "half-way");
        assert!((s.lr(110) - 1e-5).abs() < 1e-12);
        assert_eq!(s.lr(500), s.lr(110));
        assert!((1..100).all(|i| s.lr(10 + i) <= s.lr(9 + i)));
    }
}
