//! Speed of the depth rasterizer on a GeoPredict-like scene: Gaussians on a voxel grid over a
//! 1.6 m x 1.6 m x 1.0 m workspace (4 per voxel, jittered inside it) plus 8 x 64 small ones
//! around a few points, seen by a LIBERO-like agentview camera (224x224, f = 270, above and
//! in front of the table). Times the forward (`render_depth`) and forward + backward
//! (`render_depth_saved` + `backward`, and `render_depth` + `render_depth_backward`), median
//! of RASTER_BENCH_ITERS (default 10), at the paper's count (40x40x25 x 4 + 512 = 160,512) and
//! at the tiny GeoPredict config's (0.2 m voxels: 8x8x5 x 4 + 512 = 1,792). Writes the paper
//! scene as a `render-depth` input file; with RASTER_BENCH_PYTHON set to a python with numpy, runs
//! envs/python/tools/rasterize_numpy.py on it and prints its forward time and its largest
//! difference from the Rust depth. RASTER_BENCH_ONLY=paper (or tiny) runs one count only.
//!
//! `cargo bench -p geopredict-policy --bench rasterizer`; times are wall clock, so other load on
//! the machine shows in them (the minimum is printed beside the median, and the CPU time of
//! all threads per run, which such load hardly changes).

use geopredict_policy::geopredict::rasterizer::{
    render_depth, render_depth_backward, render_depth_saved, Camera, Gaussians,
};
use std::path::{Path, PathBuf};
use std::time::Instant;

/// splitmix64: a fixed, seeded stream (the scene must not depend on a crate's RNG version).
struct Rng(u64);

impl Rng {
    fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }
    /// Uniform in [0, 1).
    fn unit(&mut self) -> f32 {
        (self.next_u64() >> 40) as f32 / (1u64 << 24) as f32
    }
    fn uniform(&mut self, lo: f32, hi: f32) -> f32 {
        lo + (hi - lo) * self.unit()
    }
    /// Standard normal (Box-Muller).
    fn normal(&mut self) -> f32 {
        let u = 1.0 - self.unit();
        let v = self.unit();
        (-2.0 * u.ln()).sqrt() * (std::f32::consts::TAU * v).cos()
    }
}

/// Workspace: x, y in [-0.8, 0.8] m, z (up) in [0, 1.0] m.
const LO: [f32; 3] = [-0.8, -0.8, 0.0];
const SIZE: [f32; 3] = [1.6, 1.6, 1.0];

/// `nx * ny * nz` voxels, 4 Gaussians each (scales 1/4 to 3/4 of the voxel edge: 0.01 to 0.03
/// m at 0.04 m voxels), plus 8 points x 64 small Gaussians.
fn scene(n: [usize; 3], seed: u64) -> Gaussians {
    let mut rng = Rng(seed);
    let mut g = Gaussians::default();
    let vox: [f32; 3] = std::array::from_fn(|a| SIZE[a] / n[a] as f32);
    let edge = vox[0].min(vox[1]).min(vox[2]);
    let push = |g: &mut Gaussians, rng: &mut Rng, mean: [f32; 3], s_lo: f32, s_hi: f32| {
        g.means.push(mean);
        g.quats.push([rng.normal(), rng.normal(), rng.normal(), rng.normal()]);
        g.scales.push([rng.uniform(s_lo, s_hi), rng.uniform(s_lo, s_hi), rng.uniform(s_lo, s_hi)]);
        g.opacities.push(rng.uniform(0.05, 0.95));
    };
    for i in 0..n[0] {
        for j in 0..n[1] {
            for k in 0..n[2] {
                for _ in 0..4 {
                    let idx = [i, j, k];
                    let mean = std::array::from_fn(|a| LO[a] + vox[a] * (idx[a] as f32 + rng.unit()));
                    push(&mut g, &mut rng, mean, 0.25 * edge, 0.75 * edge);
                }
            }
        }
    }
    // Refined Gaussians around 8 points (keypoints, say) inside the workspace.
    for _ in 0..8 {
        let p: [f32; 3] = std::array::from_fn(|a| LO[a] + SIZE[a] * rng.uniform(0.2, 0.8));
        for _ in 0..64 {
            let mean = std::array::from_fn(|a| p[a] + 0.01 * rng.normal());
            push(&mut g, &mut rng, mean, 0.003, 0.01);
        }
    }
    g
}

