//! GeoPredict's trajectory modules (paper Sec. 3.2): the track encoder that turns each
//! keypoint's past 3D trajectory into one history token, and the shared decoder that turns
//! each future track embedding `e_k` into H+1 3D points.
//!
//! Points enter and leave in workspace-normalised coordinates (`[-1, 1]` over the workspace
//! box, see [`Workspace`]), so the MLPs see inputs of unit scale whatever the world frame.

use crate::config::GeoConfig;
use crate::nn::layers::{attention_tensors, Lin};
use candle_core::{Device, Module, Result, Tensor};
use candle_nn::VarBuilder;

/// 1D sinusoidal encoding `[steps, dim]`: `[sin(τ w_i) | cos(τ w_i)]` with
/// `w_i = 10000^(-i/(dim/2))`, the transformer's frequencies in pi0's sin-then-cos layout.
/// `PE^time` of the paper is `sinusoid(H + 1, width)`.
pub fn sinusoid(steps: usize, dim: usize) -> Vec<f32> {
    let half = dim / 2;
    let mut out = Vec::with_capacity(steps * dim);
    for t in 0..steps {
        let row: Vec<f64> = (0..half).map(|i| t as f64 * 10_000f64.powf(-(i as f64) / half.max(1) as f64)).collect();
        out.extend(row.iter().map(|a| a.sin() as f32));
        out.extend(row.iter().map(|a| a.cos() as f32));
        out.extend(std::iter::repeat_n(0.0, dim - 2 * half));
    }
    out
}

/// The workspace box and the map between world metres and `[-1, 1]` coordinates.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Workspace {
    pub min: [f32; 3],
    pub size: [f32; 3],
}

impl Workspace {
    pub fn of(cfg: &GeoConfig) -> Self {
        Self { min: cfg.workspace_min, size: cfg.workspace_size }
    }

    /// `[..., 3]` world metres → normalised.
    pub fn normalise(&self, p: &Tensor) -> Result<Tensor> {
        let (min, scale) = self.affine(p.device())?;
        p.broadcast_sub(&min)?.broadcast_div(&scale)? - 1.0
    }

    /// `[..., 3]` normalised → world metres.
    pub fn denormalise(&self, p: &Tensor) -> Result<Tensor> {
        let (min, scale) = self.affine(p.device())?;
        (p + 1.0)?.broadcast_mul(&scale)?.broadcast_add(&min)
    }

    fn affine(&self, dev: &Device) -> Result<(Tensor, Tensor)> {
        let half: Vec<f32> = self.size.iter().map(|s| s / 2.0).collect();
        Ok((Tensor::from_slice(&self.min, 3, dev)?, Tensor::from_vec(half, 3, dev)?))
    }

    pub fn contains(&self, p: [f32; 3]) -> bool {
        (0..3).all(|a| p[a] >= self.min[a] && p[a] < self.min[a] + self.size[a])
    }
}

/// Two linear layers with a GELU between.
#[derive(Debug, Clone)]
pub struct Mlp {
    fc1: Lin,
    fc2: Lin,
}

impl Mlp {
    pub fn new(input: usize, hidden: usize, output: usize, vb: VarBuilder) -> Result<Self> {
        Ok(Self { fc1: Lin::new(input, hidden, true, vb.pp("fc1"))?, fc2: Lin::new(hidden, output, true, vb.pp("fc2"))? })
    }
}

impl Module for Mlp {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.fc2.forward(&crate::nn::fastmath::gelu_tanh(&self.fc1.forward(x)?)?)
    }
}

/// `Z_k^hist = CrossAttn(Q^hist, MLP(T_k), MLP(T_k))`: a shared learnable query attends over
/// the embedded past points of one keypoint. The embedded points get `PE^time` of their index
/// (0 = oldest) added, so the attention can tell the order of the trajectory.
#[derive(Debug, Clone)]
pub struct TrackEncoder {
    point_mlp: Mlp,
    history_query: Tensor,
    q: Lin,
    kv: Lin,
    out: Lin,
    heads: usize,
    width: usize,
    step_pe: Tensor,
    workspace: Workspace,
}

impl TrackEncoder {
    /// `width`: LM width (token size); `heads`: attention heads (the LM's query heads).
    pub fn new(cfg: &GeoConfig, width: usize, heads: usize, vb: VarBuilder) -> Result<Self> {
        let step_pe = Tensor::from_vec(sinusoid(cfg.history_len, width), (cfg.history_len, width), vb.device())?;
        Ok(Self {
            point_mlp: Mlp::new(3, cfg.track_hidden, width, vb.pp("point_mlp"))?,
            history_query: vb.get(width, "history_query")?,
            q: Lin::new(width, width, true, vb.pp("q_proj"))?,
            kv: Lin::fused(width, &[width, width], true, &[vb.pp("k_proj"), vb.pp("v_proj")])?,
            out: Lin::new(width, width, true, vb.pp("out_proj"))?,
            heads,
            width,
            step_pe,
            workspace: Workspace::of(cfg),
        })
    }

    /// `history`: `[B, K, T, 3]` world metres, oldest first → `[B, K, width]`.
    pub fn forward(&self, history: &Tensor) -> Result<Tensor> {
        let (b, k, t, _) = history.dims4()?;
        let (w, h) = (self.width, self.heads);
        let d = w / h;
        let pts = self.workspace.normalise(&history.reshape((b * k, t, 3))?)?;
        let emb = self.point_mlp.forward(&pts)?.broadcast_add(&self.step_pe)?; // [BK, T, W]
        let kv = self.kv.forward(&emb)?;
        let key = kv.narrow(2, 0, w)?.contiguous()?.reshape((b * k, t, h, d))?;
        let value = kv.narrow(2, w, w)?.contiguous()?.reshape((b * k, t, h, d))?;
        let q = (self.q.forward(&self.history_query.reshape((1, 1, w))?)? * (d as f64).powf(-0.5))?;
        let q = q.reshape((1, 1, h, d))?.broadcast_as((b * k, 1, h, d))?.contiguous()?;
        let attn = attention_tensors(&q, &key, &value, None)?; // [BK, 1, W]
        self.out.forward(&attn)?.reshape((b, k, w))
    }
}

