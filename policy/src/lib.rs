//! The policy side of geopredict-eval: what a policy receives, what it returns, and the
//! policies themselves. Nothing here knows about simulators; the harness turns simulator
//! observations into [`PolicyObservation`]s through the evaluation protocol.
//!
//! Main types: [`Policy`] (the trait every policy implements), [`PolicyObservation`],
//! [`PolicyOutput`], [`ZeroPolicy`] and [`Pi0Policy`] (pi0 in candle).
//!
//! Rooms, imports pointing down the list: `config` (the model's shape), `nn` (layers and
//! kernels) and `preprocess` (openpi's input conventions) → `geopredict` (GeoPredict's heads,
//! tracks, Gaussians, rasterizer) → `model` (SigLIP, Gemma, pi0) and `io` (checkpoint layouts,
//! tokenizer) → `train`, `golden` and the policies (`Pi0Policy`, `ZeroPolicy`).

pub mod config;
pub mod nn;
pub mod preprocess;

pub mod geopredict;
pub mod io;
pub mod model;

pub mod golden;
mod policy;
pub mod train;
mod zero;

pub use policy::{model_inputs, noise_for_seed, prompt_tokens, Pi0Policy, ROBOT_ACTION_DIM};
pub use zero::ZeroPolicy;

/// One camera image as the policy is fed it (after the protocol's image transform).
#[derive(Debug, Clone, PartialEq)]
pub struct PolicyImage {
    /// Model-side camera key, e.g. `base_0_rgb` or `left_wrist_0_rgb` (pi0's names).
    pub key: String,
    pub height: usize,
    pub width: usize,
    /// Row-major HxWx3 RGB bytes.
    pub rgb: Vec<u8>,
}

/// Everything a policy sees for one environment at one replanning point.
#[derive(Debug, Clone, PartialEq)]
pub struct PolicyObservation {
    pub images: Vec<PolicyImage>,
    /// Robot state as the protocol defines it (LIBERO openpi: 8-D eef pos, axis-angle, gripper).
    pub state: Vec<f32>,
    /// The task instruction.
    pub prompt: String,
    /// The 8 keypoints (7 arm joints + end effector) in world metres, now.
    pub keypoints: Vec<[f32; 3]>,
    /// The keypoints at this episode's earlier policy calls, oldest first (empty at the first
    /// call); GeoPredict's track encoder reads them.
    pub keypoint_history: Vec<Vec<[f32; 3]>>,
    /// Geometry of the env cameras, for policies that predict what a camera will see.
    pub cameras: Vec<CameraGeometry>,
    /// Seed for this request's sampling noise. The harness derives it from (episode, replan
    /// index), so results do not depend on worker count, batching or request order.
    pub noise_seed: u64,
}

/// One env camera: name, image size, intrinsics and pose (OpenCV axes: x right, y down, z forward).
#[derive(Debug, Clone, PartialEq)]
pub struct CameraGeometry {
    pub name: String,
    pub height: usize,
    pub width: usize,
    pub intrinsics: [[f32; 3]; 3],
    pub cam_to_world: [[f32; 4]; 4],
}

/// What a policy returns for one observation.
#[derive(Debug, Clone, PartialEq)]
pub struct PolicyOutput {
    /// Action chunk, `[horizon][action_dim]`, in the robot's action space (LIBERO: 7-D).
    pub actions: Vec<Vec<f32>>,
    /// What the policy predicts besides actions (GeoPredict's future tracks and depth), for
    /// logging only; `None` for policies that predict nothing else (pi0, zero).
    pub predictions: Option<Predictions>,
}

/// Auxiliary predictions a policy may return with its actions (GeoPredict).
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Predictions {
    /// Future 3D track of each keypoint, `[K][H+1]` points in world metres.
    pub tracks: Vec<Vec<[f32; 3]>>,
    /// Predicted depth per camera, rendered from the predicted Gaussians.
    pub depth: Vec<PredictedDepth>,
}

#[derive(Debug, Clone, PartialEq)]
pub struct PredictedDepth {
    /// The env camera the depth is rendered for, e.g. `agentview`.
    pub camera: String,
    pub height: usize,
    pub width: usize,
    /// Row-major metres.
    pub depth_m: Vec<f32>,
}

/// A policy: a batch of observations in, one action chunk per observation out.
pub trait Policy: Send {
    /// Short name stamped on results, e.g. `zero` or `pi0`.
    fn name(&self) -> &str;
    /// Computes one output per observation, in order.
    fn infer(&mut self, batch: &[PolicyObservation]) -> anyhow::Result<Vec<PolicyOutput>>;
    /// The image keys the policy reads, where it has fixed ones (a checkpoint's cameras), so
    /// the harness can refuse a protocol that feeds none of them.
    fn image_keys(&self) -> Option<&[String]> {
        None
    }
}
