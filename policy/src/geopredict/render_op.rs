//! The depth rasterizer as a differentiable candle op, and the masked L1 depth loss.
//!
//! [`render_depth`] takes Gaussians packed as `[N, 11]` (mean 3, quaternion 4 (w, x, y, z),
//! scales 3, opacity 1; the layout [`crate::geopredict::spatial`] produces) and returns the depth image
//! `[H, W]`; its backward is [`rasterizer::render_depth_backward`], so gradients reach every
//! Gaussian parameter.

use crate::geopredict::rasterizer::{self, Camera, Gaussians};
use crate::geopredict::spatial::GAUSSIAN_PARAMS;
use candle_core::{CpuStorage, CustomOp1, Layout, Result, Shape, Tensor};

struct RenderDepth {
    camera: Camera,
}

/// Nanoseconds spent in the rasterizer (forward and backward, summed over threads) since the
/// process started: what a training step's profile reports as the rasterizer's share.
static RASTER_NANOS: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);

/// Seconds spent rasterizing so far ([`RASTER_NANOS`]).
pub fn raster_seconds() -> f64 {
    RASTER_NANOS.load(std::sync::atomic::Ordering::Relaxed) as f64 * 1e-9
}

fn timed<R>(f: impl FnOnce() -> R) -> R {
    let t = std::time::Instant::now();
    let r = f();
    RASTER_NANOS.fetch_add(t.elapsed().as_nanos() as u64, std::sync::atomic::Ordering::Relaxed);
    r
}

/// `[N * 11]` packed parameters → the rasterizer's Gaussians.
pub fn unpack(params: &[f32]) -> Gaussians {
    let mut g = Gaussians::default();
    for p in params.chunks_exact(GAUSSIAN_PARAMS) {
        g.means.push([p[0], p[1], p[2]]);
        g.quats.push([p[3], p[4], p[5], p[6]]);
        g.scales.push([p[7], p[8], p[9]]);
        g.opacities.push(p[10]);
    }
    g
}

impl CustomOp1 for RenderDepth {
    fn name(&self) -> &'static str {
        "render-depth"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> Result<(CpuStorage, Shape)> {
        let g = unpack(crate::nn::fastmath::contiguous_f32(storage, layout, self.name())?);
        let out = timed(|| rasterizer::render_depth(&g, &self.camera));
        Ok((CpuStorage::F32(out.depth), Shape::from((self.camera.height, self.camera.width))))
    }

    fn bwd(&self, arg: &Tensor, _res: &Tensor, grad_res: &Tensor) -> Result<Option<Tensor>> {
        let g = unpack(&arg.flatten_all()?.to_vec1::<f32>()?);
        let grad = grad_res.flatten_all()?.to_vec1::<f32>()?;
        let gr = timed(|| rasterizer::render_depth_backward(&g, &self.camera, &grad));
        let mut packed = Vec::with_capacity(g.len() * GAUSSIAN_PARAMS);
        for i in 0..g.len() {
            packed.extend_from_slice(&gr.means[i]);
            packed.extend_from_slice(&gr.quats[i]);
            packed.extend_from_slice(&gr.scales[i]);
            packed.push(gr.opacities[i]);
        }
        Tensor::from_vec(packed, arg.shape(), arg.device()).map(Some)
    }
}

/// Depth `[H, W]` of Gaussians `[N, 11]` seen by `camera`; differentiable in the Gaussians.
pub fn render_depth(gaussians: &Tensor, camera: &Camera) -> Result<Tensor> {
    gaussians.contiguous()?.apply_op1(RenderDepth { camera: camera.clone() })
}

/// `M^spatial`: 1 where the pixel's ground-truth depth back-projects into the workspace box.
/// `depth` is `[H, W]` metres (0 or less: no return, masked); pixels are sampled at their
/// centres, as the rasterizer does.
pub fn workspace_mask(depth: &[f32], camera: &Camera, cam_to_world: &[[f32; 4]; 4], ws: &crate::geopredict::track::Workspace) -> Vec<f32> {
    let k = &camera.intrinsics;
    let (fx, fy, cx, cy) = (k[0][0], k[1][1], k[0][2], k[1][2]);
    let m = cam_to_world;
    depth
        .iter()
        .enumerate()
        .map(|(i, &d)| {
            if d.is_nan() || d <= 0.0 {
                return 0.0;
            }
            let (r, c) = ((i / camera.width) as f32, (i % camera.width) as f32);
            let p = [(c + 0.5 - cx) / fx * d, (r + 0.5 - cy) / fy * d, d];
            let w: [f32; 3] = std::array::from_fn(|a| m[a][0] * p[0] + m[a][1] * p[1] + m[a][2] * p[2] + m[a][3]);
            if ws.contains(w) { 1.0 } else { 0.0 }
        })
        .collect()
}

