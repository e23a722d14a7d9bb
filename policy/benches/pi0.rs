//! Speed of one pi0 action chunk on the golden tiny config (two cameras and a LIBERO prompt, as
//! the harness feeds it): prefix (SigLIP + LM pass filling the KV cache) and the 10 expert
//! steps timed separately, the whole chunk through `infer` at batch 1 and 2, peak memory
//! (VmHWM), and the paper config's FLOPs per chunk. Then GeoPredict's extra inference cost on
//! the same weights (its tensors seeded by `init_geopredict`): the paper's token grid (8 + 8
//! track tokens, 10 x 10 x 7 spatial queries) and a 2 x 2 x 2 grid, and the cost of decoding
//! and rendering the predicted depth of two 224 x 224 cameras when it is asked for.
//!
//! `cargo bench -p geopredict-policy --bench pi0` (set PI0_BENCH_ITERS to change repetitions).

use geopredict_policy::config::{Config, GeoConfig};
use geopredict_policy::io::tokenizer::{fixture, Tokenizer};
use geopredict_policy::{CameraGeometry, Pi0Policy, Policy, PolicyImage, PolicyObservation};
use std::path::PathBuf;
use std::time::Instant;

fn vm_hwm_mib() -> f64 {
    let s = std::fs::read_to_string("/proc/self/status").unwrap_or_default();
    s.lines()
        .find(|l| l.starts_with("VmHWM:"))
        .and_then(|l| l.split_whitespace().nth(1))
        .and_then(|kb| kb.parse::<f64>().ok())
        .map_or(f64::NAN, |kb| kb / 1024.0)
}

fn obs(seed: u64) -> PolicyObservation {
    let img = |key: &str| PolicyImage {
        key: key.into(),
        height: 224,
        width: 224,
        rgb: (0..224 * 224 * 3).map(|i| ((i as u64 * 31 + seed) % 256) as u8).collect(),
    };
    PolicyObservation {
        images: vec![img("base_0_rgb"), img("left_wrist_0_rgb")],
        state: vec![0.1; 8],
        // A LIBERO-long instruction: with the small fixture vocabulary most of it falls back
        // to byte tokens, so the prompt fills the 48 text tokens as a real one would.
        prompt: "put both the alphabet soup and the tomato sauce in the basket".into(),
        keypoints: (0..8).map(|k| [-0.5 + 0.05 * k as f32, 0.0, 1.1]).collect(),
        keypoint_history: Vec::new(),
        cameras: ["agentview", "frontview"].iter().enumerate().map(|(i, name)| camera(name, i as f32)).collect(),
        noise_seed: seed,
    }
}

/// A LIBERO-like camera 1 m in front of and 0.5 m above the table centre, looking at it.
fn camera(name: &str, side: f32) -> CameraGeometry {
    let (y, z) = (0.3 * side - 0.15, 1.55f32);
    let eye = [1.0f32, y, z];
    let f = [-1.0f32, -y, 0.9 - z]; // towards (0, 0, 0.9)
    let n = (f[0] * f[0] + f[1] * f[1] + f[2] * f[2]).sqrt();
    let fwd = f.map(|v| v / n);
    let right = { let r = [fwd[1], -fwd[0], 0.0]; let m = (r[0] * r[0] + r[1] * r[1]).sqrt(); r.map(|v| v / m) };
    let down = [fwd[1] * right[2] - fwd[2] * right[1], fwd[2] * right[0] - fwd[0] * right[2], fwd[0] * right[1] - fwd[1] * right[0]];
    let mut m = [[0f32; 4]; 4];
    for a in 0..3 {
        m[a] = [right[a], down[a], fwd[a], eye[a]];
    }
    m[3][3] = 1.0;
    CameraGeometry { name: name.into(), height: 224, width: 224, intrinsics: [[270.0, 0.0, 112.0], [0.0, 270.0, 112.0], [0.0, 0.0, 1.0]], cam_to_world: m }
}

/// Prefix and expert steps of one sample, then whole chunks via `infer` at batch 1.
fn one_sample(policy: &mut Pi0Policy, label: &str, iters: usize) -> anyhow::Result<()> {
    let one = [obs(0)];
    policy.infer(&one)?; // warm-up
    let (mut prefix_ms, mut steps_ms, mut chunk_ms) = (Vec::new(), Vec::new(), Vec::new());
    for _ in 0..iters {
        let t0 = Instant::now();
        let inputs = policy.inputs(&one)?;
        let st = policy.model.prepare_compact(&inputs)?;
        let t1 = Instant::now();
        let _ = policy.model.denoise(&st, &policy.noise(&one)?)?.to_vec3::<f32>()?;
        prefix_ms.push((t1 - t0).as_secs_f64() * 1e3);
        steps_ms.push(t1.elapsed().as_secs_f64() * 1e3);
        let t = Instant::now();
        policy.infer(&one)?;
        chunk_ms.push(t.elapsed().as_secs_f64() * 1e3);
    }
    println!("{label}: prefix {}, 10 expert steps {}, chunk via infer {}", stats(&prefix_ms), stats(&steps_ms), stats(&chunk_ms));
    Ok(())
}

fn pi0_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../shared/golden/pi0_tiny")
}

