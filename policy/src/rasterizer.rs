//! Depth rasterizer for 3D Gaussians (GeoPredict's predictive depth head), forward and
//! backward: the 3DGS rule as gsplat implements it, with the constants stated in issue 4 so
//! that there is one answer.
//!
//! Per Gaussian: camera-space centre `t = W mu + b` (skipped when `t_z <= 0.01`);
//! `Sigma = R S S^T R^T`; screen covariance `Sigma' = J W Sigma W^T J^T + 0.3 I` with the
//! Jacobian `J` of the pinhole at `t`; centre `(fx t_x/t_z + cx, fy t_y/t_z + cy)`. Per pixel
//! `(r, c)`, evaluated at `(c + 0.5, r + 0.5)`: `alpha_i = min(0.99, o_i exp(-q/2))` with
//! `q = d^T Sigma'^-1 d`; contributions with `alpha_i < 1/255` are skipped; Gaussians are
//! composited front to back by `t_z`, and a pixel stops before the contribution that would
//! bring its transmittance `T (1 - alpha_i)` below 1e-4. Output: `D = sum T_i alpha_i t_z,i`
//! and `A = sum T_i alpha_i`.
//!
//! Speed: Gaussians are binned into 16x16-pixel tiles by a radius outside which `alpha`
//! is provably below 1/255 (`q >= |d|^2 / lambda_max(Sigma')`), so the cull never changes a
//! result; tiles render in parallel.

use rayon::prelude::*;

/// Gaussians in world coordinates (metres).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Gaussians {
    pub means: Vec<[f32; 3]>,
    /// Rotations as quaternions (w, x, y, z); normalised here.
    pub quats: Vec<[f32; 4]>,
    /// Standard deviations along the rotated axes (positive).
    pub scales: Vec<[f32; 3]>,
    /// In (0, 1).
    pub opacities: Vec<f32>,
}

impl Gaussians {
    pub fn len(&self) -> usize {
        self.means.len()
    }

    pub fn is_empty(&self) -> bool {
        self.means.is_empty()
    }

    /// Checks that every array has one entry per Gaussian.
    pub fn validate(&self) -> anyhow::Result<()> {
        let n = self.means.len();
        anyhow::ensure!(
            self.quats.len() == n && self.scales.len() == n && self.opacities.len() == n,
            "Gaussian arrays disagree: {n} means, {} quats, {} scales, {} opacities",
            self.quats.len(),
            self.scales.len(),
            self.opacities.len()
        );
        Ok(())
    }
}

/// A pinhole camera in OpenCV axes (x right, y down, z forward).
#[derive(Debug, Clone, PartialEq)]
pub struct Camera {
    pub intrinsics: [[f32; 3]; 3],
    pub world_to_cam: [[f32; 4]; 4],
    pub height: usize,
    pub width: usize,
}

/// Row-major `[height, width]` images.
#[derive(Debug, Clone, PartialEq)]
pub struct DepthRender {
    pub depth: Vec<f32>,
    pub alpha: Vec<f32>,
}

pub const NEAR: f32 = 0.01;
pub const COV_BLUR: f32 = 0.3;
pub const MAX_ALPHA: f32 = 0.99;
pub const MIN_ALPHA: f32 = 1.0 / 255.0;
pub const MIN_TRANSMITTANCE: f32 = 1e-4;
const TILE: usize = 16;

/// One Gaussian on screen.
#[derive(Debug, Clone, Copy)]
pub struct Splat {
    /// Index into the input Gaussians.
    pub index: usize,
    pub depth: f32,
    pub center: [f32; 2],
    /// Inverse of the screen covariance: (a, b, c) of `[[a, b], [b, c]]`.
    pub conic: [f32; 3],
    pub opacity: f32,
    /// Pixels farther than this from the centre get `alpha < 1/255`.
    pub radius: f32,
    /// Past this `q` alpha is below 1/255 with margin, so `exp` need not run (`2 ln(255 o)`
    /// plus 1e-3: never decides a pixel the full rule would decide otherwise).
    pub q_cut: f32,
}

/// Rotation matrix of a (w, x, y, z) quaternion, normalised first.
pub fn quat_to_mat(q: [f32; 4]) -> [[f32; 3]; 3] {
    let n = (q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]).sqrt();
    let [w, x, y, z] = q.map(|v| v / n);
    [
        [1.0 - 2.0 * (y * y + z * z), 2.0 * (x * y - w * z), 2.0 * (x * z + w * y)],
        [2.0 * (x * y + w * z), 1.0 - 2.0 * (x * x + z * z), 2.0 * (y * z - w * x)],
        [2.0 * (x * z - w * y), 2.0 * (y * z + w * x), 1.0 - 2.0 * (x * x + y * y)],
    ]
}

