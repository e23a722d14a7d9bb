//! GeoPredict's heads on top of pi0 (paper Sec. 3): what it adds to the token sequence, what
//! it reads back from the LM's outputs, and its two extra losses.
//!
//! Token sequence (five blocks, bidirectional inside a block, causal across blocks):
//! `[images + text | K history tokens | K future track queries + N spatial queries | state |
//! H action tokens]`. Blocks 1-3 run through the PaliGemma LM weights (the prefix stream),
//! blocks 4-5 through the action expert. At inference blocks 1-4 are computed once per chunk
//! and cached (see [`crate::model::pi0::Pi0::prepare`]); the voxel decoder and rasterizer run only
//! in the losses and when predicted depth is asked for.
//!
//! Checkpoint tensors (under `geopredict.`; `W` = LM width, `Hd` = `track_hidden`, `C'` =
//! `decoder_dim`, `N` = coarse voxels, `[out, in]` weights with `[out]` biases):
//! - `track_encoder.point_mlp.fc1` `[Hd, 3]`, `.fc2` `[W, Hd]`; `track_encoder.history_query`
//!   `[W]`; `track_encoder.{q,k,v,out}_proj` `[W, W]`
//! - `future_track_queries` `[K, W]`; `track_decoder.mlp.fc1` `[Hd, W]`, `.fc2` `[3, Hd]`
//! - `spatial_queries` `[N, W]`
//! - `voxel_decoder.in_proj` `[C', W]`; `voxel_decoder.up.{0,1}` `[8 C', C']`;
//!   `voxel_decoder.gaussian_head` `[11 N_G, C']`; `voxel_decoder.refine.fc1` `[C', C']`,
//!   `.fc2` `[11 N_G', C']`
//!
//! The room holds the heads here and their parts: the trajectory encoder and decoder
//! ([`track`]), the spatial queries and voxel decoder ([`spatial`]), the Gaussian depth
//! rasterizer ([`rasterizer`]) and its differentiable op ([`render_op`]). Imports `config` and
//! `nn`; `model::pi0` assembles it.

pub mod rasterizer;
pub mod render_op;
pub mod spatial;
pub mod track;

use crate::config::{DepthSource, GeoConfig, LossWeights};
use crate::geopredict::rasterizer::Camera;
use crate::geopredict::render_op::{render_depth, workspace_mask};
use crate::geopredict::spatial::{refine_voxels, SpatialQueries, VoxelDecoder};
use crate::geopredict::track::{sinusoid, TrackDecoder, TrackEncoder, Workspace};
use candle_core::{DType, Result, Tensor};
use candle_nn::VarBuilder;

/// Where GeoPredict's tokens sit in the prefix stream (a count is 0 where an ablation turns
/// that part off).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GeoLayout {
    /// Index of the first GeoPredict token: `history` history tokens, then `future` future
    /// track queries, then `spatial` spatial queries.
    pub start: usize,
    pub history: usize,
    pub future: usize,
    pub spatial: usize,
}

impl GeoLayout {
    pub fn of(cfg: &GeoConfig, start: usize) -> Self {
        Self { start, history: cfg.history_tokens(), future: cfg.future_tokens(), spatial: cfg.spatial_tokens() }
    }
    pub fn future_start(&self) -> usize {
        self.start + self.history
    }
    pub fn spatial_start(&self) -> usize {
        self.start + self.history + self.future
    }
}

/// Ground truth of one camera at one future step `tau` of one example, seen from the
/// camera's pose at that step (a wrist camera moves with the arm).
#[derive(Debug, Clone)]
pub struct DepthTarget {
    pub tau: usize,
    pub camera: Camera,
    pub cam_to_world: [[f32; 4]; 4],
    /// `[height * width]` metres.
    pub depth: Vec<f32>,
}

/// Supervision for GeoPredict's two extra losses.
#[derive(Debug, Clone)]
pub struct GeoTargets {
    /// `[B, K, H+1, 3]` world metres: each keypoint now and at the H future steps.
    pub tracks: Tensor,
    /// `[B, H+1]`: 1 where step τ lies inside the episode, 0 past its end (no track loss
    /// there); `None`: every step is real.
    pub track_valid: Option<Tensor>,
    /// Per example, every supervised (camera, step); the paper supervises both cameras at
    /// every τ in 0..=H, a small config a few τ.
    pub depth: Vec<Vec<DepthTarget>>,
}

/// The denominators of `L_track` and `L_depth` ([`GeoHeads::norm`]).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct GeoNorm {
    pub track: f32,
    pub depth: f32,
}