/// Inverse of a rigid camera-to-world transform.
pub fn world_to_cam(cam_to_world: &[[f32; 4]; 4]) -> [[f32; 4]; 4] {
    let m = cam_to_world;
    let mut out = [[0f32; 4]; 4];
    for r in 0..3 {
        for c in 0..3 {
            out[r][c] = m[c][r];
        }
        out[r][3] = -(0..3).map(|c| m[c][r] * m[c][3]).sum::<f32>();
    }
    out[3][3] = 1.0;
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geopredict::track::Workspace;
    use candle_core::{Device, Var};

    fn camera() -> Camera {
        Camera { intrinsics: [[20.0, 0.0, 8.0], [0.0, 20.0, 8.0], [0.0, 0.0, 1.0]], world_to_cam: world_to_cam(&IDENTITY), height: 16, width: 16 }
    }
    const IDENTITY: [[f32; 4]; 4] = [[1., 0., 0., 0.], [0., 1., 0., 0.], [0., 0., 1., 0.], [0., 0., 0., 1.]];

    #[test]
    fn op_forward_and_backward_equal_the_rasterizer() {
        let dev = Device::Cpu;
        let params: Vec<f32> = vec![
            0.05, 0.0, 1.0, 1.0, 0.1, 0.0, 0.0, 0.1, 0.2, 0.1, 0.7, //
            -0.1, 0.05, 1.5, 0.9, 0.0, 0.2, 0.1, 0.3, 0.1, 0.2, 0.5,
        ];
        let var = Var::from_vec(params.clone(), (2, GAUSSIAN_PARAMS), &dev).unwrap();
        let d = render_depth(var.as_tensor(), &camera()).unwrap();
        let g = unpack(&params);
        let want = rasterizer::render_depth(&g, &camera());
        assert_eq!(d.flatten_all().unwrap().to_vec1::<f32>().unwrap(), want.depth);
        let grads = d.sum_all().unwrap().backward().unwrap();
        let got = grads.get(var.as_tensor()).unwrap().to_vec2::<f32>().unwrap();
        let gr = rasterizer::render_depth_backward(&g, &camera(), &vec![1.0; 256]);
        assert_eq!(&got[1][0..3], &gr.means[1]);
        assert_eq!(&got[0][3..7], &gr.quats[0]);
        assert_eq!(&got[1][7..10], &gr.scales[1]);
        assert_eq!(got[0][10], gr.opacities[0]);
        assert!(got[0][10] > 0.0);
    }

    #[test]
    fn world_to_cam_inverts_a_rigid_transform() {
        let (c, s) = (0.6f32, 0.8f32);
        let m = [[c, -s, 0., 0.3], [s, c, 0., -0.2], [0., 0., 1., 1.1], [0., 0., 0., 1.]];
        let inv = world_to_cam(&m);
        for r in 0..4 {
            for col in 0..4 {
                let v: f32 = (0..4).map(|k| inv[r][k] * m[k][col]).sum();
                assert!((v - if r == col { 1.0 } else { 0.0 }).abs() < 1e-6);
            }
        }
    }

    #[test]
    fn mask_keeps_pixels_whose_points_fall_in_the_workspace() {
        let ws = Workspace { min: [-1.0, -1.0, 0.5], size: [2.0, 2.0, 1.0] };
        let mut depth = vec![1.0f32; 256];
        depth[0] = 2.0; // behind the box
        depth[1] = 0.0; // no return
        let m = workspace_mask(&depth, &camera(), &IDENTITY, &ws);
        assert_eq!((m[0], m[1], m[2]), (0.0, 0.0, 1.0));
        assert_eq!(m.iter().sum::<f32>(), 254.0);
    }
}