/// `p_{k,t+τ} = MLP(e_k + PE^time[τ])`, τ = 0..H, shared over keypoints.
#[derive(Debug, Clone)]
pub struct TrackDecoder {
    mlp: Mlp,
    time_pe: Tensor,
    workspace: Workspace,
}

impl TrackDecoder {
    /// `steps` = H + 1.
    pub fn new(cfg: &GeoConfig, width: usize, steps: usize, vb: VarBuilder) -> Result<Self> {
        let time_pe = Tensor::from_vec(sinusoid(steps, width), (steps, width), vb.device())?;
        Ok(Self { mlp: Mlp::new(width, cfg.track_hidden, 3, vb.pp("mlp"))?, time_pe, workspace: Workspace::of(cfg) })
    }

    /// `e`: `[B, K, width]` → `[B, K, H+1, 3]` world metres.
    pub fn forward(&self, e: &Tensor) -> Result<Tensor> {
        let x = e.unsqueeze(2)?.broadcast_add(&self.time_pe.unsqueeze(0)?.unsqueeze(0)?)?;
        self.workspace.denormalise(&self.mlp.forward(&x)?)
    }

    /// `PE^time`, `[H+1, width]` (the voxel decoder reuses it).
    pub fn time_pe(&self) -> &Tensor {
        &self.time_pe
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::DType;
    use candle_nn::VarMap;

    fn tiny() -> GeoConfig {
        GeoConfig { num_keypoints: 3, history_len: 5, track_hidden: 8, ..GeoConfig::paper() }
    }

    #[test]
    fn sinusoid_rows_start_at_sin0_cos1_and_differ_per_step() {
        let pe = sinusoid(3, 8);
        assert_eq!(&pe[..8], &[0., 0., 0., 0., 1., 1., 1., 1.]);
        assert!((pe[8] - 1f32.sin()).abs() < 1e-6); // step 1, fastest frequency
        assert_ne!(&pe[8..16], &pe[16..24]);
    }

    #[test]
    fn workspace_normalisation_round_trips() {
        let ws = Workspace::of(&GeoConfig::paper());
        let p = Tensor::new(&[[-0.8f32, -0.8, 0.8], [0.8, 0.8, 1.8], [0.0, 0.4, 1.3]], &Device::Cpu).unwrap();
        let n = ws.normalise(&p).unwrap();
        let rows = n.to_vec2::<f32>().unwrap();
        for (row, want) in [(0, -1.0f32), (1, 1.0)] {
            assert!(rows[row].iter().all(|v| (v - want).abs() < 1e-6), "{rows:?}");
        }
        let back = ws.denormalise(&n).unwrap();
        let err = (back - p).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
        assert!(err < 1e-6);
        assert!(ws.contains([0.0, 0.0, 0.9]) && !ws.contains([0.0, 0.0, 1.8]));
    }

    #[test]
    fn encoder_gives_one_token_per_keypoint_that_depends_on_its_own_track_only() {
        let dev = Device::Cpu;
        let vm = VarMap::new();
        let vb = VarBuilder::from_varmap(&vm, DType::F32, &dev);
        let cfg = tiny();
        TrackEncoder::new(&cfg, 16, 4, vb.pp("enc")).unwrap();
        for var in vm.all_vars() {
            var.set(&Tensor::randn(0f32, 0.5, var.shape(), &dev).unwrap()).unwrap();
        }
        // Rebuilt after the values change: `Lin` keeps its own transposed copy of each weight.
        let enc = TrackEncoder::new(&cfg, 16, 4, vb.pp("enc")).unwrap();
        let hist = Tensor::randn(0f32, 0.3, (2, 3, 5, 3), &dev).unwrap();
        let z = enc.forward(&hist).unwrap();
        assert_eq!(z.dims(), &[2, 3, 16]);
        // Moving keypoint 1 of example 0 changes its token and no other.
        let bump = Tensor::zeros((2, 3, 5, 3), DType::F32, &dev).unwrap().slice_assign(&[0..1, 1..2, 0..5, 0..3], &Tensor::ones((1, 1, 5, 3), DType::F32, &dev).unwrap()).unwrap();
        let z2 = enc.forward(&(hist + bump).unwrap()).unwrap();
        let diff = (z2 - &z).unwrap().abs().unwrap().sum(2).unwrap().to_vec2::<f32>().unwrap();
        assert!(diff[0][1] > 1e-3, "{diff:?}");
        for (b, k) in [(0, 0), (0, 2), (1, 0), (1, 1), (1, 2)] {
            assert!(diff[b][k] < 1e-6, "token ({b},{k}) changed: {diff:?}");
        }
    }

    #[test]
    fn decoder_returns_h_plus_1_world_points_per_keypoint() {
        let dev = Device::Cpu;
        let vm = VarMap::new();
        let vb = VarBuilder::from_varmap(&vm, DType::F32, &dev);
        let dec = TrackDecoder::new(&tiny(), 16, 51, vb).unwrap();
        let e = Tensor::randn(0f32, 1., (2, 3, 16), &dev).unwrap();
        assert_eq!(dec.forward(&e).unwrap().dims(), &[2, 3, 51, 3]);
    }
}
