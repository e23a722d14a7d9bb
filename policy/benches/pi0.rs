//! Speed of one pi0 action chunk on the golden tiny config: prefix (SigLIP + LM pass filling
//! the KV cache) and the 10 expert steps timed separately, at batch 1 and 2, plus peak memory
//! (VmHWM) and the paper config's FLOPs per chunk.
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
        noise_seed: seed,
    }
}

fn main() -> anyhow::Result<()> {
    let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../shared/golden/pi0_tiny");
    let iters: usize = std::env::var("PI0_BENCH_ITERS").ok().and_then(|s| s.parse().ok()).unwrap_or(10);
    let mut policy = Pi0Policy::load(&dir)?;
    policy.tokenizer = Some(Tokenizer::from_bytes(&fixture::tiny_model_bytes())?);
    println!("pi0 tiny (golden config), {iters} iterations, threads={}", rayon_threads());
    for b in [1usize, 2] {
        let batch: Vec<_> = (0..b as u64).map(obs).collect();
        policy.infer(&batch)?; // warm-up
        let (mut prefix_ms, mut steps_ms, mut total_ms) = (0.0, 0.0, 0.0);
        for _ in 0..iters {
            let t0 = Instant::now();
            let inputs = policy.inputs(&batch)?;
            let noise = policy.noise(&batch)?;
            let st = policy.model.prepare_compact(&inputs)?;
            let t1 = Instant::now();
            let x = policy.model.denoise(&st, &noise)?;
            let _ = x.to_vec3::<f32>()?;
            let t2 = Instant::now();
            policy.infer(&batch)?;
            let t3 = Instant::now();
            prefix_ms += (t1 - t0).as_secs_f64() * 1e3;
            steps_ms += (t2 - t1).as_secs_f64() * 1e3;
            total_ms += (t3 - t2).as_secs_f64() * 1e3;
        }
        let n = iters as f64;
        let inputs = policy.inputs(&batch)?;
        let t0 = Instant::now();
        for _ in 0..iters {
            let _ = policy.model.embed_images(&inputs.images)?;
        }
        let vision_ms = t0.elapsed().as_secs_f64() * 1e3 / iters as f64;
        println!(
            "batch {b}: vision towers alone {vision_ms:.1} ms (inside the prefix time)"
        );
        println!(
            "batch {b}: {:.1} ms per chunk via infer ({:.1} ms per sample); prefix {:.1} ms, 10 expert steps {:.1} ms",
            total_ms / n,
            total_ms / n / b as f64,
            prefix_ms / n,
            steps_ms / n
        );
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

fn rayon_threads() -> String {
    std::env::var("RAYON_NUM_THREADS").unwrap_or_else(|_| "default".into())
}