/// Agentview-like: eye in front of and above the table, looking at the workspace centre.
fn camera() -> Camera {
    let (eye, target) = ([0.0f32, -1.75, 1.75], [0.0f32, 0.0, 0.35]);
    let sub = |a: [f32; 3], b: [f32; 3]| [a[0] - b[0], a[1] - b[1], a[2] - b[2]];
    let cross = |a: [f32; 3], b: [f32; 3]| [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]];
    let unit = |a: [f32; 3]| {
        let n = (a[0] * a[0] + a[1] * a[1] + a[2] * a[2]).sqrt();
        a.map(|v| v / n)
    };
    // OpenCV axes: x right, y down, z forward.
    let fwd = unit(sub(target, eye));
    let right = unit(cross(fwd, [0.0, 0.0, 1.0]));
    let down = cross(fwd, right);
    let rot = [right, down, fwd];
    let t: [f32; 3] = std::array::from_fn(|r| -(rot[r][0] * eye[0] + rot[r][1] * eye[1] + rot[r][2] * eye[2]));
    let mut w2c = [[0.0f32; 4]; 4];
    for r in 0..3 {
        w2c[r] = [rot[r][0], rot[r][1], rot[r][2], t[r]];
    }
    w2c[3][3] = 1.0;
    Camera { intrinsics: [[270.0, 0.0, 112.0], [0.0, 270.0, 112.0], [0.0, 0.0, 1.0]], world_to_cam: w2c, height: 224, width: 224 }
}

/// Share of the Gaussians whose centre projects inside the image.
fn in_view(g: &Gaussians, cam: &Camera) -> f64 {
    let w = &cam.world_to_cam;
    let k = &cam.intrinsics;
    let inside = g
        .means
        .iter()
        .filter(|m| {
            let t: [f32; 3] = std::array::from_fn(|r| w[r][0] * m[0] + w[r][1] * m[1] + w[r][2] * m[2] + w[r][3]);
            let (u, v) = (k[0][0] * t[0] / t[2] + k[0][2], k[1][1] * t[1] / t[2] + k[1][2]);
            t[2] > 0.01 && (0.0..cam.width as f32).contains(&u) && (0.0..cam.height as f32).contains(&v)
        })
        .count();
    inside as f64 / g.len() as f64
}

/// A smooth, deterministic loss weight.
fn grad_depth(cam: &Camera) -> Vec<f32> {
    (0..cam.height * cam.width).map(|i| 0.5 + 0.5 * ((i % cam.width) as f32 * 0.05 + (i / cam.width) as f32 * 0.03).sin()).collect()
}

/// CPU time of all this process's threads so far, in ns (Linux schedstat; 0 elsewhere).
fn cpu_ns() -> u64 {
    let Ok(dir) = std::fs::read_dir("/proc/self/task") else { return 0 };
    dir.filter_map(|e| std::fs::read_to_string(e.ok()?.path().join("schedstat")).ok())
        .filter_map(|s| s.split_whitespace().next()?.parse::<u64>().ok())
        .sum()
}

/// Median and minimum wall time of `iters` runs after a warm-up, and the mean CPU time (all
/// threads) of a run, in ms. Other load on the machine stretches wall time, hardly CPU time.
fn time_ms(iters: usize, mut f: impl FnMut()) -> (f64, f64, f64) {
    f(); // warm-up
    let cpu0 = cpu_ns();
    let mut ms: Vec<f64> = (0..iters)
        .map(|_| {
            let t0 = Instant::now();
            f();
            t0.elapsed().as_secs_f64() * 1e3
        })
        .collect();
    let cpu = (cpu_ns() - cpu0) as f64 / 1e6 / iters as f64;
    ms.sort_by(f64::total_cmp);
    (ms[ms.len() / 2], ms[0], cpu)
}

fn save_scene(g: &Gaussians, cam: &Camera, grad: &[f32], path: &Path) -> anyhow::Result<()> {
    use candle_core::{Device, Tensor};
    let dev = Device::Cpu;
    let n = g.len();
    let mut t = std::collections::HashMap::new();
    t.insert("means".to_string(), Tensor::from_vec(g.means.concat(), (n, 3), &dev)?);
    t.insert("quats".to_string(), Tensor::from_vec(g.quats.concat(), (n, 4), &dev)?);
    t.insert("scales".to_string(), Tensor::from_vec(g.scales.concat(), (n, 3), &dev)?);
    t.insert("opacities".to_string(), Tensor::from_vec(g.opacities.clone(), n, &dev)?);
    t.insert("K".to_string(), Tensor::from_vec(cam.intrinsics.concat(), (3, 3), &dev)?);
    t.insert("world_to_cam".to_string(), Tensor::from_vec(cam.world_to_cam.concat(), (4, 4), &dev)?);
    t.insert("image_hw".to_string(), Tensor::from_vec(vec![cam.height as i64, cam.width as i64], 2, &dev)?);
    t.insert("grad_depth".to_string(), Tensor::from_vec(grad.to_vec(), (cam.height, cam.width), &dev)?);
    candle_core::safetensors::save(&t, path)?;
    Ok(())
}