/// The projection of one Gaussian and its intermediates (the backward pass needs them too).
struct Geometry {
    /// Camera-space centre.
    t: [f32; 3],
    /// Rotation and `M = R S` (`Sigma = M M^T`).
    r: [[f32; 3]; 3],
    m: [[f32; 3]; 3],
    /// `J W_rot` (2x3) and `P = J W_rot M`, so `Sigma' = P P^T + 0.3 I`.
    jw: [[f32; 3]; 2],
    p: [[f32; 3]; 2],
    /// `Sigma'` entries `[[sa, sb], [sb, sc]]` and its determinant.
    sa: f32,
    sb: f32,
    sc: f32,
    det: f32,
}

/// `None` behind the near plane.
fn geometry(g: &Gaussians, i: usize, cam: &Camera) -> Option<Geometry> {
    let w = &cam.world_to_cam;
    let mu = g.means[i];
    let t: [f32; 3] = std::array::from_fn(|r| w[r][0] * mu[0] + w[r][1] * mu[1] + w[r][2] * mu[2] + w[r][3]);
    if t[2] <= NEAR {
        return None;
    }
    let (fx, fy) = (cam.intrinsics[0][0], cam.intrinsics[1][1]);
    let r = quat_to_mat(g.quats[i]);
    let s = g.scales[i];
    let m: [[f32; 3]; 3] = std::array::from_fn(|a| std::array::from_fn(|b| r[a][b] * s[b]));
    // The pinhole's Jacobian at the (unclamped) centre, times the rotation part of world_to_cam.
    let (tz, tz2) = (t[2], t[2] * t[2]);
    let j = [[fx / tz, 0.0, -fx * t[0] / tz2], [0.0, fy / tz, -fy * t[1] / tz2]];
    let jw: [[f32; 3]; 2] = std::array::from_fn(|a| std::array::from_fn(|b| (0..3).map(|k| j[a][k] * w[k][b]).sum()));
    let p: [[f32; 3]; 2] = std::array::from_fn(|a| std::array::from_fn(|b| (0..3).map(|k| jw[a][k] * m[k][b]).sum()));
    let dot = |u: &[f32; 3], v: &[f32; 3]| u[0] * v[0] + u[1] * v[1] + u[2] * v[2];
    let (sa, sb, sc) = (dot(&p[0], &p[0]) + COV_BLUR, dot(&p[0], &p[1]), dot(&p[1], &p[1]) + COV_BLUR);
    Some(Geometry { t, r, m, jw, p, sa, sb, sc, det: sa * sc - sb * sb })
}

/// Projects Gaussian `i`; `None` when it is behind the near plane or can never reach 1/255.
pub fn project(g: &Gaussians, i: usize, cam: &Camera) -> Option<Splat> {
    let Geometry { t, sa, sb, sc, det, .. } = geometry(g, i, cam)?;
    if det <= 0.0 {
        return None;
    }
    let (fx, fy, cx, cy) = (cam.intrinsics[0][0], cam.intrinsics[1][1], cam.intrinsics[0][2], cam.intrinsics[1][2]);
    let opacity = g.opacities[i];
    // alpha >= 1/255 needs q <= 2 ln(255 o); q >= |d|^2 / lambda_max.
    let q_max = 2.0 * (opacity / MIN_ALPHA).ln();
    if q_max <= 0.0 {
        return None;
    }
    let mid = 0.5 * (sa + sc);
    let lambda_max = mid + (mid * mid - det).max(0.0).sqrt();
    Some(Splat {
        index: i,
        depth: t[2],
        center: [fx * t[0] / t[2] + cx, fy * t[1] / t[2] + cy],
        conic: [sc / det, -sb / det, sa / det],
        opacity,
        radius: (q_max * lambda_max).sqrt(),
        q_cut: q_max + 1e-3,
    })
}

/// `alpha` of a splat at pixel centre `(x, y)` before the 1/255 cut; 0 when it is certainly
/// below the cut.
#[inline]
pub fn splat_alpha(s: &Splat, x: f32, y: f32) -> f32 {
    let (dx, dy) = (x - s.center[0], y - s.center[1]);
    let q = s.conic[0] * dx * dx + 2.0 * s.conic[1] * dx * dy + s.conic[2] * dy * dy;
    if q > s.q_cut {
        return 0.0;
    }
    (s.opacity * (-0.5 * q).exp()).min(MAX_ALPHA)
}

