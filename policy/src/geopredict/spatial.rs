//! GeoPredict's predictive 3D Gaussian geometry (paper Sec. 3.3): spatial queries over the
//! coarse workspace grid, the voxel decoder from spatial embeddings to Gaussians at every
//! future step, and the track-guided refinement.
//!
//! Grid indexing: a fine voxel `(ix, iy, iz)` is `((ix * Fy) + iy) * Fz + iz` and covers
//! `[min + i v, min + (i + 1) v)` per axis (half-open, so a point on a face belongs to one
//! voxel and the workspace's upper faces are outside). Coarse voxels are indexed the same way
//! over the coarse dims; spatial token `n` is coarse voxel `n`.
//!
//! The decoder's transposed 3D convolutions with kernel = stride = 2 are a linear layer to
//! `8 C'` features per voxel followed by a voxel shuffle (candle has no conv3d); `log2(4) = 2`
//! such stages restore the fine resolution, and the part past the workspace (z: 28 → 25 in the
//! paper's grid) is cropped. Gaussian parameters per primitive (11 values, the layout of
//! [`crate::geopredict::render_op`]): mean = voxel centre + `tanh(r) v/2`, quaternion `r + (1, 0, 0, 0)`,
//! scales `sigmoid(r) v` (refined: `v/4`), opacity `sigmoid(r)`.

use crate::config::GeoConfig;
use crate::nn::layers::Lin;
use crate::geopredict::track::{sinusoid, Mlp};
use candle_core::{Device, Module, Result, Tensor, D};
use candle_nn::VarBuilder;

/// Values per Gaussian: mean 3, quaternion 4, scales 3, opacity 1.
pub const GAUSSIAN_PARAMS: usize = 11;

/// `PE^spatial[i, j, k] = concat(PE^x[i], PE^y[j], PE^z[k])` over the coarse grid,
/// `[N, width]`. Each axis gets an even share of the width (x and y `2 floor(width/6)`, z the
/// rest).
pub fn spatial_encoding(coarse: [usize; 3], width: usize) -> Vec<f32> {
    let dx = 2 * (width / 6);
    let dims = [dx, dx, width - 2 * dx];
    let axes: Vec<Vec<f32>> = (0..3).map(|a| sinusoid(coarse[a], dims[a])).collect();
    let mut out = Vec::with_capacity(coarse.iter().product::<usize>() * width);
    for i in 0..coarse[0] {
        for j in 0..coarse[1] {
            for k in 0..coarse[2] {
                for (a, idx) in [i, j, k].into_iter().enumerate() {
                    out.extend_from_slice(&axes[a][idx * dims[a]..(idx + 1) * dims[a]]);
                }
            }
        }
    }
    out
}

/// Fine voxels holding at least one of `points` (world metres), sorted and unique: the
/// refinement mask `M^refine` of one step. Points outside the workspace select nothing.
pub fn refine_voxels(cfg: &GeoConfig, points: &[[f32; 3]]) -> Vec<usize> {
    let f = cfg.fine_dims();
    let mut out: Vec<usize> = points
        .iter()
        .filter_map(|p| {
            let mut idx = [0usize; 3];
            for a in 0..3 {
                let u = (p[a] - cfg.workspace_min[a]) / cfg.voxel_size;
                if u.is_nan() || u < 0.0 || u >= f[a] as f32 {
                    return None;
                }
                idx[a] = (u.floor() as usize).min(f[a] - 1);
            }
            Some((idx[0] * f[1] + idx[1]) * f[2] + idx[2])
        })
        .collect();
    out.sort_unstable();
    out.dedup();
    out
}

/// Centres of the given fine voxels, `[M, 3]`.
pub fn voxel_centres(cfg: &GeoConfig, voxels: &[usize], dev: &Device) -> Result<Tensor> {
    let f = cfg.fine_dims();
    let mut c = Vec::with_capacity(voxels.len() * 3);
    for &n in voxels {
        let idx = [n / (f[1] * f[2]), (n / f[2]) % f[1], n % f[2]];
        for (min, i) in cfg.workspace_min.iter().zip(idx) {
            c.push(min + (i as f32 + 0.5) * cfg.voxel_size);
        }
    }
    Tensor::from_vec(c, (voxels.len(), 3), dev)
}