fn main() -> anyhow::Result<()> {
    let dir = pi0_dir();
    let iters: usize = std::env::var("PI0_BENCH_ITERS").ok().and_then(|s| s.parse().ok()).unwrap_or(10);
    let mut policy = Pi0Policy::load(&dir)?;
    policy.tokenizer = Some(Tokenizer::from_bytes(&fixture::tiny_model_bytes())?);
    println!("pi0 tiny (golden config), {iters} iterations, threads={}", rayon_threads());
    // The prefix (SigLIP on both cameras + the LM pass filling the KV cache) and the 10 expert
    // steps, timed apart on one sample: `infer` runs exactly this per sample, samples in parallel.
    one_sample(&mut policy, "pi0, one sample", iters)?;
    for b in [1usize, 2] {
        let batch: Vec<_> = (0..b as u64).map(obs).collect();
        policy.infer(&batch)?; // warm-up
        let mut ms = Vec::new();
        for _ in 0..iters {
            let t = Instant::now();
            policy.infer(&batch)?;
            ms.push(t.elapsed().as_secs_f64() * 1e3);
        }
        let mean = ms.iter().sum::<f64>() / ms.len() as f64;
        println!("batch {b}: {} per chunk via infer ({:.1} ms per sample)", stats(&ms), mean / b as f64);
    }
    println!("peak memory (VmHWM): {:.1} MiB", vm_hwm_mib());

    // GeoPredict beside pi0, same weights, chunks interleaved (pi0, paper grid, small grid,
    // pi0, ...) so that drift in this machine's speed hits all three alike.
    let tmp = std::env::temp_dir().join(format!("geopredict-bench-{}", std::process::id()));
    let mut rows: Vec<(&str, Pi0Policy, Vec<f64>)> = vec![("pi0", policy, Vec::new())];
    for (label, name, geo) in [
        ("geopredict, paper grid (716 extra tokens)", "paper", GeoConfig::paper()),
        ("geopredict, 2x2x2 grid (24 extra tokens)", "small", GeoConfig { voxel_size: 0.2, ..GeoConfig::paper() }),
    ] {
        let dir = tmp.join(name);
        geopredict_policy::train::init_geopredict(&pi0_dir(), &dir, &geo, 0)?;
        let mut p = Pi0Policy::load(&dir)?;
        p.tokenizer = Some(Tokenizer::from_bytes(&fixture::tiny_model_bytes())?);
        rows.push((label, p, Vec::new()));
    }
    std::fs::remove_dir_all(&tmp)?;
    let one = [obs(0)];
    for (_, p, _) in rows.iter_mut() {
        p.infer(&one)?; // warm-up
    }
    for _ in 0..iters {
        for (_, p, ms) in rows.iter_mut() {
            let t = Instant::now();
            p.infer(&one)?;
            ms.push(t.elapsed().as_secs_f64() * 1e3);
        }
    }
    let mean = |ms: &[f64]| ms.iter().sum::<f64>() / ms.len() as f64;
    let min = |ms: &[f64]| ms.iter().copied().fold(f64::INFINITY, f64::min);
    let (pi0_mean, pi0_min) = (mean(&rows[0].2), min(&rows[0].2));
    for (label, p, ms) in rows.iter_mut() {
        println!(
            "{label}: chunk {} = {:+.1} ms mean ({:+.0} %), {:+.1} ms min over pi0",
            stats(ms),
            mean(ms) - pi0_mean,
            100.0 * (mean(ms) / pi0_mean - 1.0),
            min(ms) - pi0_min
        );
        if p.model.geo.is_none() {
            continue;
        }
        p.predict_depth = true;
        let mut with_depth = Vec::new();
        for _ in 0..iters.min(5) {
            let t = Instant::now();
            p.infer(&one)?;
            with_depth.push(t.elapsed().as_secs_f64() * 1e3);
        }
        println!("  with --predicted-depth (2 cameras 224x224): chunk {} ({:+.1} ms)", stats(&with_depth), mean(&with_depth) - mean(ms));
    }
    println!("peak memory (VmHWM) after GeoPredict: {:.1} MiB", vm_hwm_mib());
    let f = Config::pi0_paper().flops_per_chunk();
    let g = Config { geopredict: Some(GeoConfig::paper()), ..Config::pi0_paper() }.flops_per_chunk();
    println!("FLOPs per chunk, GeoPredict at paper scale: {:.2} T (prefix {:.2}, expert {:.2})", g.total() / 1e12, g.prefix / 1e12, g.expert / 1e12);
    let tiny = Config::from_file(&dir.join("config.json"))?.flops_per_chunk();
    println!(
        "FLOPs per chunk: paper {:.2} T (vision {:.2}, prefix {:.2}, expert {:.2}); tiny {:.2} G",
        f.total() / 1e12,
        f.vision / 1e12,
        f.prefix / 1e12,
        f.expert / 1e12,
        tiny.total() / 1e9
    );
    Ok(())
}

/// "mean X ms (min Y)": the mean is the number to report, the min shows the noise floor.
fn stats(ms: &[f64]) -> String {
    let mean = ms.iter().sum::<f64>() / ms.len() as f64;
    let min = ms.iter().copied().fold(f64::INFINITY, f64::min);
    format!("mean {mean:.1} ms (min {min:.1})")
}

fn rayon_threads() -> String {
    std::env::var("RAYON_NUM_THREADS").unwrap_or_else(|_| "default".into())
}