/// Composites `splats` (front to back) at one pixel: `(depth, alpha)`.
#[inline]
pub fn composite<'a>(splats: impl Iterator<Item = &'a Splat>, x: f32, y: f32) -> (f32, f32) {
    let (mut t, mut depth, mut acc) = (1.0f32, 0.0f32, 0.0f32);
    for s in splats {
        let a = splat_alpha(s, x, y);
        if a < MIN_ALPHA {
            continue;
        }
        let next = t * (1.0 - a);
        if next < MIN_TRANSMITTANCE {
            break;
        }
        depth += t * a * s.depth;
        acc += t * a;
        t = next;
    }
    (depth, acc)
}

/// Front-to-back order: by camera depth, ties by index (deterministic).
pub fn sort_front_to_back(splats: &mut [Splat]) {
    splats.sort_by(|a, b| a.depth.total_cmp(&b.depth).then(a.index.cmp(&b.index)));
}

/// Projected, sorted splats and, per 16x16 tile, the splats that may reach it (front to back).
struct Binned {
    splats: Vec<Splat>,
    tiles: Vec<Vec<u32>>,
    tiles_x: usize,
}

fn bin(g: &Gaussians, cam: &Camera) -> Binned {
    let (h, w) = (cam.height, cam.width);
    let mut splats: Vec<Splat> = (0..g.len()).into_par_iter().filter_map(|i| project(g, i, cam)).collect();
    sort_front_to_back(&mut splats);
    let (tiles_x, tiles_y) = (w.div_ceil(TILE), h.div_ceil(TILE));
    // Tile lists keep the global order, so each is already front to back.
    let mut tiles: Vec<Vec<u32>> = vec![Vec::new(); tiles_x * tiles_y];
    for (k, s) in splats.iter().enumerate() {
        let lo_x = ((s.center[0] - s.radius - 0.5) / TILE as f32).floor().max(0.0) as usize;
        let hi_x = ((s.center[0] + s.radius - 0.5) / TILE as f32).floor();
        let lo_y = ((s.center[1] - s.radius - 0.5) / TILE as f32).floor().max(0.0) as usize;
        let hi_y = ((s.center[1] + s.radius - 0.5) / TILE as f32).floor();
        if hi_x < 0.0 || hi_y < 0.0 {
            continue;
        }
        let (hi_x, hi_y) = ((hi_x as usize).min(tiles_x.saturating_sub(1)), (hi_y as usize).min(tiles_y.saturating_sub(1)));
        for ty in lo_y..=hi_y {
            for tx in lo_x..=hi_x {
                tiles[ty * tiles_x + tx].push(k as u32);
            }
        }
    }
    Binned { splats, tiles, tiles_x }
}

/// Pixel coordinates `(row, col)` of a tile, row-major.
fn tile_pixels(tile: usize, tiles_x: usize, h: usize, w: usize) -> impl Iterator<Item = (usize, usize)> {
    let (tx, ty) = (tile % tiles_x, tile / tiles_x);
    (ty * TILE..((ty + 1) * TILE).min(h)).flat_map(move |r| (tx * TILE..((tx + 1) * TILE).min(w)).map(move |c| (r, c)))
}

/// Renders depth and accumulated alpha of `g` seen from `cam`.
pub fn render_depth(g: &Gaussians, cam: &Camera) -> DepthRender {
    let (h, w) = (cam.height, cam.width);
    let Binned { splats, tiles, tiles_x } = bin(g, cam);
    let rendered: Vec<(usize, Vec<(f32, f32)>)> = (0..tiles.len())
        .into_par_iter()
        .map(|tile| {
            let list = &tiles[tile];
            let px: Vec<(f32, f32)> = tile_pixels(tile, tiles_x, h, w)
                .map(|(r, c)| composite(list.iter().map(|&k| &splats[k as usize]), c as f32 + 0.5, r as f32 + 0.5))
                .collect();
            (tile, px)
        })
        .collect();
    let mut out = DepthRender { depth: vec![0.0; h * w], alpha: vec![0.0; h * w] };
    for (tile, px) in rendered {
        for ((r, c), (d, a)) in tile_pixels(tile, tiles_x, h, w).zip(px) {
            out.depth[r * w + c] = d;
            out.alpha[r * w + c] = a;
        }
    }
    out
}