/// The three losses and their weighted sum (scalars).
pub struct GeoLoss {
    pub action: Tensor,
    pub track: Tensor,
    pub depth: Tensor,
    pub total: Tensor,
}

/// The parts an ablation turns off are `None` and have no tensors in the checkpoint.
#[derive(Debug, Clone)]
pub struct GeoHeads {
    pub cfg: GeoConfig,
    track_encoder: Option<TrackEncoder>,
    future_queries: Option<Tensor>,
    track_decoder: Option<TrackDecoder>,
    spatial: Option<SpatialQueries>,
    voxel_decoder: Option<VoxelDecoder>,
    /// `PE^time` `[H+1, W]` (the track decoder's and the voxel decoder's).
    time_pe: Tensor,
}

impl GeoHeads {
    /// `width`/`heads`: the LM's; `horizon`: H. `vb` points at `geopredict`.
    pub fn new(cfg: &GeoConfig, width: usize, heads: usize, horizon: usize, vb: VarBuilder) -> Result<Self> {
        let depth = cfg.depth != DepthSource::None;
        Ok(Self {
            cfg: cfg.clone(),
            track_encoder: cfg.history.then(|| TrackEncoder::new(cfg, width, heads, vb.pp("track_encoder"))).transpose()?,
            future_queries: cfg.future_tracks.then(|| vb.get((cfg.num_keypoints, width), "future_track_queries")).transpose()?,
            track_decoder: cfg.future_tracks.then(|| TrackDecoder::new(cfg, width, horizon + 1, vb.pp("track_decoder"))).transpose()?,
            spatial: depth.then(|| SpatialQueries::new(cfg, width, vb.clone())).transpose()?,
            voxel_decoder: depth.then(|| VoxelDecoder::new(cfg, width, vb.pp("voxel_decoder"))).transpose()?,
            time_pe: Tensor::from_vec(sinusoid(horizon + 1, width), (horizon + 1, width), vb.device())?,
        })
    }

