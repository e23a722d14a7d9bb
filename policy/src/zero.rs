//! The zero policy: holds the arm still with the gripper open. A baseline for the harness
//! (every LIBERO task fails with it) and the policy the speed benchmark uses.

use crate::{Policy, PolicyObservation, PolicyOutput, PredictedDepth, Predictions};

/// Returns `horizon` copies of `[0, 0, 0, 0, 0, 0, -1]` (no motion, gripper open).
#[derive(Debug, Clone)]
pub struct ZeroPolicy {
    pub horizon: usize,
    /// Also return stand-in predictions (see [`ZeroPolicy::predicting`]).
    pub predict: bool,
}

/// Future points per predicted track: the chunk's steps plus the current one (GeoPredict's H+1).
pub const TRACK_POINTS: usize = 51;

impl ZeroPolicy {
    pub fn new(horizon: usize) -> Self {
        Self { horizon, predict: false }
    }

    /// The zero policy plus stand-in predictions, so the prediction views of a recording can
    /// be checked before GeoPredict exists: each keypoint's track stays where it is (which is
    /// what this policy does), and each camera's depth is the plane through the end effector
    /// parallel to the image.
    pub fn predicting(horizon: usize) -> Self {
        Self { horizon, predict: true }
    }

    fn predictions(obs: &PolicyObservation) -> Predictions {
        let tracks = obs.keypoints.iter().map(|p| vec![*p; TRACK_POINTS]).collect();
        let eef = obs.keypoints.last().copied().unwrap_or([0.0; 3]);
        let depth = obs
            .cameras
            .iter()
            .map(|c| {
                // Camera-frame z of the end effector: R^T (p - t), third row.
                let t = &c.cam_to_world;
                let z: f32 = (0..3).map(|i| t[i][2] * (eef[i] - t[i][3])).sum();
                PredictedDepth { camera: c.name.clone(), height: c.height, width: c.width, depth_m: vec![z; c.height * c.width] }
            })
            .collect();
        Predictions { tracks, depth }
    }
}

impl Policy for ZeroPolicy {
    fn name(&self) -> &str {
        if self.predict {
            "zero-predicting"
        } else {
            "zero"
        }
    }

    fn infer(&mut self, batch: &[PolicyObservation]) -> anyhow::Result<Vec<PolicyOutput>> {
        let hold = vec![0.0, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0];
        Ok(batch
            .iter()
            .map(|o| PolicyOutput {
                actions: vec![hold.clone(); self.horizon],
                predictions: self.predict.then(|| Self::predictions(o)),
            })
            .collect())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::CameraGeometry;

    fn obs() -> PolicyObservation {
        // A camera at (0, 0, 2) looking straight down: world -z is its +z.
        let cam = CameraGeometry {
            name: "top".into(),
            height: 2,
            width: 3,
            intrinsics: [[100.0, 0.0, 1.5], [0.0, 100.0, 1.0], [0.0, 0.0, 1.0]],
            cam_to_world: [[1.0, 0.0, 0.0, 0.0], [0.0, -1.0, 0.0, 0.0], [0.0, 0.0, -1.0, 2.0], [0.0, 0.0, 0.0, 1.0]],
        };
        let mut keypoints = vec![[0.1, 0.2, 0.3]; 7];
        keypoints.push([0.0, 0.0, 0.5]);
        PolicyObservation { images: vec![], state: vec![0.0; 8], prompt: "x".into(), keypoints, keypoint_history: vec![], cameras: vec![cam], noise_seed: 0 }
    }

    #[test]
    fn zero_policy_holds_still_with_gripper_open() {
        let out = ZeroPolicy::new(50).infer(&[obs(), obs()]).unwrap();
        assert_eq!(out.len(), 2);
        assert_eq!(out[0].actions.len(), 50);
        assert!(out[1].actions.iter().all(|a| a == &[0.0, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0]));
        assert!(out[0].predictions.is_none());
    }

    #[test]
    fn predicting_zero_policy_holds_tracks_and_predicts_the_eef_plane() {
        let out = ZeroPolicy::predicting(50).infer(&[obs()]).unwrap();
        let p = out[0].predictions.as_ref().unwrap();
        assert_eq!(p.tracks.len(), 8);
        assert!(p.tracks.iter().all(|t| t.len() == TRACK_POINTS));
        assert_eq!(p.tracks[7][50], [0.0, 0.0, 0.5]);
        assert_eq!((p.depth[0].camera.as_str(), p.depth[0].height, p.depth[0].width), ("top", 2, 3));
        // The end effector is 1.5 m below the camera.
        assert!(p.depth[0].depth_m.iter().all(|&d| (d - 1.5).abs() < 1e-6), "{:?}", p.depth[0].depth_m);
    }
}
