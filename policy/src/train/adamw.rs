//! AdamW (decoupled weight decay, bias-corrected moments, as optax's `adamw` that openpi
//! trains with) whose state can be saved and restored: candle-nn's `AdamW` keeps its moments
//! private, and a resumed run must continue from the same moments to give the same weights.

use candle_core::{Result, Tensor, Var};
use serde::{Deserialize, Serialize};

#[derive(Debug, Clone, Copy, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct AdamWConfig {
    #[serde(default = "default_beta1")]
    pub beta1: f64,
    #[serde(default = "default_beta2")]
    pub beta2: f64,
    #[serde(default = "default_eps")]
    pub eps: f64,
    /// Decoupled decay, applied to matrices only (not to biases, norms or 1-D queries).
    #[serde(default = "default_weight_decay")]
    pub weight_decay: f64,
}

fn default_beta1() -> f64 {
    0.9
}
fn default_beta2() -> f64 {
    0.95
}
fn default_eps() -> f64 {
    1e-8
}
fn default_weight_decay() -> f64 {
    1e-10
}

impl Default for AdamWConfig {
    /// openpi's `AdamW` defaults (b1 0.9, b2 0.95, eps 1e-8, weight decay 1e-10).
    fn default() -> Self {
        Self { beta1: default_beta1(), beta2: default_beta2(), eps: default_eps(), weight_decay: default_weight_decay() }
    }
}

/// Moments of one variable.
pub struct Moments {
    pub m: Tensor,
    pub v: Tensor,
}

pub struct AdamW {
    pub cfg: AdamWConfig,
    /// Updates applied so far (the bias correction's t).
    pub step: u64,
    /// One entry per variable, in the order `step` receives them.
    pub moments: Vec<Moments>,
}

impl AdamW {
    pub fn new(cfg: AdamWConfig, vars: &[Var]) -> Result<Self> {
        let moments = vars.iter().map(|v| Ok(Moments { m: v.zeros_like()?, v: v.zeros_like()? })).collect::<Result<_>>()?;
        Ok(Self { cfg, step: 0, moments })
    }

    /// One update at learning rate `lr`; `grads[i]` belongs to `vars[i]` (`None`: no gradient
    /// reached it, so it and its moments stay as they are).
    pub fn update(&mut self, vars: &[Var], grads: &[Option<Tensor>], lr: f64) -> Result<()> {
        assert_eq!(vars.len(), self.moments.len(), "AdamW built for another variable list");
        self.step += 1;
        let c = self.cfg;
        let bc1 = 1.0 - c.beta1.powi(self.step as i32);
        let bc2 = 1.0 - c.beta2.powi(self.step as i32);
        for ((var, grad), mo) in vars.iter().zip(grads).zip(self.moments.iter_mut()) {
            let Some(g) = grad else { continue };
            mo.m = ((&mo.m * c.beta1)? + (g * (1.0 - c.beta1))?)?;
            mo.v = ((&mo.v * c.beta2)? + (g.sqr()? * (1.0 - c.beta2))?)?;
            let m_hat = (&mo.m / bc1)?;
            let v_hat = (&mo.v / bc2)?;
            let mut delta = (m_hat / (v_hat.sqrt()? + c.eps)?)?;
            if var.rank() >= 2 && c.weight_decay != 0.0 {
                delta = (delta + (var.as_tensor() * c.weight_decay)?)?;
            }
            var.set(&(var.as_tensor() - (delta * lr)?)?)?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    #[test]
    fn first_steps_match_the_closed_form() {
        // Step 1 of Adam moves every coordinate by lr * g / (|g| + eps') = lr * sign(g).
        let dev = Device::Cpu;
        let var = Var::from_tensor(&Tensor::new(&[[1.0f32, -2.0], [0.5, 3.0]], &dev).unwrap()).unwrap();
        let cfg = AdamWConfig { weight_decay: 0.1, ..Default::default() };
        let mut opt = AdamW::new(cfg, std::slice::from_ref(&var)).unwrap();
        let g = Tensor::new(&[[0.5f32, -0.1], [2.0, 0.0]], &dev).unwrap();
        opt.update(std::slice::from_ref(&var), &[Some(g.clone())], 0.01).unwrap();
        let got = var.as_tensor().to_vec2::<f32>().unwrap();
        let want = [[1.0 - 0.01 * (1.0 + 0.1), -2.0 - 0.01 * (-1.0 - 0.2)], [0.5 - 0.01 * (1.0 + 0.05), 3.0 - 0.01 * 0.3]];
        for (r, w) in got.iter().zip(want) {
            for (a, b) in r.iter().zip(w) {
                assert!((a - b).abs() < 1e-6, "{got:?} vs {want:?}");
            }
        }
        // Step 2 with the same gradient: m_hat = g, v_hat = g^2, the same move again.
        let before = var.as_tensor().to_vec2::<f32>().unwrap();
        opt.update(std::slice::from_ref(&var), &[Some(g)], 0.01).unwrap();
        let after = var.as_tensor().to_vec2::<f32>().unwrap();
        let moved = before[0][0] - after[0][0];
        assert!((moved - 0.01 * (1.0 + 0.1 * before[0][0])).abs() < 1e-6, "{moved}");
        assert_eq!(opt.step, 2);
        // No gradient: untouched.
        opt.update(std::slice::from_ref(&var), &[None], 0.01).unwrap();
        assert_eq!(var.as_tensor().to_vec2::<f32>().unwrap(), after);
    }
}