/// Learnable coarse-grid embeddings plus the fixed 3D sinusoidal encoding.
#[derive(Debug, Clone)]
pub struct SpatialQueries {
    queries: Tensor,
    encoding: Tensor,
}

impl SpatialQueries {
    pub fn new(cfg: &GeoConfig, width: usize, vb: VarBuilder) -> Result<Self> {
        let n = cfg.num_spatial_tokens();
        let encoding = Tensor::from_vec(spatial_encoding(cfg.coarse_dims(), width), (n, width), vb.device())?;
        Ok(Self { queries: vb.get((n, width), "spatial_queries")?, encoding })
    }

    /// `Q^spatial`, `[N, width]`.
    pub fn tokens(&self) -> Result<Tensor> {
        &self.queries + &self.encoding
    }
}

/// Spatial embeddings → Gaussians per future step.
#[derive(Debug, Clone)]
pub struct VoxelDecoder {
    cfg: GeoConfig,
    in_proj: Lin,
    up: Vec<Lin>,
    head: Lin,
    refine: Mlp,
    /// Centres of every fine voxel `[fine, 3]`, in index order (fixed by the config).
    centres: Tensor,
}

impl VoxelDecoder {
    pub fn new(cfg: &GeoConfig, width: usize, vb: VarBuilder) -> Result<Self> {
        let c = cfg.decoder_dim;
        let stages = cfg.downsample.trailing_zeros() as usize;
        let up = (0..stages).map(|i| Lin::new(c, 8 * c, true, vb.pp("up").pp(i))).collect::<Result<_>>()?;
        Ok(Self {
            cfg: cfg.clone(),
            in_proj: Lin::new(width, c, true, vb.pp("in_proj"))?,
            up,
            head: Lin::new(c, cfg.gaussians_per_voxel * GAUSSIAN_PARAMS, true, vb.pp("gaussian_head"))?,
            refine: Mlp::new(c, c, cfg.refine_gaussians * GAUSSIAN_PARAMS, vb.pp("refine"))?,
            centres: voxel_centres(cfg, &(0..cfg.num_fine_voxels()).collect::<Vec<_>>(), vb.device())?,
        })
    }

    /// `F^voxel` at one step: `spatial` `[N, width]` (one example's spatial embeddings) plus
    /// `time_pe` `[width]` → `[fine voxels, C']`.
    pub fn features(&self, spatial: &Tensor, time_pe: &Tensor) -> Result<Tensor> {
        let gelu = crate::nn::fastmath::gelu_tanh;
        let [cx, cy, cz] = self.cfg.coarse_dims();
        let c = self.cfg.decoder_dim;
        let mut x = gelu(&self.in_proj.forward(&spatial.broadcast_add(time_pe)?)?)?.reshape((cx, cy, cz, c))?;
        for (i, up) in self.up.iter().enumerate() {
            let (nx, ny, nz, _) = x.dims4()?;
            let y = up.forward(&x)?.reshape(vec![nx, ny, nz, 2, 2, 2, c])?;
            // Voxel shuffle: each voxel's 8 children go to (2x + a, 2y + b, 2z + c).
            let y = y.permute(vec![0, 3, 1, 4, 2, 5, 6])?.contiguous()?.reshape((2 * nx, 2 * ny, 2 * nz, c))?;
            x = if i + 1 < self.up.len() { gelu(&y)? } else { y };
        }
        let [fx, fy, fz] = self.cfg.fine_dims();
        x.narrow(0, 0, fx)?.narrow(1, 0, fy)?.narrow(2, 0, fz)?.contiguous()?.reshape((fx * fy * fz, c))
    }