/// Gradients of `sum(grad_depth * depth)` with respect to the Gaussians' parameters.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct GaussianGrads {
    pub means: Vec<[f32; 3]>,
    pub quats: Vec<[f32; 4]>,
    pub scales: Vec<[f32; 3]>,
    pub opacities: Vec<f32>,
}

/// Per-splat gradient of the loss with respect to its screen-space quantities.
#[derive(Debug, Clone, Copy, Default)]
struct ScreenGrad {
    opacity: f32,
    center: [f32; 2],
    conic: [f32; 3],
    depth: f32,
}

/// Backward pass of [`render_depth`]'s depth: `grad_depth` is `[height, width]`. Alpha capped
/// at 0.99, skipped contributions and the transmittance stop pass no gradient (as in gsplat).
pub fn render_depth_backward(g: &Gaussians, cam: &Camera, grad_depth: &[f32]) -> GaussianGrads {
    let (h, w) = (cam.height, cam.width);
    assert_eq!(grad_depth.len(), h * w, "grad_depth must be [height, width]");
    let Binned { splats, tiles, tiles_x } = bin(g, cam);
    // Per tile: screen-space gradients of the splats it touched, merged afterwards.
    let per_tile: Vec<Vec<(u32, ScreenGrad)>> = (0..tiles.len())
        .into_par_iter()
        .map(|tile| {
            let list = &tiles[tile];
            let mut acc: std::collections::HashMap<u32, ScreenGrad> = std::collections::HashMap::new();
            let mut used: Vec<(u32, f32, f32)> = Vec::new(); // (splat, alpha, T before)
            for (r, c) in tile_pixels(tile, tiles_x, h, w) {
                let gd = grad_depth[r * w + c];
                if gd == 0.0 {
                    continue;
                }
                let (x, y) = (c as f32 + 0.5, r as f32 + 0.5);
                // Forward again, remembering what contributed.
                used.clear();
                let mut t = 1.0f32;
                for &k in list {
                    let a = splat_alpha(&splats[k as usize], x, y);
                    if a < MIN_ALPHA {
                        continue;
                    }
                    let next = t * (1.0 - a);
                    if next < MIN_TRANSMITTANCE {
                        break;
                    }
                    used.push((k, a, t));
                    t = next;
                }
                // Back to front: suffix = sum over later contributions of T_j a_j d_j.
                let mut suffix = 0.0f32;
                for &(k, a, t_i) in used.iter().rev() {
                    let s = &splats[k as usize];
                    let e = acc.entry(k).or_default();
                    e.depth += gd * t_i * a;
                    let d_alpha = gd * (t_i * s.depth - suffix / (1.0 - a));
                    suffix += t_i * a * s.depth;
                    if s.opacity * 1.0 >= MAX_ALPHA && a >= MAX_ALPHA {
                        continue; // capped: alpha does not move
                    }
                    let gauss = a / s.opacity;
                    e.opacity += d_alpha * gauss;
                    // alpha = o exp(-q/2): d alpha / d q = -alpha / 2.
                    let d_q = -0.5 * a * d_alpha;
                    let (dx, dy) = (x - s.center[0], y - s.center[1]);
                    e.conic[0] += d_q * dx * dx;
                    e.conic[1] += d_q * 2.0 * dx * dy;
                    e.conic[2] += d_q * dy * dy;
                    // q depends on the centre through dx, dy.
                    e.center[0] += -d_q * (2.0 * s.conic[0] * dx + 2.0 * s.conic[1] * dy);
                    e.center[1] += -d_q * (2.0 * s.conic[1] * dx + 2.0 * s.conic[2] * dy);
                }
            }
            acc.into_iter().collect()
        })
        .collect();
    let mut screen = vec![ScreenGrad::default(); splats.len()];
    for (k, sg) in per_tile.into_iter().flatten() {
        let e = &mut screen[k as usize];
        e.opacity += sg.opacity;
        e.depth += sg.depth;
        for i in 0..2 {
            e.center[i] += sg.center[i];
        }
        for i in 0..3 {
            e.conic[i] += sg.conic[i];
        }
    }
    let mut out = GaussianGrads {
        means: vec![[0.0; 3]; g.len()],
        quats: vec![[0.0; 4]; g.len()],
        scales: vec![[0.0; 3]; g.len()],
        opacities: vec![0.0; g.len()],
    };
    for (s, sg) in splats.iter().zip(&screen) {
        chain_to_parameters(g, s.index, cam, sg, &mut out);
    }
    out
}

type M3 = [[f32; 3]; 3];