/// Runs the NumPy rasterizer on `input`; prints its time and its largest difference from `depth`.
fn numpy_check(python: &str, input: &Path, depth: &[f32], alpha: &[f32], iters: usize) -> anyhow::Result<()> {
    let script = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../envs/python/tools/rasterize_numpy.py");
    let out = input.with_file_name("rasterizer_bench_numpy_out.safetensors");
    // cargo bench runs in policy/: a relative path is read from the workspace root, where the
    // docs' commands are typed.
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..");
    let python = if Path::new(python).is_relative() && python.contains('/') { root.join(python) } else { PathBuf::from(python) };
    let res = std::process::Command::new(&python)
        .arg(&script)
        .arg(input)
        .arg("--out")
        .arg(&out)
        .arg("--iters")
        .arg(iters.to_string())
        .output()
        .map_err(|e| anyhow::anyhow!("RASTER_BENCH_PYTHON={}: {e}; set it to a python with numpy, e.g. .venv/reference/bin/python", python.display()))?;
    anyhow::ensure!(res.status.success(), "{} failed: {}", script.display(), String::from_utf8_lossy(&res.stderr));
    let stdout = String::from_utf8_lossy(&res.stdout);
    for line in stdout.lines() {
        println!("  numpy: {line}");
    }
    let t = candle_core::safetensors::load(&out, &candle_core::Device::Cpu)?;
    let np_depth: Vec<f32> = t["depth"].flatten_all()?.to_vec1()?;
    let np_alpha: Vec<f32> = t["alpha"].flatten_all()?.to_vec1()?;
    let diff = |a: &[f32], b: &[f32]| a.iter().zip(b).map(|(x, y)| (x - y).abs()).fold(0.0f32, f32::max);
    let differing = depth.iter().zip(&np_depth).filter(|(x, y)| x != y).count();
    println!(
        "  numpy vs rust: max |depth diff| {:.3e} m, max |alpha diff| {:.3e}, {differing} of {} pixels not bit-equal",
        diff(depth, &np_depth),
        diff(alpha, &np_alpha),
        depth.len()
    );
    Ok(())
}

fn main() -> anyhow::Result<()> {
    let iters: usize = std::env::var("RASTER_BENCH_ITERS").ok().and_then(|s| s.parse().ok()).unwrap_or(10).max(1);
    let cam = camera();
    let grad = grad_depth(&cam);
    println!("rasterizer bench: 224x224, f=270, {iters} iterations (median), threads={}", rayon::current_num_threads());
    // RASTER_BENCH_ONLY=paper or tiny runs one of them.
    let only = std::env::var("RASTER_BENCH_ONLY").unwrap_or_default();
    for (name, n) in [("paper", [40, 40, 25]), ("tiny", [8, 8, 5])] {
        if !only.is_empty() && only != name {
            continue;
        }
        let g = scene(n, 7);
        let covered = render_depth(&g, &cam).alpha.iter().filter(|&&a| a > 0.5).count() as f64 / (224.0 * 224.0);
        println!(
            "{name}: {}x{}x{} voxels x 4 + 8 x 64 = {} Gaussians, {:.1}% of centres in view, {:.1}% of pixels alpha > 0.5",
            n[0],
            n[1],
            n[2],
            g.len(),
            100.0 * in_view(&g, &cam),
            100.0 * covered
        );
        let fwd = time_ms(iters, || {
            std::hint::black_box(render_depth(&g, &cam));
        });
        let fwd_bwd = time_ms(iters, || {
            let (out, state) = render_depth_saved(&g, &cam);
            std::hint::black_box((out, state.backward(&g, &cam, &grad)));
        });
        let separate = time_ms(iters, || {
            std::hint::black_box((render_depth(&g, &cam), render_depth_backward(&g, &cam, &grad)));
        });
        println!("  forward {:.1} ms (min {:.1}, cpu {:.1})", fwd.0, fwd.1, fwd.2);
        println!("  forward + backward {:.1} ms (min {:.1}, cpu {:.1}; render_depth_saved + backward)", fwd_bwd.0, fwd_bwd.1, fwd_bwd.2);
        println!(
            "  forward + backward {:.1} ms (min {:.1}, cpu {:.1}; render_depth + render_depth_backward, binning twice)",
            separate.0, separate.1, separate.2
        );
        if name == "paper" {
            let dir = PathBuf::from(env!("CARGO_TARGET_TMPDIR"));
            std::fs::create_dir_all(&dir)?;
            let path = dir.join("rasterizer_bench_paper.safetensors");
            save_scene(&g, &cam, &grad, &path)?;
            println!("  scene written to {}", path.display());
            match std::env::var("RASTER_BENCH_PYTHON") {
                Ok(py) if !py.is_empty() => {
                    let out = render_depth(&g, &cam);
                    numpy_check(&py, &path, &out.depth, &out.alpha, iters.min(3))?;
                }
                _ => println!("  (set RASTER_BENCH_PYTHON to a python with numpy to compare the NumPy rasterizer)"),
            }
        }
    }
    Ok(())
}
