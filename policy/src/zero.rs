//! The zero policy: holds the arm still with the gripper open. A baseline for the harness
//! (every LIBERO task fails with it) and the policy the speed benchmark uses.

use crate::{Policy, PolicyObservation, PolicyOutput};

/// Returns `horizon` copies of `[0, 0, 0, 0, 0, 0, -1]` (no motion, gripper open).
#[derive(Debug, Clone)]
pub struct ZeroPolicy {
    pub horizon: usize,
}

impl ZeroPolicy {
    pub fn new(horizon: usize) -> Self {
        Self { horizon }
    }
}

impl Policy for ZeroPolicy {
    fn name(&self) -> &str {
        "zero"
    }

    fn infer(&mut self, batch: &[PolicyObservation]) -> anyhow::Result<Vec<PolicyOutput>> {
        let hold = vec![0.0, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0];
        Ok(batch
            .iter()
            .map(|_| PolicyOutput { actions: vec![hold.clone(); self.horizon], predictions: None })
            .collect())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn zero_policy_holds_still_with_gripper_open() {
        let obs = PolicyObservation { images: vec![], state: vec![0.0; 8], prompt: "x".into(), noise_seed: 0 };
        let out = ZeroPolicy::new(50).infer(&[obs.clone(), obs]).unwrap();
        assert_eq!(out.len(), 2);
        assert_eq!(out[0].actions.len(), 50);
        assert!(out[1].actions.iter().all(|a| a == &[0.0, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0]));
    }
}