/// From screen-space gradients to the Gaussian's mean, quaternion, scales and opacity.
fn chain_to_parameters(g: &Gaussians, i: usize, cam: &Camera, sg: &ScreenGrad, out: &mut GaussianGrads) {
    let wm = &cam.world_to_cam;
    let Some(Geometry { t, r, m, jw, p, sa, sb, sc: scc, det }) = geometry(g, i, cam) else { return };
    let (fx, fy) = (cam.intrinsics[0][0], cam.intrinsics[1][1]);
    let (tz, tz2, tz3) = (t[2], t[2] * t[2], t[2] * t[2] * t[2]);
    let sc = g.scales[i];
    let conic = [[scc / det, -sb / det], [-sb / det, sa / det]];
    // dL/dC as a symmetric matrix (q uses 2b, so b's gradient splits over two entries).
    let gc = [[sg.conic[0], 0.5 * sg.conic[1]], [0.5 * sg.conic[1], sg.conic[2]]];
    // C = Sigma'^-1: dL/dSigma' = -C gC C.
    let cg: [[f32; 2]; 2] = std::array::from_fn(|a| std::array::from_fn(|b| (0..2).map(|k| conic[a][k] * gc[k][b]).sum()));
    let gs: [[f32; 2]; 2] = std::array::from_fn(|a| std::array::from_fn(|b| -(0..2).map(|k| cg[a][k] * conic[k][b]).sum::<f32>()));
    // Sigma' = P P^T + 0.3 I: dL/dP = 2 gS P (gS symmetric).
    let gp: [[f32; 3]; 2] = std::array::from_fn(|a| std::array::from_fn(|b| 2.0 * (0..2).map(|k| gs[a][k] * p[k][b]).sum::<f32>()));
    // P = JW M.
    let gm: M3 = std::array::from_fn(|a| std::array::from_fn(|b| (0..2).map(|k| jw[k][a] * gp[k][b]).sum()));
    let gjw: [[f32; 3]; 2] = std::array::from_fn(|a| std::array::from_fn(|b| (0..3).map(|k| gp[a][k] * m[b][k]).sum()));
    // JW = J W_rot: dL/dJ = gJW W_rot^T.
    let gj: [[f32; 3]; 2] = std::array::from_fn(|a| std::array::from_fn(|b| (0..3).map(|k| gjw[a][k] * wm[b][k]).sum()));
    // Camera-space centre: through J, the projected centre and the depth.
    let mut gt = [0.0f32; 3];
    gt[2] += gj[0][0] * (-fx / tz2) + gj[1][1] * (-fy / tz2);
    gt[0] += gj[0][2] * (-fx / tz2);
    gt[2] += gj[0][2] * (2.0 * fx * t[0] / tz3);
    gt[1] += gj[1][2] * (-fy / tz2);
    gt[2] += gj[1][2] * (2.0 * fy * t[1] / tz3);
    gt[0] += sg.center[0] * fx / tz;
    gt[2] += sg.center[0] * (-fx * t[0] / tz2);
    gt[1] += sg.center[1] * fy / tz;
    gt[2] += sg.center[1] * (-fy * t[1] / tz2);
    gt[2] += sg.depth;
    // t = W mu + b.
    for b in 0..3 {
        out.means[i][b] += (0..3).map(|a| wm[a][b] * gt[a]).sum::<f32>();
    }
    // M = R diag(s).
    for b in 0..3 {
        out.scales[i][b] += (0..3).map(|a| gm[a][b] * r[a][b]).sum::<f32>();
    }
    let gr: M3 = std::array::from_fn(|a| std::array::from_fn(|b| gm[a][b] * sc[b]));
    out.quats[i] = add4(out.quats[i], quat_grad(g.quats[i], &gr));
    out.opacities[i] += sg.opacity;
}

fn add4(a: [f32; 4], b: [f32; 4]) -> [f32; 4] {
    std::array::from_fn(|k| a[k] + b[k])
}

