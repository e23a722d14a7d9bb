//! Speed of one pi0 action chunk on the golden tiny config (two cameras and a LIBERO prompt, as
//! the harness feeds it): prefix (SigLIP + LM pass filling the KV cache) and the 10 expert
//! steps timed separately, the whole chunk through `infer` at batch 1 and 2, peak memory
//! (VmHWM), and the paper config's FLOPs per chunk.
//!
//! `cargo bench -p geopredict-policy --bench pi0` (set PI0_BENCH_ITERS to change repetitions).

use geopredict_policy::config::Config;
use geopredict_policy::tokenizer::{fixture, Tokenizer};
use geopredict_policy::{Pi0Policy, Policy, PolicyImage, PolicyObservation};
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
        keypoints: vec![[0.0; 3]; 8],
        cameras: vec![],
        noise_seed: seed,
    }
}

fn main() -> anyhow::Result<()> {
    let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../shared/golden/pi0_tiny");
    let iters: usize = std::env::var("PI0_BENCH_ITERS").ok().and_then(|s| s.parse().ok()).unwrap_or(10);
    let mut policy = Pi0Policy::load(&dir)?;
    policy.tokenizer = Some(Tokenizer::from_bytes(&fixture::tiny_model_bytes())?);
    println!("pi0 tiny (golden config), {iters} iterations, threads={}", rayon_threads());
    // The prefix (SigLIP on both cameras + the LM pass filling the KV cache) and the 10 expert
    // steps, timed apart on one sample: `infer` runs exactly this per sample, samples in parallel.
    let one = [obs(0)];
    policy.infer(&one)?; // warm-up
    let (mut prefix_ms, mut steps_ms) = (Vec::new(), Vec::new());
    for _ in 0..iters {
        let t0 = Instant::now();
        let inputs = policy.inputs(&one)?;
        let st = policy.model.prepare_compact(&inputs)?;
        let t1 = Instant::now();
        let _ = policy.model.denoise(&st, &policy.noise(&one)?)?.to_vec3::<f32>()?;
        prefix_ms.push((t1 - t0).as_secs_f64() * 1e3);
        steps_ms.push(t1.elapsed().as_secs_f64() * 1e3);
    }
    println!("one sample: prefix {}, 10 expert steps {}", stats(&prefix_ms), stats(&steps_ms));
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
    let f = Config::pi0_paper().flops_per_chunk();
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
