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
//! and `A = sum T_i alpha_i`. `exp` is [`exp_f32`] (within 2 ulp of the correctly rounded
//! `e^x`, plain f32 mul/add), so scalar and vector code evaluate the rule bit for bit alike;
//! `envs/python/tools/rasterize_numpy.py` is a NumPy copy of the forward.
//!
//! Speed: each splat gets a pixel box (the ellipse `q <= Q` of its conic, with `Q` above the
//! cut by more than f32 rounding of `q`), outside which `q > q_cut`, so `alpha` is 0 there by
//! the rule's own evaluation and the cull never changes a result. Splats are sorted (radix, by
//! depth then index) and binned into 16x16-pixel tiles by that box; tiles render in parallel,
//! splat-major: each splat visits the rows and 8-pixel groups of its box whose pixels still
//! composite and takes the rule's step on the 8 lanes at once (AVX2 where the CPU has it, else
//! the same operations in scalar code: bit-identical, no FMA). A tile stops when all its pixels
//! have. The backward reuses the forward's binning ([`render_depth_saved`]), replays the tile
//! loop recording the contributions splat by splat in one flat buffer, walks it backwards
//! (each pixel's contributions back to front), and runs the chain rule only for splats that
//! got a gradient. `cargo bench -p geopredict-policy --bench
//! rasterizer` times it on a voxel-grid scene of the paper's size.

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
    (s.opacity * exp_f32(-0.5 * q)).min(MAX_ALPHA)
}

const EXP_LO: f32 = -87.0;
const EXP_HI: f32 = 88.0;
/// 1.5 * 2^23: adding and subtracting it rounds to the nearest integer (ties to even).
const ROUND_MAGIC: f32 = 12_582_912.0;
/// ln 2 in two parts (Cody-Waite): `n * LN2_HI` is exact for the `n` that occur.
const LN2_HI: f32 = 0.693_359_375;
const LN2_LO: f32 = -2.121_944_4e-4;
/// exp(r) ~ 1 + r + r^2 P(r) on [-ln2/2, ln2/2], P the Taylor series' 1/2 + r/6 + ... + r^5/7!
/// (highest first, for Horner): the truncation is below r^8/8! < 6e-9 relative.
const EXP_POLY: [f32; 6] = [1.0 / 5040.0, 1.0 / 720.0, 1.0 / 120.0, 1.0 / 24.0, 1.0 / 6.0, 0.5];