/// Gradient with respect to the raw (unnormalised) quaternion, given dL/dR.
fn quat_grad(q: [f32; 4], gr: &M3) -> [f32; 4] {
    let n = (q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]).sqrt();
    let [w, x, y, z] = q.map(|v| v / n);
    // dR/dw, dR/dx, dR/dy, dR/dz of quat_to_mat at the unit quaternion.
    let dw: M3 = [[0.0, -2.0 * z, 2.0 * y], [2.0 * z, 0.0, -2.0 * x], [-2.0 * y, 2.0 * x, 0.0]];
    let dx: M3 = [[0.0, 2.0 * y, 2.0 * z], [2.0 * y, -4.0 * x, -2.0 * w], [2.0 * z, 2.0 * w, -4.0 * x]];
    let dy: M3 = [[-4.0 * y, 2.0 * x, 2.0 * w], [2.0 * x, 0.0, 2.0 * z], [-2.0 * w, 2.0 * z, -4.0 * y]];
    let dz: M3 = [[-4.0 * z, -2.0 * w, 2.0 * x], [2.0 * w, -4.0 * z, 2.0 * y], [2.0 * x, 2.0 * y, 0.0]];
    let inner = |d: &M3| (0..3).flat_map(|a| (0..3).map(move |b| (a, b))).map(|(a, b)| d[a][b] * gr[a][b]).sum::<f32>();
    let gu = [inner(&dw), inner(&dx), inner(&dy), inner(&dz)];
    // Through the normalisation u = q / |q|: dL/dq = (gu - u (u . gu)) / |q|.
    let u = [w, x, y, z];
    let ug: f32 = (0..4).map(|k| u[k] * gu[k]).sum();
    std::array::from_fn(|k| (gu[k] - u[k] * ug) / n)
}