    /// Block 2 (`[B, K, W]` history tokens from `history` `[B, K, T, 3]`) and block 3
    /// (`[B, K + N, W]` future track and spatial queries); `None` for a block an ablation
    /// empties.
    pub fn blocks(&self, history: &Tensor) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let b = history.dim(0)?;
        let hist = self.track_encoder.as_ref().map(|e| e.forward(history)).transpose()?;
        let mut parts = Vec::new();
        if let Some(q) = &self.future_queries {
            parts.push(q.clone());
        }
        if let Some(sp) = &self.spatial {
            parts.push(sp.tokens()?);
        }
        let queries = if parts.is_empty() {
            None
        } else {
            let q = Tensor::cat(&parts, 0)?;
            Some(q.unsqueeze(0)?.broadcast_as((b, q.dim(0)?, q.dim(1)?))?.contiguous()?)
        };
        Ok((hist, queries))
    }

    /// Predicted tracks `[B, K, H+1, 3]` (world metres) from the LM's final-normed prefix
    /// output; `None` without future track queries.
    pub fn tracks(&self, prefix_out: &Tensor, layout: &GeoLayout) -> Result<Option<Tensor>> {
        match &self.track_decoder {
            Some(d) => d.forward(&prefix_out.narrow(1, layout.future_start(), layout.future)?).map(Some),
            None => Ok(None),
        }
    }

    /// `G^total` of example `b` at step `tau`: `[n, 11]` (initial Gaussians of every fine
    /// voxel, then the refined ones of the voxels holding a predicted keypoint).
    pub fn gaussians(&self, prefix_out: &Tensor, layout: &GeoLayout, b: usize, tau: usize, keypoints: &[[f32; 3]]) -> Result<Tensor> {
        let decoder = self.voxel_decoder.as_ref().ok_or_else(|| candle_core::Error::Msg("this GeoPredict config has no depth head (depth = \"none\")".into()))?;
        let spatial = prefix_out.get(b)?.narrow(0, layout.spatial_start(), layout.spatial)?;
        let pe = self.time_pe.get(tau)?;
        let features = decoder.features(&spatial, &pe)?;
        let init = decoder.gaussians(&features)?;
        // G^init only: no refinement (Table 3's "future depth from G^init" column).
        let voxels = if self.cfg.depth == DepthSource::Total { refine_voxels(&self.cfg, keypoints) } else { Vec::new() };
        if voxels.is_empty() {
            return Ok(init);
        }
        Tensor::cat(&[init, decoder.refined(&features, &voxels)?], 0)
    }

    /// The denominators of `L_track` (real points) and `L_depth` (masked pixels) over the
    /// examples of `targets`: from the targets alone, so a batch split into shards can give
    /// each shard's losses as its share of the whole batch's means.
    pub fn norm(&self, targets: &GeoTargets) -> Result<GeoNorm> {
        let (b, k, steps, _) = targets.tracks.dims4()?;
        let track = match &targets.track_valid {
            None => (b * k * steps) as f32,
            Some(valid) => valid.sum_all()?.to_scalar::<f32>()? * k as f32,
        };
        let ws = Workspace::of(&self.cfg);
        let depth = targets.depth.iter().flatten().map(|v| workspace_mask(&v.depth, &v.camera, &v.cam_to_world, &ws).iter().sum::<f32>()).sum();
        Ok(GeoNorm { track, depth })
    }

    /// `L_track` (MSE over K x (H+1) points, squared distance per point as in Eq. 4, averaged
    /// over the batch) and `L_depth` (masked L1 over examples, cameras and steps, Eq. 9), each
    /// divided by its count in `norm` ([`GeoHeads::norm`] of these targets, or of the whole
    /// batch these targets are a shard of).
    pub fn losses(&self, prefix_out: &Tensor, layout: &GeoLayout, targets: &GeoTargets, norm: &GeoNorm) -> Result<(Tensor, Tensor)> {
        let dev = prefix_out.device();
        let zero = Tensor::zeros((), DType::F32, dev)?;
        let pred = self.tracks(prefix_out, layout)?;
        let track = match &pred {
            None => zero.clone(),
            Some(pred) => {
                let sq = (pred - &targets.tracks)?.sqr()?.sum(candle_core::D::Minus1)?; // [B, K, H+1]
                let sum = match &targets.track_valid {
                    None => sq.sum_all()?,
                    Some(valid) => sq.broadcast_mul(&valid.unsqueeze(1)?)?.sum_all()?,
                };
                (sum / norm.track.max(1.0) as f64)?
            }
        };
        if self.voxel_decoder.is_none() {
            return Ok((track, zero));
        }
        let ws = Workspace::of(&self.cfg);
        // Predicted keypoints per example, `[K * (H+1)]` points (none without the track head).
        let pred_host: Vec<Vec<Vec<f32>>> = match &pred {
            Some(pred) if !targets.depth.is_empty() => (0..pred.dim(0)?).map(|b| pred.get(b)?.to_vec3::<f32>().map(|k| k.into_iter().flatten().collect())).collect::<Result<_>>()?,
            _ => Vec::new(),
        };
        let steps_per_kp = self.time_pe.dim(0)?;
        let mut sum = zero;
        for (b, views) in targets.depth.iter().enumerate() {
            let mut taus: Vec<usize> = views.iter().map(|v| v.tau).collect();
            taus.sort_unstable();
            taus.dedup();
            for tau in taus {
                // Keypoints predicted for this step select the refined voxels (no gradient
                // through the selection, which is discrete).
                let kp: Vec<[f32; 3]> = match pred_host.get(b) {
                    Some(points) => (0..self.cfg.num_keypoints)
                        .map(|k| {
                            let p = &points[k * steps_per_kp + tau];
                            [p[0], p[1], p[2]]
                        })
                        .collect(),
                    None => Vec::new(),
                };
                let g = self.gaussians(prefix_out, layout, b, tau, &kp)?;
                for view in views.iter().filter(|v| v.tau == tau) {
                    let mask = workspace_mask(&view.depth, &view.camera, &view.cam_to_world, &ws);
                    let (h, w) = (view.camera.height, view.camera.width);
                    let mask = Tensor::from_vec(mask, (h, w), dev)?;
                    let gt = Tensor::from_slice(&view.depth, (h, w), dev)?;
                    let err = (render_depth(&g, &view.camera)? - gt)?.abs()?;
                    sum = (sum + (err * mask)?.sum_all()?)?;
                }
            }
        }
        let depth = (sum / norm.depth.max(1.0) as f64)?;
        Ok((track, depth))
    }
}

/// `L_total = λ1 L_action + λ2 L_track + λ3 L_depth`.
pub fn total_loss(w: &LossWeights, action: Tensor, track: Tensor, depth: Tensor) -> Result<GeoLoss> {
    let total = (((&action * w.action as f64)? + (&track * w.track as f64)?)? + (&depth * w.depth as f64)?)?;
    Ok(GeoLoss { action, track, depth, total })
}