/// `e^x` in f32 within about 1 ulp (of the correctly rounded value) for `x` in [-87, 88]
/// (clamped there: outside it alpha is far below 1/255 or capped at 0.99 either way), from
/// mul, add and a float-to-int conversion only, no FMA: the rule's `exp`, so that the 8-lane
/// tile loop (`exp_avx2`: the same operations) and this agree bit for bit.
#[inline(always)]
pub fn exp_f32(x: f32) -> f32 {
    let x = x.max(EXP_LO).min(EXP_HI);
    let n = (x * std::f32::consts::LOG2_E + ROUND_MAGIC) - ROUND_MAGIC;
    let r = (x - n * LN2_HI) - n * LN2_LO;
    let z = r * r;
    let mut y = EXP_POLY[0];
    for &c in &EXP_POLY[1..] {
        y = y * r + c;
    }
    let y = (y * z + r) + 1.0;
    // 2^n from its bits: (n + 127) << 23, formed exactly in f32 and converted.
    y * f32::from_bits(((n + 127.0) * 8_388_608.0) as i32 as u32)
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

/// Pixels per tile side; a tile row is `TILE / LANES` groups of `LANES` pixels.
const TILE: usize = 16;
const LANES: usize = 8;
const GROUPS: usize = TILE / LANES;
const TILE_PIXELS: usize = TILE * TILE;

/// What the tile loop reads of a splat, in front-to-back order: 48 bytes, one cache line.
#[derive(Debug, Clone, Copy)]
struct Prim {
    cx: f32,
    cy: f32,
    /// Conic `a`, `2 b` and `c`: `q = a dx dx + 2b dx dy + c dy dy`, evaluated in exactly the
    /// order [`splat_alpha`] uses (`2 b` is exact, so `(2b) dx dy` rounds as `2 b dx dy`).
    a: f32,
    b2: f32,
    c: f32,
    opacity: f32,
    q_cut: f32,
    depth: f32,
    /// Inclusive pixel box (columns, rows) outside which `q > q_cut` for certain; empty when
    /// `col0 > col1` or `row0 > row1`.
    col0: i32,
    col1: i32,
    row0: i32,
    row1: i32,
}

impl Prim {
    /// The box is the ellipse `q <= Q` of the f32 conic, computed in f64 (exact products of
    /// f32 values), with `Q` above `q_cut` by more than the f32 rounding of `q` can be:
    /// every pixel outside it evaluates `q > q_cut`, so [`splat_alpha`] gives 0 there and the
    /// cull changes nothing. A conic that is not clearly positive definite gets the whole image.
    fn new(s: &Splat, h: usize, w: usize) -> Prim {
        let [a, b, c] = s.conic;
        let mut p = Prim {
            cx: s.center[0],
            cy: s.center[1],
            a,
            b2: 2.0 * b,
            c,
            opacity: s.opacity,
            q_cut: s.q_cut,
            depth: s.depth,
            col0: 0,
            col1: w as i32 - 1,
            row0: 0,
            row1: h as i32 - 1,
        };
        let (a, b, c, q_cut) = (a as f64, b as f64, c as f64, s.q_cut as f64);
        let det = a * c - b * b;
        if !(a > 0.0 && c > 0.0 && det > 0.0 && q_cut.is_finite() && det.is_finite()) {
            return p;
        }
        // |a dx^2| + |2b dx dy| + |c dy^2| <= k q for every (dx, dy): the f32 evaluation of q
        // is off by at most a few ulp of that.
        let k = (a + c) * (a + c) / det;
        if k > 1e5 {
            return p;
        }
        let q_box = (q_cut + 1e-3) * (1.0 + 2e-6 * k);
        let hx = (q_box * c / det).sqrt() + 1e-3;
        let hy = (q_box * a / det).sqrt() + 1e-3;
        let (cx, cy) = (s.center[0] as f64, s.center[1] as f64);
        if !(cx.is_finite() && cy.is_finite() && hx.is_finite() && hy.is_finite()) {
            return p;
        }
        // Pixel centres col + 0.5 inside [cx - hx, cx + hx].
        let span = |lo: f64, hi: f64, n: usize| -> (i32, i32) {
            let lo = (lo - 0.5).ceil().clamp(0.0, n as f64);
            let hi = (hi - 0.5).floor().clamp(-1.0, n as f64 - 1.0);
            (lo as i32, hi as i32)
        };
        (p.col0, p.col1) = span(cx - hx, cx + hx, w);
        (p.row0, p.row1) = span(cy - hy, cy + hy, h);
        p
    }

    fn is_empty(&self) -> bool {
        self.col0 > self.col1 || self.row0 > self.row1
    }
}

/// Projected splats with a non-empty box, sorted front to back, and per 16x16 tile the
/// positions of those that may reach it (in that order, so front to back).
struct Binned {
    prims: Vec<Prim>,
    /// The Gaussian each prim came from.
    order: Vec<u32>,
    /// Tile `t`'s list is `items[start[t]..start[t + 1]]`.
    start: Vec<usize>,
    items: Vec<u32>,
    tiles_x: usize,
}

impl Binned {
    fn list(&self, tile: usize) -> &[u32] {
        &self.items[self.start[tile]..self.start[tile + 1]]
    }

    fn tiles(&self) -> usize {
        self.start.len() - 1
    }
}

/// A `u32` whose order is `f32::total_cmp`'s.
fn total_order_key(x: f32) -> u32 {
    let b = x.to_bits();
    if b >> 31 == 1 {
        !b
    } else {
        b | 0x8000_0000
    }
}

/// Stable LSD radix sort of `(key, value)` pairs by key (11 bits a pass; passes where every
/// key has the same digit are skipped).
fn radix_sort(mut a: Vec<(u32, u32)>) -> Vec<(u32, u32)> {
    let mut b = vec![(0u32, 0u32); a.len()];
    for shift in [0, 11, 22] {
        let mut count = vec![0usize; 2048];
        for &(k, _) in &a {
            count[((k >> shift) & 2047) as usize] += 1;
        }
        if count.contains(&a.len()) {
            continue;
        }
        let mut sum = 0;
        for c in count.iter_mut() {
            (*c, sum) = (sum, sum + *c);
        }
        for &e in &a {
            let d = ((e.0 >> shift) & 2047) as usize;
            b[count[d]] = e;
            count[d] += 1;
        }
        std::mem::swap(&mut a, &mut b);
    }
    a
}

fn bin(g: &Gaussians, cam: &Camera) -> Binned {
    let (h, w) = (cam.height, cam.width);
    assert!(g.len() < u32::MAX as usize, "too many Gaussians");
    let projected: Vec<Option<Prim>> = (0..g.len())
        .into_par_iter()
        .map(|i| project(g, i, cam).map(|s| Prim::new(&s, h, w)).filter(|p| !p.is_empty()))
        .collect();
    // Front to back by depth, ties by index (sort_front_to_back's order): a stable sort of
    // the depths' total-order keys, in index order.
    let keys: Vec<(u32, u32)> = projected
        .par_iter()
        .enumerate()
        .filter_map(|(i, p)| p.as_ref().map(|p| (total_order_key(p.depth), i as u32)))
        .collect();
    let order: Vec<u32> = radix_sort(keys).into_iter().map(|(_, i)| i).collect();
    let prims: Vec<Prim> = order.par_iter().map(|&i| projected[i as usize].unwrap()).collect();
    drop(projected);
    let (tiles_x, tiles_y) = (w.div_ceil(TILE), h.div_ceil(TILE));
    let n_tiles = tiles_x * tiles_y;
    // Tile lists by counting, in parallel over chunks of the sorted prims: chunk j's entries
    // of tile t go after those of chunks < j, so every list stays in sorted order.
    let for_tiles = |p: &Prim, f: &mut dyn FnMut(usize)| {
        let (x0, x1) = (p.col0 as usize / TILE, p.col1 as usize / TILE);
        for ty in p.row0 as usize / TILE..=p.row1 as usize / TILE {
            for t in ty * tiles_x + x0..=ty * tiles_x + x1 {
                f(t);
            }
        }
    };
    let chunk = prims.len().div_ceil(4 * rayon::current_num_threads()).max(1024);
    let mut cursors: Vec<Vec<usize>> = prims
        .par_chunks(chunk)
        .map(|ps| {
            let mut count = vec![0usize; n_tiles];
            for p in ps {
                for_tiles(p, &mut |t| count[t] += 1);
            }
            count
        })
        .collect();
    let mut start = vec![0usize; n_tiles + 1];
    for t in 0..n_tiles {
        let mut at = start[t];
        for c in cursors.iter_mut() {
            (c[t], at) = (at, at + c[t]);
        }
        start[t + 1] = at;
    }
    let mut items = vec![0u32; start[n_tiles]];
    let out = SharedSlice(items.as_mut_ptr());
    prims.par_chunks(chunk).zip(cursors.par_iter_mut()).enumerate().for_each(|(j, (ps, cur))| {
        for (k, p) in ps.iter().enumerate() {
            let k = (j * chunk + k) as u32;
            // SAFETY: the cursors of different chunks and tiles cover disjoint ranges of
            // `items`, each inside it (the counts above), and `items` outlives this loop.
            for_tiles(p, &mut |t| unsafe {
                out.write(cur[t], k);
                cur[t] += 1;
            });
        }
    });
    Binned { prims, order, start, items, tiles_x }
}

/// `items` of [`bin`], written from several threads at disjoint positions.
struct SharedSlice(*mut u32);
// SAFETY: only used for writes to disjoint positions (see `bin`).
unsafe impl Sync for SharedSlice {}

impl SharedSlice {
    /// # Safety
    /// `i` is in bounds and no other thread writes or reads position `i` meanwhile.
    unsafe fn write(&self, i: usize, v: u32) {
        *self.0.add(i) = v;
    }
}

/// One tile's pixels, in groups of 8 lanes (group `lr * GROUPS + lc / 8`, lane `lc % 8`):
/// transmittance, outputs, and which lanes still composite (bit per lane).
struct TileState {
    t: [[f32; LANES]; TILE * GROUPS],
    depth: [[f32; LANES]; TILE * GROUPS],
    alpha: [[f32; LANES]; TILE * GROUPS],
    active: [u8; TILE * GROUPS],
    remaining: u32,
}

/// One contribution of a splat to a pixel, as the backward records them: the pixel (in the
/// tile, `row * 16 + col`), the splat's position in the tile list, `alpha`, `T` before it.
#[derive(Debug, Clone, Copy)]
struct Contribution {
    px: u32,
    pos: u32,
    alpha: f32,
    t: f32,
}

/// What one splat did to one 8-pixel group: lanes that stopped, lanes it contributed to, and
/// (recording) their alpha and transmittance before it.
struct GroupStep {
    stopped: u32,
    added: u32,
    alpha: [f32; LANES],
    t: [f32; LANES],
}

/// [`composite`]'s step for splat `p` on the active lanes `act` of one group, the pixel
/// centres `xs` of a row at `dy` from the splat (`cterm = c dy dy`): plain f32 operations in
/// [`splat_alpha`]'s order, lane by lane.
#[inline(always)]
fn group_scalar<const REC: bool>(
    p: &Prim,
    (xs, dy, cterm): (&[f32; LANES], f32, f32),
    act: u32,
    t: &mut [f32; LANES],
    depth: &mut [f32; LANES],
    alpha: &mut [f32; LANES],
) -> GroupStep {
    let mut out = GroupStep { stopped: 0, added: 0, alpha: [0.0; LANES], t: [0.0; LANES] };
    for l in 0..LANES {
        let dx = xs[l] - p.cx;
        let q = p.a * dx * dx + p.b2 * dx * dy + cterm;
        if act >> l & 1 == 0 || q > p.q_cut {
            continue;
        }
        let a = (p.opacity * exp_f32(-0.5 * q)).min(MAX_ALPHA);
        if a < MIN_ALPHA {
            continue;
        }
        let tl = t[l];
        let next = tl * (1.0 - a);
        if next < MIN_TRANSMITTANCE {
            out.stopped |= 1 << l;
            continue;
        }
        if REC {
            (out.alpha[l], out.t[l]) = (a, tl);
        } else {
            depth[l] += tl * a * p.depth;
            alpha[l] += tl * a;
        }
        t[l] = next;
        out.added |= 1 << l;
    }
    out
}

/// [`group_scalar`] with AVX2, one pixel per lane: the same operations in the same order (no
/// FMA; blends where the scalar code branches), so every lane equals it bit for bit.
#[cfg(target_arch = "x86_64")]
#[inline]
#[target_feature(enable = "avx2")]
unsafe fn group_avx2<const REC: bool>(
    p: &Prim,
    (xs, dy, cterm): (&[f32; LANES], f32, f32),
    act: u32,
    t: &mut [f32; LANES],
    depth: &mut [f32; LANES],
    alpha: &mut [f32; LANES],
) -> GroupStep {
    use std::arch::x86_64::*;
    let mut out = GroupStep { stopped: 0, added: 0, alpha: [0.0; LANES], t: [0.0; LANES] };
    let dx = _mm256_sub_ps(_mm256_loadu_ps(xs.as_ptr()), _mm256_set1_ps(p.cx));
    let qa = _mm256_mul_ps(_mm256_mul_ps(_mm256_set1_ps(p.a), dx), dx);
    let qb = _mm256_mul_ps(_mm256_mul_ps(_mm256_set1_ps(p.b2), dx), _mm256_set1_ps(dy));
    let q = _mm256_add_ps(_mm256_add_ps(qa, qb), _mm256_set1_ps(cterm));
    let bits = _mm256_setr_epi32(1, 2, 4, 8, 16, 32, 64, 128);
    let actv = _mm256_castsi256_ps(_mm256_cmpeq_epi32(_mm256_and_si256(_mm256_set1_epi32(act as i32), bits), bits));
    let live = _mm256_and_ps(actv, _mm256_cmp_ps::<_CMP_NGT_UQ>(q, _mm256_set1_ps(p.q_cut)));
    if _mm256_movemask_ps(live) == 0 {
        return out;
    }
    let e = exp_avx2(_mm256_mul_ps(_mm256_set1_ps(-0.5), q));
    let a = _mm256_min_ps(_mm256_mul_ps(_mm256_set1_ps(p.opacity), e), _mm256_set1_ps(MAX_ALPHA));
    let contrib = _mm256_and_ps(live, _mm256_cmp_ps::<_CMP_NLT_UQ>(a, _mm256_set1_ps(MIN_ALPHA)));
    let tv = _mm256_loadu_ps(t.as_ptr());
    let next = _mm256_mul_ps(tv, _mm256_sub_ps(_mm256_set1_ps(1.0), a));
    let stop = _mm256_and_ps(contrib, _mm256_cmp_ps::<_CMP_LT_OQ>(next, _mm256_set1_ps(MIN_TRANSMITTANCE)));
    let add = _mm256_andnot_ps(stop, contrib);
    out.stopped = _mm256_movemask_ps(stop) as u32;
    out.added = _mm256_movemask_ps(add) as u32;
    if out.added == 0 {
        return out;
    }
    let ta = _mm256_mul_ps(tv, a);
    if REC {
        _mm256_storeu_ps(out.alpha.as_mut_ptr(), a);
        _mm256_storeu_ps(out.t.as_mut_ptr(), tv);
    } else {
        let d = _mm256_loadu_ps(depth.as_ptr());
        let d = _mm256_blendv_ps(d, _mm256_add_ps(d, _mm256_mul_ps(ta, _mm256_set1_ps(p.depth))), add);
        _mm256_storeu_ps(depth.as_mut_ptr(), d);
        let s = _mm256_loadu_ps(alpha.as_ptr());
        _mm256_storeu_ps(alpha.as_mut_ptr(), _mm256_blendv_ps(s, _mm256_add_ps(s, ta), add));
    }
    _mm256_storeu_ps(t.as_mut_ptr(), _mm256_blendv_ps(tv, next, add));
    out
}

/// [`exp_f32`] on 8 lanes, the same operations.
#[cfg(target_arch = "x86_64")]
#[inline]
#[target_feature(enable = "avx2")]
unsafe fn exp_avx2(x: std::arch::x86_64::__m256) -> std::arch::x86_64::__m256 {
    use std::arch::x86_64::*;
    let s = _mm256_set1_ps;
    let x = _mm256_min_ps(_mm256_max_ps(x, s(EXP_LO)), s(EXP_HI));
    let n = _mm256_sub_ps(_mm256_add_ps(_mm256_mul_ps(x, s(std::f32::consts::LOG2_E)), s(ROUND_MAGIC)), s(ROUND_MAGIC));
    let r = _mm256_sub_ps(_mm256_sub_ps(x, _mm256_mul_ps(n, s(LN2_HI))), _mm256_mul_ps(n, s(LN2_LO)));
    let z = _mm256_mul_ps(r, r);
    let mut y = s(EXP_POLY[0]);
    for &c in &EXP_POLY[1..] {
        y = _mm256_add_ps(_mm256_mul_ps(y, r), s(c));
    }
    let y = _mm256_add_ps(_mm256_add_ps(_mm256_mul_ps(y, z), r), s(1.0));
    let scale = _mm256_castsi256_ps(_mm256_cvttps_epi32(_mm256_mul_ps(_mm256_add_ps(n, s(127.0)), s(8_388_608.0))));
    _mm256_mul_ps(y, scale)
}

/// The tile loop, splat-major: each splat in list order visits the rows and 8-pixel groups of
/// its box that still composite and takes [`composite`]'s step on their lanes (so each pixel
/// sees the same splats in the same order). With `REC` the contributions are recorded instead
/// of summed (the backward pass). Stops when every pixel has stopped.
macro_rules! tile_loop {
    ($name:ident, $group:ident $(, #[$attr:meta])*) => {
        $(#[$attr])*
        unsafe fn $name<const REC: bool>(
            prims: &[Prim],
            list: &[u32],
            (tx0, ty0): (usize, usize),
            st: &mut TileState,
            rec: &mut Vec<Contribution>,
        ) {
            let mut xs = [[0.0f32; LANES]; GROUPS];
            for (g, lane) in xs.iter_mut().enumerate() {
                for (l, x) in lane.iter_mut().enumerate() {
                    *x = (tx0 + g * LANES + l) as f32 + 0.5;
                }
            }
            let (tx0i, ty0i) = (tx0 as i32, ty0 as i32);
            for (pos, &k) in list.iter().enumerate() {
                if st.remaining == 0 {
                    break;
                }
                let p = &prims[k as usize];
                let (r0, r1) = (p.row0.max(ty0i), p.row1.min(ty0i + TILE as i32 - 1));
                let (c0, c1) = (p.col0.max(tx0i), p.col1.min(tx0i + TILE as i32 - 1));
                if r0 > r1 || c0 > c1 {
                    continue;
                }
                let (g0, g1) = (((c0 - tx0i) as usize) / LANES, ((c1 - tx0i) as usize) / LANES);
                for r in r0..=r1 {
                    let lr = (r - ty0i) as usize;
                    let dy = (r as f32 + 0.5) - p.cy;
                    let cterm = p.c * dy * dy;
                    for g in g0..=g1 {
                        let gi = lr * GROUPS + g;
                        let act = st.active[gi] as u32;
                        if act == 0 {
                            continue;
                        }
                        let step = $group::<REC>(p, (&xs[g], dy, cterm), act, &mut st.t[gi], &mut st.depth[gi], &mut st.alpha[gi]);
                        if step.stopped != 0 {
                            st.active[gi] &= !(step.stopped as u8);
                            st.remaining -= step.stopped.count_ones();
                        }
                        if REC {
                            let mut m = step.added;
                            while m != 0 {
                                let l = m.trailing_zeros() as usize;
                                m &= m - 1;
                                let px = (gi * LANES + l) as u32;
                                rec.push(Contribution { px, pos: pos as u32, alpha: step.alpha[l], t: step.t[l] });
                            }
                        }
                    }
                }
            }
        }
    };
}

tile_loop!(tile_scalar, group_scalar);
#[cfg(target_arch = "x86_64")]
tile_loop!(tile_avx2, group_avx2, #[target_feature(enable = "avx2")]);

/// Whether the tile loop may use AVX2 on this machine.
fn simd_available() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::is_x86_feature_detected!("avx2")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// Runs the tile loop on `tile`; pixels outside the image, and with `grad` those whose
/// gradient is 0, do not composite.
fn run_tile<const REC: bool>(
    b: &Binned,
    tile: usize,
    (h, w): (usize, usize),
    grad: Option<&[f32]>,
    simd: bool,
    rec: &mut Vec<Contribution>,
) -> TileState {
    let (tx0, ty0) = ((tile % b.tiles_x) * TILE, (tile / b.tiles_x) * TILE);
    let mut st = TileState {
        t: [[1.0; LANES]; TILE * GROUPS],
        depth: [[0.0; LANES]; TILE * GROUPS],
        alpha: [[0.0; LANES]; TILE * GROUPS],
        active: [0; TILE * GROUPS],
        remaining: 0,
    };
    for lr in 0..TILE {
        for lc in 0..TILE {
            let (r, c) = (ty0 + lr, tx0 + lc);
            if r < h && c < w && grad.is_none_or(|g| g[r * w + c] != 0.0) {
                st.active[lr * GROUPS + lc / LANES] |= 1 << (lc % LANES);
                st.remaining += 1;
            }
        }
    }
    let list = b.list(tile);
    #[cfg(target_arch = "x86_64")]
    if simd {
        // SAFETY: `simd` is only true where `simd_available()` found AVX2.
        unsafe { tile_avx2::<REC>(&b.prims, list, (tx0, ty0), &mut st, rec) };
        return st;
    }
    let _ = simd;
    // SAFETY: plain code (the function is unsafe only to share the macro with the AVX2 one).
    unsafe { tile_scalar::<REC>(&b.prims, list, (tx0, ty0), &mut st, rec) };
    st
}

fn forward(b: &Binned, (h, w): (usize, usize), simd: bool) -> DepthRender {
    let rendered: Vec<TileState> =
        (0..b.tiles()).into_par_iter().map(|tile| run_tile::<false>(b, tile, (h, w), None, simd, &mut Vec::new())).collect();
    let mut out = DepthRender { depth: vec![0.0; h * w], alpha: vec![0.0; h * w] };
    for (tile, st) in rendered.iter().enumerate() {
        let (tx0, ty0) = ((tile % b.tiles_x) * TILE, (tile / b.tiles_x) * TILE);
        for lr in 0..TILE.min(h - ty0) {
            let (r, n) = (ty0 + lr, TILE.min(w - tx0));
            out.depth[r * w + tx0..r * w + tx0 + n].copy_from_slice(&st.depth.as_flattened()[lr * TILE..lr * TILE + n]);
            out.alpha[r * w + tx0..r * w + tx0 + n].copy_from_slice(&st.alpha.as_flattened()[lr * TILE..lr * TILE + n]);
        }
    }
    out
}

/// Renders depth and accumulated alpha of `g` seen from `cam`.
pub fn render_depth(g: &Gaussians, cam: &Camera) -> DepthRender {
    forward(&bin(g, cam), (cam.height, cam.width), simd_available())
}

/// What [`render_depth_saved`] keeps for the backward pass: the projected, sorted, binned
/// splats, so the backward does not project and sort again.
pub struct ForwardState {
    binned: Binned,
    height: usize,
    width: usize,
}

/// [`render_depth`], keeping the binning for [`ForwardState::backward`].
pub fn render_depth_saved(g: &Gaussians, cam: &Camera) -> (DepthRender, ForwardState) {
    let binned = bin(g, cam);
    let out = forward(&binned, (cam.height, cam.width), simd_available());
    (out, ForwardState { binned, height: cam.height, width: cam.width })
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
    ForwardState { binned: bin(g, cam), height: cam.height, width: cam.width }.backward(g, cam, grad_depth)
}

impl ForwardState {
    /// [`render_depth_backward`] for the `g` and `cam` this state was rendered from.
    pub fn backward(&self, g: &Gaussians, cam: &Camera, grad_depth: &[f32]) -> GaussianGrads {
        assert_eq!((cam.height, cam.width), (self.height, self.width), "backward with another camera than the forward's");
        backward(&self.binned, g, cam, grad_depth, simd_available())
    }
}

fn backward(b: &Binned, g: &Gaussians, cam: &Camera, grad_depth: &[f32], simd: bool) -> GaussianGrads {
    let (h, w) = (cam.height, cam.width);
    assert_eq!(grad_depth.len(), h * w, "grad_depth must be [height, width]");
    // Per tile: the forward again (pixels with a gradient only), recording the contributions
    // splat by splat; then the record backwards, which visits each pixel's contributions back
    // to front (a splat's entries together), giving the screen-space gradients of the splats.
    let per_tile: Vec<Vec<(u32, ScreenGrad)>> = (0..b.tiles())
        .into_par_iter()
        .map_init(Vec::<Contribution>::new, |rec, tile| {
            rec.clear();
            run_tile::<true>(b, tile, (h, w), Some(grad_depth), simd, rec);
            let list = b.list(tile);
            let (tx0, ty0) = ((tile % b.tiles_x) * TILE, (tile / b.tiles_x) * TILE);
            let mut gd = [0.0f32; TILE_PIXELS];
            for lr in 0..TILE.min(h - ty0) {
                for lc in 0..TILE.min(w - tx0) {
                    gd[lr * TILE + lc] = grad_depth[(ty0 + lr) * w + tx0 + lc];
                }
            }
            // Per pixel: the sum over later contributions of T_j a_j d_j.
            let mut suffix = [0.0f32; TILE_PIXELS];
            let mut out: Vec<(u32, ScreenGrad)> = Vec::new();
            let mut i = rec.len();
            while i > 0 {
                let pos = rec[i - 1].pos;
                let s = &b.prims[list[pos as usize] as usize];
                let mut e = ScreenGrad::default();
                while i > 0 && rec[i - 1].pos == pos {
                    i -= 1;
                    let Contribution { px, alpha: a, t: t_i, .. } = rec[i];
                    let px = px as usize;
                    let gd = gd[px];
                    let (x, y) = ((tx0 + px % TILE) as f32 + 0.5, (ty0 + px / TILE) as f32 + 0.5);
                    e.depth += gd * t_i * a;
                    let d_alpha = gd * (t_i * s.depth - suffix[px] / (1.0 - a));
                    suffix[px] += t_i * a * s.depth;
                    if s.opacity * 1.0 >= MAX_ALPHA && a >= MAX_ALPHA {
                        continue; // capped: alpha does not move
                    }
                    let gauss = a / s.opacity;
                    e.opacity += d_alpha * gauss;
                    // alpha = o exp(-q/2): d alpha / d q = -alpha / 2.
                    let d_q = -0.5 * a * d_alpha;
                    let (dx, dy) = (x - s.cx, y - s.cy);
                    e.conic[0] += d_q * dx * dx;
                    e.conic[1] += d_q * 2.0 * dx * dy;
                    e.conic[2] += d_q * dy * dy;
                    // q depends on the centre through dx, dy (b2 = 2 b exactly).
                    e.center[0] += -d_q * (2.0 * s.a * dx + s.b2 * dy);
                    e.center[1] += -d_q * (s.b2 * dx + 2.0 * s.c * dy);
                }
                out.push((list[pos as usize], e));
            }
            out
        })
        .collect();
    let mut screen = vec![ScreenGrad::default(); b.prims.len()];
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
    // A splat without screen-space gradient gets zeros (what the chain rule gives it), so it
    // is left out.
    let zero = |sg: &ScreenGrad| {
        sg.opacity == 0.0 && sg.depth == 0.0 && sg.center.iter().chain(&sg.conic).all(|&v| v == 0.0)
    };
    let params: Vec<Option<ParamGrad>> = b
        .order
        .par_iter()
        .zip(&screen)
        .map(|(&i, sg)| if zero(sg) { None } else { chain_to_parameters(g, i as usize, cam, sg) })
        .collect();
    let mut out = GaussianGrads {
        means: vec![[0.0; 3]; g.len()],
        quats: vec![[0.0; 4]; g.len()],
        scales: vec![[0.0; 3]; g.len()],
        opacities: vec![0.0; g.len()],
    };
    for (&i, p) in b.order.iter().zip(params) {
        let (Some(p), i) = (p, i as usize) else { continue };
        for k in 0..3 {
            out.means[i][k] += p.mean[k];
            out.scales[i][k] += p.scale[k];
        }
        out.quats[i] = add4(out.quats[i], p.quat);
        out.opacities[i] += p.opacity;
    }
    out
}

/// One Gaussian's parameter gradients.
struct ParamGrad {
    mean: [f32; 3],
    quat: [f32; 4],
    scale: [f32; 3],
    opacity: f32,
}

type M3 = [[f32; 3]; 3];

/// From screen-space gradients to the Gaussian's mean, quaternion, scales and opacity.
fn chain_to_parameters(g: &Gaussians, i: usize, cam: &Camera, sg: &ScreenGrad) -> Option<ParamGrad> {
    let wm = &cam.world_to_cam;
    let Geometry { t, r, m, jw, p, sa, sb, sc: scc, det } = geometry(g, i, cam)?;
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
    let gr: M3 = std::array::from_fn(|a| std::array::from_fn(|b| gm[a][b] * sc[b]));
    Some(ParamGrad {
        // t = W mu + b.
        mean: std::array::from_fn(|b| (0..3).map(|a| wm[a][b] * gt[a]).sum::<f32>()),
        quat: quat_grad(g.quats[i], &gr),
        // M = R diag(s).
        scale: std::array::from_fn(|b| (0..3).map(|a| gm[a][b] * r[a][b]).sum::<f32>()),
        opacity: sg.opacity,
    })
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
    let (out, state) = render_depth_saved(&g, &cam);
    let mut tensors = std::collections::HashMap::new();
    tensors.insert("depth".to_string(), Tensor::from_vec(out.depth, (h, w), &dev)?);
    tensors.insert("alpha".to_string(), Tensor::from_vec(out.alpha, (h, w), &dev)?);
    if t.contains_key("grad_depth") {
        let gd = get("grad_depth", &[Some(h), Some(w)])?;
        let grads = state.backward(&g, &cam, &gd);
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

    /// Gaussians on a jittered voxel grid (dense, overlapping: tiles stop early, pixels hit the
    /// transmittance floor) plus a few needles and discs, in front of the test camera.
    fn dense_gaussians(seed: u64) -> Gaussians {
        let mut g = random_gaussians(1, seed);
        let extra = random_gaussians(2400, seed + 2);
        for (i, k) in (0..12).flat_map(|i| (0..10).flat_map(move |j| (0..5).map(move |k| (i, j, k)))).enumerate() {
            let (ix, iy, iz) = k;
            for n in 0..4 {
                let e = 4 * i + n;
                let m = extra.means[e];
                g.means.push([-0.6 + 0.1 * ix as f32 + 0.1 * (m[0] + 0.6) / 1.2, -0.5 + 0.1 * iy as f32 + 0.1 * (m[1] + 0.5), 1.0 + 0.1 * iz as f32 + 0.05 * (m[2] - 0.5)]);
                g.quats.push(extra.quats[e]);
                let s = extra.scales[e];
                g.scales.push(match e % 50 {
                    0 => [0.4, 0.004, 0.004],
                    1 => [0.3, 0.3, 0.002],
                    _ => [s[0] * 0.5, s[1] * 0.5, s[2] * 0.5],
                });
                g.opacities.push(extra.opacities[e]);
            }
        }
        g
    }

    #[test]
    fn simd_and_scalar_tile_loops_equal_the_brute_force_rule_on_a_dense_scene() {
        let cam = camera();
        for seed in [5, 9] {
            let g = dense_gaussians(seed);
            let b = bin(&g, &cam);
            let want = brute_force(&g, &cam);
            let scalar = forward(&b, (cam.height, cam.width), false);
            assert_eq!(scalar, want, "scalar tile loop, seed {seed}");
            if simd_available() {
                assert_eq!(forward(&b, (cam.height, cam.width), true), want, "AVX tile loop, seed {seed}");
            }
            let full = want.alpha.iter().filter(|&&a| a > 0.99).count();
            assert!(full > cam.height * cam.width / 4, "seed {seed}: only {full} opaque pixels");
        }
    }

    /// The backward rule with nothing culled, pixel by pixel over all splats.
    fn brute_force_backward(g: &Gaussians, cam: &Camera, grad: &[f32]) -> GaussianGrads {
        let mut splats: Vec<Splat> = (0..g.len()).filter_map(|i| project(g, i, cam)).collect();
        sort_front_to_back(&mut splats);
        let mut screen = vec![ScreenGrad::default(); splats.len()];
        for r in 0..cam.height {
            for c in 0..cam.width {
                let gd = grad[r * cam.width + c];
                let (x, y) = (c as f32 + 0.5, r as f32 + 0.5);
                let (mut t, mut used) = (1.0f32, Vec::new());
                for (k, s) in splats.iter().enumerate() {
                    let a = splat_alpha(s, x, y);
                    if a < MIN_ALPHA {
                        continue;
                    }
                    if t * (1.0 - a) < MIN_TRANSMITTANCE {
                        break;
                    }
                    used.push((k, a, t));
                    t *= 1.0 - a;
                }
                let mut suffix = 0.0f32;
                for &(k, a, t_i) in used.iter().rev() {
                    let (s, e) = (&splats[k], &mut screen[k]);
                    e.depth += gd * t_i * a;
                    let d_alpha = gd * (t_i * s.depth - suffix / (1.0 - a));
                    suffix += t_i * a * s.depth;
                    if s.opacity >= MAX_ALPHA && a >= MAX_ALPHA {
                        continue;
                    }
                    e.opacity += d_alpha * a / s.opacity;
                    let d_q = -0.5 * a * d_alpha;
                    let (dx, dy) = (x - s.center[0], y - s.center[1]);
                    e.conic[0] += d_q * dx * dx;
                    e.conic[1] += d_q * 2.0 * dx * dy;
                    e.conic[2] += d_q * dy * dy;
                    e.center[0] += -d_q * (2.0 * s.conic[0] * dx + 2.0 * s.conic[1] * dy);
                    e.center[1] += -d_q * (2.0 * s.conic[1] * dx + 2.0 * s.conic[2] * dy);
                }
            }
        }
        let mut out = GaussianGrads {
            means: vec![[0.0; 3]; g.len()],
            quats: vec![[0.0; 4]; g.len()],
            scales: vec![[0.0; 3]; g.len()],
            opacities: vec![0.0; g.len()],
        };
        for (s, sg) in splats.iter().zip(&screen) {
            let p = chain_to_parameters(g, s.index, cam, sg).unwrap();
            out.means[s.index] = p.mean;
            out.quats[s.index] = p.quat;
            out.scales[s.index] = p.scale;
            out.opacities[s.index] = p.opacity;
        }
        out
    }

    #[test]
    fn backward_paths_agree_with_each_other_and_with_the_unculled_rule() {
        let cam = camera();
        let g = dense_gaussians(13);
        // Zeros in part of the image: those pixels are left out of the replay.
        let grad: Vec<f32> = (0..cam.height * cam.width).map(|i| if i % 7 == 3 { 0.0 } else { 0.5 + (i % 5) as f32 * 0.1 }).collect();
        let plain = render_depth_backward(&g, &cam, &grad);
        let (fwd, state) = render_depth_saved(&g, &cam);
        assert_eq!(fwd, render_depth(&g, &cam));
        assert_eq!(state.backward(&g, &cam, &grad), plain);
        let scalar = backward(&bin(&g, &cam), &g, &cam, &grad, false);
        assert_eq!(scalar, plain, "scalar and AVX backward");
        // Against the unculled rule: the same terms, summed in another order.
        let want = brute_force_backward(&g, &cam, &grad);
        let close = |name: &str, a: &[f32], b: &[f32]| {
            let scale = b.iter().fold(0.0f32, |m, v| m.max(v.abs()));
            for (i, (x, y)) in a.iter().zip(b).enumerate() {
                assert!((x - y).abs() <= 1e-4 * scale + 1e-6, "{name}[{i}]: {x} vs {y} (scale {scale})");
            }
        };
        close("means", plain.means.as_flattened(), want.means.as_flattened());
        close("quats", plain.quats.as_flattened(), want.quats.as_flattened());
        close("scales", plain.scales.as_flattened(), want.scales.as_flattened());
        close("opacities", &plain.opacities, &want.opacities);
    }

    #[test]
    fn exp_f32_is_within_two_ulp_of_exp_and_the_avx2_lanes_equal_it() {
        let xs: Vec<f32> = (0..2_000_000).map(|i| -87.0 + i as f32 * (175.0 / 2e6)).chain((0..600_000).map(|i| -i as f32 * 1e-5)).collect();
        let mut worst = 0;
        for &x in &xs {
            let (got, want) = (exp_f32(x), (x as f64).exp() as f32);
            worst = worst.max((got.to_bits() as i64 - want.to_bits() as i64).abs());
        }
        assert!(worst <= 2, "exp_f32 is off by {worst} ulp");
        assert_eq!(exp_f32(0.0), 1.0);
        #[cfg(target_arch = "x86_64")]
        if simd_available() {
            for c in xs.chunks_exact(LANES) {
                let mut got = [0.0f32; LANES];
                // SAFETY: AVX2 was detected.
                unsafe {
                    use std::arch::x86_64::*;
                    _mm256_storeu_ps(got.as_mut_ptr(), exp_avx2(_mm256_loadu_ps(c.as_ptr())));
                }
                for (g, &x) in got.iter().zip(c) {
                    assert_eq!(g.to_bits(), exp_f32(x).to_bits(), "exp at {x}");
                }
            }
        }
    }

    #[test]
    fn render_file_round_trip_matches_the_functions() {
        use candle_core::{Device, Tensor};
        let (cam, dev) = (camera(), Device::Cpu);
        let g = dense_gaussians(17);
        let n = g.len();
        let grad: Vec<f32> = (0..cam.height * cam.width).map(|i| (i % 3) as f32 * 0.5).collect();
        let mut t = std::collections::HashMap::new();
        t.insert("means".to_string(), Tensor::from_vec(g.means.concat(), (n, 3), &dev).unwrap());
        t.insert("quats".to_string(), Tensor::from_vec(g.quats.concat(), (n, 4), &dev).unwrap());
        t.insert("scales".to_string(), Tensor::from_vec(g.scales.concat(), (n, 3), &dev).unwrap());
        t.insert("opacities".to_string(), Tensor::from_vec(g.opacities.clone(), n, &dev).unwrap());
        t.insert("K".to_string(), Tensor::from_vec(cam.intrinsics.concat(), (3, 3), &dev).unwrap());
        t.insert("world_to_cam".to_string(), Tensor::from_vec(cam.world_to_cam.concat(), (4, 4), &dev).unwrap());
        t.insert("image_hw".to_string(), Tensor::from_vec(vec![cam.height as i64, cam.width as i64], 2, &dev).unwrap());
        t.insert("grad_depth".to_string(), Tensor::from_vec(grad.clone(), (cam.height, cam.width), &dev).unwrap());
        let dir = std::env::temp_dir().join(format!("rasterizer-test-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let (input, output) = (dir.join("in.safetensors"), dir.join("out.safetensors"));
        candle_core::safetensors::save(&t, &input).unwrap();
        render_file(&input, &output).unwrap();
        let out = candle_core::safetensors::load(&output, &dev).unwrap();
        let flat = |name: &str| out[name].flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let want = render_depth(&g, &cam);
        assert_eq!((flat("depth"), flat("alpha")), (want.depth, want.alpha));
        let grads = render_depth_backward(&g, &cam, &grad);
        assert_eq!(flat("grad_means"), grads.means.concat());
        assert_eq!(flat("grad_quats"), grads.quats.concat());
        assert_eq!(flat("grad_scales"), grads.scales.concat());
        assert_eq!(flat("grad_opacities"), grads.opacities);
        std::fs::remove_dir_all(&dir).unwrap();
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