/// `geopredict-eval policy render-depth IN OUT`: reads `means` [N,3], `quats` [N,4], `scales`
/// [N,3], `opacities` [N], `K` [3,3], `world_to_cam` [4,4] (f32), `image_hw` (i64 [2]) and
/// optionally `grad_depth` [H,W] from IN; writes `depth` and `alpha` [H,W], and with
/// `grad_depth` the gradients `grad_means`, `grad_quats`, `grad_scales`, `grad_opacities`.
pub fn render_file(input: &std::path::Path, output: &std::path::Path) -> anyhow::Result<()> {
    use anyhow::Context;
    use candle_core::{DType, Device, Tensor};
    let dev = Device::Cpu;
    let t = candle_core::safetensors::load(input, &dev).with_context(|| format!("reading {}", input.display()))?;
    let get = |name: &str, dims: &[Option<usize>]| -> anyhow::Result<Vec<f32>> {
        let x = t.get(name).with_context(|| format!("{} has no tensor `{name}`", input.display()))?;
        let ok = x.dims().len() == dims.len() && x.dims().iter().zip(dims).all(|(&d, want)| want.is_none_or(|w| w == d));
        anyhow::ensure!(ok, "tensor `{name}` has shape {:?}, expected {dims:?} (None = any)", x.dims());
        Ok(x.to_dtype(DType::F32)?.flatten_all()?.to_vec1()?)
    };
    let rows3 = |v: Vec<f32>| v.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect::<Vec<_>>();
    let means = rows3(get("means", &[None, Some(3)])?);
    let n = means.len();
    let g = Gaussians {
        means,
        quats: get("quats", &[Some(n), Some(4)])?.chunks_exact(4).map(|c| [c[0], c[1], c[2], c[3]]).collect(),
        scales: rows3(get("scales", &[Some(n), Some(3)])?),
        opacities: get("opacities", &[Some(n)])?,
    };
    let k = get("K", &[Some(3), Some(3)])?;
    let w2c = get("world_to_cam", &[Some(4), Some(4)])?;
    let hw = t.get("image_hw").with_context(|| format!("{} has no tensor `image_hw`", input.display()))?;
    let hw: Vec<i64> = hw.to_dtype(DType::I64)?.flatten_all()?.to_vec1()?;
    anyhow::ensure!(hw.len() == 2 && hw[0] > 0 && hw[1] > 0, "`image_hw` must be two positive sizes, got {hw:?}");
    let (h, w) = (hw[0] as usize, hw[1] as usize);
    let cam = Camera {
        intrinsics: std::array::from_fn(|r| std::array::from_fn(|c| k[r * 3 + c])),
        world_to_cam: std::array::from_fn(|r| std::array::from_fn(|c| w2c[r * 4 + c])),
        height: h,
        width: w,
    };
    let out = render_depth(&g, &cam);
    let mut tensors = std::collections::HashMap::new();
    tensors.insert("depth".to_string(), Tensor::from_vec(out.depth, (h, w), &dev)?);
    tensors.insert("alpha".to_string(), Tensor::from_vec(out.alpha, (h, w), &dev)?);
    if t.contains_key("grad_depth") {
        let gd = get("grad_depth", &[Some(h), Some(w)])?;
        let grads = render_depth_backward(&g, &cam, &gd);
        let flat3 = |v: Vec<[f32; 3]>| v.into_iter().flatten().collect::<Vec<f32>>();
        tensors.insert("grad_means".into(), Tensor::from_vec(flat3(grads.means), (n, 3), &dev)?);
        tensors.insert("grad_quats".into(), Tensor::from_vec(grads.quats.into_iter().flatten().collect::<Vec<f32>>(), (n, 4), &dev)?);
        tensors.insert("grad_scales".into(), Tensor::from_vec(flat3(grads.scales), (n, 3), &dev)?);
        tensors.insert("grad_opacities".into(), Tensor::from_vec(grads.opacities, n, &dev)?);
    }
    candle_core::safetensors::save(&tensors, output).with_context(|| format!("writing {}", output.display()))?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn camera() -> Camera {
        Camera {
            intrinsics: [[60.0, 0.0, 24.0], [0.0, 55.0, 20.0], [0.0, 0.0, 1.0]],
            world_to_cam: [[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]],
            height: 40,
            width: 48,
        }
    }

    /// Deterministic pseudo-random Gaussians in front of the camera.
    fn random_gaussians(n: usize, seed: u64) -> Gaussians {
        let mut s = seed | 1;
        let mut next = || {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            (s % 1_000_000) as f32 / 1_000_000.0
        };
        let mut g = Gaussians::default();
        for _ in 0..n {
            g.means.push([next() * 1.2 - 0.6, next() * 1.0 - 0.5, 0.5 + next() * 2.0]);
            g.quats.push([next() - 0.5, next() - 0.5, next() - 0.5, next() - 0.5]);
            g.scales.push([0.01 + next() * 0.08, 0.01 + next() * 0.08, 0.01 + next() * 0.08]);
            g.opacities.push(0.05 + next() * 0.9);
        }
        g
    }

    /// The rule with nothing culled: every Gaussian at every pixel, in global depth order.
    fn brute_force(g: &Gaussians, cam: &Camera) -> DepthRender {
        let mut splats: Vec<Splat> = (0..g.len())
            .filter_map(|i| project(g, i, cam).map(|s| Splat { radius: f32::INFINITY, ..s }))
            .collect();
        sort_front_to_back(&mut splats);
        let mut out = DepthRender { depth: vec![0.0; cam.height * cam.width], alpha: vec![0.0; cam.height * cam.width] };
        for r in 0..cam.height {
            for c in 0..cam.width {
                let (d, a) = composite(splats.iter(), c as f32 + 0.5, r as f32 + 0.5);
                out.depth[r * cam.width + c] = d;
                out.alpha[r * cam.width + c] = a;
            }
        }
        out
    }

    #[test]
    fn tiled_render_equals_the_brute_force_rule() {
        let cam = camera();
        for (n, seed) in [(1, 3), (40, 7), (400, 11)] {
            let g = random_gaussians(n, seed);
            let (got, want) = (render_depth(&g, &cam), brute_force(&g, &cam));
            assert_eq!(got, want, "{n} Gaussians");
            let covered = want.alpha.iter().filter(|&&a| a > 0.0).count();
            assert!(covered > 0, "{n} Gaussians: nothing rendered");
        }
    }

    #[test]
    fn a_single_gaussian_renders_its_depth_at_its_centre() {
        let cam = camera();
        // On the optical axis at 1.7 m, projecting to pixel centre (23.5, 19.5) exactly.
        let (x, y, z) = ((23.5 - 24.0) / 60.0 * 1.7, (19.5 - 20.0) / 55.0 * 1.7, 1.7);
        let g = Gaussians { means: vec![[x, y, z]], quats: vec![[1.0, 0.0, 0.0, 0.0]], scales: vec![[0.05; 3]], opacities: vec![0.8] };
        let out = render_depth(&g, &cam);
        let i = 19 * cam.width + 23;
        assert!((out.alpha[i] - 0.8).abs() < 1e-6, "alpha {}", out.alpha[i]);
        assert!((out.depth[i] / out.alpha[i] - 1.7).abs() < 1e-6, "depth {}", out.depth[i] / out.alpha[i]);
        // Far from it, nothing.
        assert_eq!(out.alpha[0], 0.0);
    }

    #[test]
    fn behind_the_near_plane_renders_nothing() {
        let cam = camera();
        let g = Gaussians { means: vec![[0.0, 0.0, 0.005]], quats: vec![[1.0, 0.0, 0.0, 0.0]], scales: vec![[0.05; 3]], opacities: vec![0.9] };
        assert!(render_depth(&g, &cam).alpha.iter().all(|&a| a == 0.0));
    }

    #[test]
    fn composites_front_to_back_and_stops_at_the_transmittance_floor() {
        let cam = camera();
        let on_axis = |z: f32| [(23.5 - 24.0) / 60.0 * z, (19.5 - 20.0) / 55.0 * z, z];
        let stack = |depths: &[f32], opacity: f32| Gaussians {
            means: depths.iter().map(|&z| on_axis(z)).collect(),
            quats: vec![[1.0, 0.0, 0.0, 0.0]; depths.len()],
            scales: vec![[0.2; 3]; depths.len()],
            opacities: vec![opacity; depths.len()],
        };
        let i = 19 * cam.width + 23;
        // Given back to front; composited front to back: 0.95 at 1 m, then 0.05 * 0.95 at 2 m,
        // 0.0025 * 0.95 at 3 m; the 4 m one would leave T = 6.25e-6 < 1e-4, so it is not added.
        let out = render_depth(&stack(&[4.0, 3.0, 2.0, 1.0], 0.95), &cam);
        let want_depth = 0.95 * 1.0 + 0.05 * 0.95 * 2.0 + 0.0025 * 0.95 * 3.0;
        assert!((out.depth[i] - want_depth).abs() < 1e-5, "depth {} vs {want_depth}", out.depth[i]);
        assert!((out.alpha[i] - 0.999_875).abs() < 1e-6, "alpha {}", out.alpha[i]);
        // Opacity is capped at 0.99.
        let out = render_depth(&stack(&[1.0], 1.0), &cam);
        assert!((out.alpha[i] - 0.99).abs() < 1e-6);
    }

    /// Central finite difference of sum(grad * depth) in f64 around parameter `set`.
    fn fd(g: &Gaussians, cam: &Camera, grad: &[f32], eps: f32, set: impl Fn(&mut Gaussians, f32)) -> f64 {
        let loss = |g: &Gaussians| render_depth(g, cam).depth.iter().zip(grad).map(|(&d, &w)| d as f64 * w as f64).sum::<f64>();
        let (mut plus, mut minus) = (g.clone(), g.clone());
        set(&mut plus, eps);
        set(&mut minus, -eps);
        (loss(&plus) - loss(&minus)) / (2.0 * eps as f64)
    }

    #[test]
    fn backward_matches_central_finite_differences() {
        let cam = camera();
        // Three overlapping Gaussians near the optical axis at different depths, so the gradient
        // runs through compositing; the loss weights only a window around their centres, away
        // from the 1/255 edges where the rule is discontinuous.
        let g = Gaussians {
            means: vec![[0.02, -0.01, 1.0], [-0.03, 0.02, 1.6], [0.0, 0.03, 2.2]],
            quats: vec![[0.9, 0.1, -0.2, 0.3], [0.7, -0.3, 0.2, 0.1], [1.0, 0.2, 0.1, -0.1]],
            scales: vec![[0.15, 0.1, 0.12], [0.2, 0.18, 0.13], [0.25, 0.3, 0.2]],
            opacities: vec![0.5, 0.6, 0.7],
        };
        let mut grad = vec![0.0f32; cam.height * cam.width];
        for r in 17..24 {
            for c in 21..28 {
                grad[r * cam.width + c] = 1.0 + 0.1 * ((r * 7 + c * 3) % 5) as f32;
            }
        }
        let an = render_depth_backward(&g, &cam, &grad);
        let check = |name: &str, analytic: f32, numeric: f64| {
            // 2 % plus the finite difference's own noise (an f32 loss of ~50, differenced).
            let tol = 2e-2 * numeric.abs() + 1e-3;
            assert!((analytic as f64 - numeric).abs() <= tol, "{name}: analytic {analytic} vs finite difference {numeric}");
        };
        for i in 0..3 {
            for k in 0..3 {
                check(&format!("mean[{i}][{k}]"), an.means[i][k], fd(&g, &cam, &grad, 5e-3, |g, e| g.means[i][k] += e));
                check(&format!("scale[{i}][{k}]"), an.scales[i][k], fd(&g, &cam, &grad, 5e-3, |g, e| g.scales[i][k] += e));
            }
            for k in 0..4 {
                check(&format!("quat[{i}][{k}]"), an.quats[i][k], fd(&g, &cam, &grad, 5e-3, |g, e| g.quats[i][k] += e));
            }
            check(&format!("opacity[{i}]"), an.opacities[i], fd(&g, &cam, &grad, 5e-3, |g, e| g.opacities[i] += e));
        }
    }
}