    /// `G^init`: `N_G` Gaussians per fine voxel, `[fine * N_G, 11]`.
    pub fn gaussians(&self, features: &Tensor) -> Result<Tensor> {
        let raw = self.head.forward(features)?;
        activate(&raw, &self.centres, self.cfg.gaussians_per_voxel, self.cfg.voxel_size, self.cfg.voxel_size)
    }

    /// `G^refine`: `N_G'` more Gaussians for each listed voxel, `[len * N_G', 11]`.
    pub fn refined(&self, features: &Tensor, voxels: &[usize]) -> Result<Tensor> {
        let dev = features.device();
        let idx = Tensor::from_vec(voxels.iter().map(|&v| v as u32).collect::<Vec<_>>(), voxels.len(), dev)?;
        let raw = self.refine.forward(&features.index_select(&idx, 0)?)?;
        let v = self.cfg.voxel_size;
        activate(&raw, &voxel_centres(&self.cfg, voxels, dev)?, self.cfg.refine_gaussians, v, v / 4.0)
    }
}

/// Raw head output `[M, n * 11]` → Gaussian parameters `[M * n, 11]` around `centres` `[M, 3]`.
fn activate(raw: &Tensor, centres: &Tensor, n: usize, voxel: f32, max_scale: f32) -> Result<Tensor> {
    let m = raw.dim(0)?;
    let raw = raw.reshape((m, n, GAUSSIAN_PARAMS))?;
    let dev = raw.device();
    let mean = (raw.narrow(D::Minus1, 0, 3)?.tanh()? * (voxel as f64 / 2.0))?.broadcast_add(&centres.unsqueeze(1)?)?;
    let identity = Tensor::from_slice(&[1f32, 0., 0., 0.], 4, dev)?;
    let quat = raw.narrow(D::Minus1, 3, 4)?.broadcast_add(&identity)?;
    let scale = (candle_nn::ops::sigmoid(&raw.narrow(D::Minus1, 7, 3)?)? * max_scale as f64)?;
    let opacity = candle_nn::ops::sigmoid(&raw.narrow(D::Minus1, 10, 1)?)?;
    Tensor::cat(&[mean, quat, scale, opacity], D::Minus1)?.reshape((m * n, GAUSSIAN_PARAMS))
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::DType;
    use candle_nn::VarMap;
    use rand::SeedableRng;
    use rand_distr::Distribution;

    /// Seeded normal draws: a test that fails on one draw fails on every run.
    fn seeded_normal(seed: u64, std: f32, shape: &candle_core::Shape) -> Tensor {
        let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
        let normal = rand_distr::Normal::new(0f32, std).unwrap();
        let data: Vec<f32> = (0..shape.elem_count()).map(|_| normal.sample(&mut rng)).collect();
        Tensor::from_vec(data, shape, &Device::Cpu).unwrap()
    }

    fn tiny() -> GeoConfig {
        GeoConfig { voxel_size: 0.2, decoder_dim: 4, refine_gaussians: 3, ..GeoConfig::paper() }
    }

    #[test]
    fn refinement_selects_exactly_the_voxels_holding_keypoints() {
        let cfg = tiny(); // fine grid 8 x 8 x 5 over [-0.8, 0.8]^2 x [0.8, 1.8]
        assert_eq!(cfg.fine_dims(), [8, 8, 5]);
        let idx = |i: usize, j: usize, k: usize| (i * 8 + j) * 5 + k;
        let points = [
            [-0.79, -0.79, 0.81], // first voxel
            [-0.7, -0.7, 0.9],    // same voxel again: selected once
            [0.0, 0.0, 1.2],      // on faces: the voxel above each face
            [0.79, 0.1, 1.79],    // last x and z layer
            [0.8, 0.0, 1.0],      // on the upper x face: outside
            [0.0, -0.81, 1.0],    // outside in y
            [0.0, 0.0, 0.5],      // below the workspace
        ];
        assert_eq!(refine_voxels(&cfg, &points), vec![idx(0, 0, 0), idx(4, 4, 2), idx(7, 4, 4)]);
        assert!(refine_voxels(&cfg, &[[f32::NAN, 0.0, 1.0]]).is_empty());
        // The selected voxels' centres hold the points.
        let c = voxel_centres(&cfg, &[idx(4, 4, 2)], &Device::Cpu).unwrap().to_vec2::<f32>().unwrap();
        for (a, want) in [0.1f32, 0.1, 1.3].iter().enumerate() {
            assert!((c[0][a] - want).abs() < 1e-6, "{c:?}");
        }
    }

    #[test]
    fn spatial_encoding_concatenates_one_encoding_per_axis() {
        let pe = spatial_encoding([2, 3, 4], 12); // 4 + 4 + 4 dims
        assert_eq!(pe.len(), 24 * 12);
        let row = |i: usize, j: usize, k: usize| &pe[((i * 3 + j) * 4 + k) * 12..][..12];
        assert_eq!(&row(1, 2, 3)[0..4], &sinusoid(2, 4)[4..8]);
        assert_eq!(&row(1, 2, 3)[4..8], &sinusoid(3, 4)[8..12]);
        assert_eq!(&row(1, 2, 3)[8..12], &sinusoid(4, 4)[12..16]);
    }

    #[test]
    fn decoder_restores_the_fine_grid_and_puts_gaussians_in_their_voxels() {
        let dev = Device::Cpu;
        let cfg = tiny();
        let vm = VarMap::new();
        let vb = VarBuilder::from_varmap(&vm, DType::F32, &dev);
        VoxelDecoder::new(&cfg, 12, vb.clone()).unwrap();
        // Weights small enough that no sigmoid saturates to exactly 0 or 1 in f32
        // (unseeded draws at std 0.5 did, once in CI).
        // VarMap is a hash map: seed each variable by its sorted name's rank.
        let vars = vm.data().lock().unwrap();
        let mut names: Vec<&String> = vars.keys().collect();
        names.sort();
        for (n, name) in names.iter().enumerate() {
            let var = &vars[*name];
            var.set(&seeded_normal(n as u64, 0.2, var.shape())).unwrap();
        }
        drop(vars);
        let dec = VoxelDecoder::new(&cfg, 12, vb).unwrap();
        let spatial = seeded_normal(99, 1.0, &(cfg.num_spatial_tokens(), 12).into());
        let f = dec.features(&spatial, &Tensor::zeros(12, DType::F32, &dev).unwrap()).unwrap();
        assert_eq!(f.dims(), &[320, 4]);
        let g = dec.gaussians(&f).unwrap().to_vec2::<f32>().unwrap();
        assert_eq!(g.len(), 320 * 4);
        let all: Vec<usize> = (0..320).collect();
        let centres = voxel_centres(&cfg, &all, &dev).unwrap().to_vec2::<f32>().unwrap();
        for (i, p) in g.iter().enumerate() {
            let c = &centres[i / 4];
            assert!((0..3).all(|a| (p[a] - c[a]).abs() <= 0.1 + 1e-6), "Gaussian {i} left its voxel");
            assert!(p[7..10].iter().all(|&s| s > 0.0 && s < 0.2) && p[10] > 0.0 && p[10] < 1.0);
        }
        let r = dec.refined(&f, &[3, 17]).unwrap();
        assert_eq!(r.dims(), &[6, 11]);
        // Shuffle check: coarse voxel 0 decodes fine voxels (0..4)^3 only; changing its
        // embedding leaves every fine voxel outside that block unchanged.
        let bumped = spatial.slice_assign(&[0..1, 0..12], &Tensor::ones((1, 12), DType::F32, &dev).unwrap()).unwrap();
        let f2 = dec.features(&bumped, &Tensor::zeros(12, DType::F32, &dev).unwrap()).unwrap();
        let d = (f2 - &f).unwrap().abs().unwrap().sum(1).unwrap().to_vec1::<f32>().unwrap();
        for (n, dn) in d.iter().enumerate() {
            let (i, j, k) = (n / 40, (n / 5) % 8, n % 5);
            assert_eq!(*dn > 0.0, i < 4 && j < 4 && k < 4, "fine voxel ({i},{j},{k})");
        }
    }
}
