//! A paper-size pi0 checkpoint (So400m/14 + gemma_2b + gemma_300m, 3.5 B values) in lerobot's
//! layout, bf16 on disk, random weights: written once, then loaded in a child process that
//! reports load time and peak RSS against the f32 model's size (the target: at most 1.3x),
//! whether every published tensor was consumed (none missing, none left over), and the time of
//! one action chunk on this CPU.
//!
//! `cargo bench -p geopredict-policy --bench paper_checkpoint [-- DIR]` (default
//! `$TMPDIR/geopredict-paper-checkpoint`; about 7.5 GB of disk and 19 GB of RAM; the file is
//! kept for reruns, delete DIR to remake it).

use geopredict_policy::config::Config;
use geopredict_policy::io::layout;
use geopredict_policy::io::tokenizer::fixture;
use geopredict_policy::{Pi0Policy, Policy, PolicyImage, PolicyObservation};
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};
use std::time::Instant;

fn status_mib(field: &str) -> f64 {
    let s = std::fs::read_to_string("/proc/self/status").unwrap_or_default();
    s.lines()
        .find(|l| l.starts_with(field))
        .and_then(|l| l.split_whitespace().nth(1))
        .and_then(|kb| kb.parse::<f64>().ok())
        .map_or(f64::NAN, |kb| kb / 1024.0)
}

/// lerobot's hub names (`lerobot/pi0_base`): openpi's PyTorch names, the tied embedding stored
/// as `lm_head`, and the action expert's `lm_head`, which pi0 never reads.
fn published_tensors(cfg: &Config) -> Vec<(String, Vec<usize>)> {
    let mut t: Vec<(String, Vec<usize>)> = layout::expected_tensors(cfg)
        .into_iter()
        .map(|(n, s)| {
            let n = if n.ends_with("language_model.embed_tokens.weight") { "paligemma_with_expert.paligemma.lm_head.weight".to_string() } else { n };
            (n, s)
        })
        .collect();
    t.push(("paligemma_with_expert.gemma_expert.lm_head.weight".into(), vec![cfg.paligemma_lm.vocab_size, cfg.action_expert.width]));
    t
}

/// bf16 safetensors streamed to disk: small uniform values from a xorshift generator.
fn write_checkpoint(dir: &Path, cfg: &Config) -> std::io::Result<u64> {
    std::fs::create_dir_all(dir)?;
    let tensors = published_tensors(cfg);
    let mut header = serde_json::Map::new();
    let mut offset = 0u64;
    for (name, shape) in &tensors {
        let bytes = 2 * shape.iter().product::<usize>() as u64;
        header.insert(name.clone(), serde_json::json!({"dtype": "BF16", "shape": shape, "data_offsets": [offset, offset + bytes]}));
        offset += bytes;
    }
    header.insert("__metadata__".into(), serde_json::json!({"format": "pt"}));
    let mut text = serde_json::to_vec(&header)?;
    while text.len() % 8 != 0 {
        text.push(b' ');
    }
    let tmp = dir.join("model.safetensors.tmp");
    let mut w = BufWriter::with_capacity(1 << 22, std::fs::File::create(&tmp)?);
    w.write_all(&(text.len() as u64).to_le_bytes())?;
    w.write_all(&text)?;
    let mut state = 0x9E37_79B9_7F4A_7C15u64;
    let mut chunk = vec![0u8; 1 << 22];
    let mut left = offset as usize;
    while left > 0 {
        let n = left.min(chunk.len());
        for pair in chunk[..n].chunks_exact_mut(2) {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            // Uniform in about [-0.03, 0.03]: finite activations through 18 layers.
            let v = ((state >> 40) as f32 / (1u64 << 24) as f32 - 0.5) * 0.06;
            pair.copy_from_slice(&half_bits(v).to_le_bytes());
        }
        w.write_all(&chunk[..n])?;
        left -= n;
    }
    w.flush()?;
    drop(w);
    std::fs::rename(&tmp, dir.join("model.safetensors"))?;
    let config = serde_json::json!({
        "type": "pi0", "paligemma_variant": "gemma_2b", "action_expert_variant": "gemma_300m", "dtype": "bfloat16",
        "chunk_size": 50, "n_action_steps": 50, "max_state_dim": 32, "max_action_dim": 32, "num_inference_steps": 10,
        "tokenizer_max_length": 48, "input_features": {}, "output_features": {},
        "normalization_mapping": {"VISUAL": "IDENTITY", "STATE": "MEAN_STD", "ACTION": "MEAN_STD"}
    });
    std::fs::write(dir.join("config.json"), config.to_string())?;
    std::fs::write(dir.join("tokenizer.model"), fixture::tiny_model_bytes())?;
    let unit = |n: usize| candle_core::Tensor::from_vec(vec![1f32; n], n, &candle_core::Device::Cpu).unwrap();
    let zero = |n: usize| candle_core::Tensor::from_vec(vec![0f32; n], n, &candle_core::Device::Cpu).unwrap();
    let pre = std::collections::HashMap::from([
        ("observation.state.mean".to_string(), zero(32)),
        ("observation.state.std".to_string(), unit(32)),
        ("action.mean".to_string(), zero(32)),
        ("action.std".to_string(), unit(32)),
    ]);
    candle_core::safetensors::save(&pre, dir.join("policy_preprocessor_step_6_normalizer_processor.safetensors")).unwrap();
    Ok(offset)
}

/// f32 → bf16 bits, round to nearest even.
fn half_bits(v: f32) -> u16 {
    let b = v.to_bits() as u64;
    ((b + 0x7FFF + ((b >> 16) & 1)) >> 16) as u16
}

fn observation() -> PolicyObservation {
    let img = |key: &str, salt: usize| PolicyImage { key: key.into(), height: 224, width: 224, rgb: (0..224 * 224 * 3).map(|i| ((i * 31 + salt) % 256) as u8).collect() };
    PolicyObservation {
        images: vec![img("base_0_rgb", 1), img("left_wrist_0_rgb", 2)],
        state: vec![0.1; 8],
        prompt: "put both the alphabet soup and the tomato sauce in the basket".into(),
        keypoints: Vec::new(),
        keypoint_history: Vec::new(),
        cameras: Vec::new(),
        noise_seed: 0,
    }
}

/// The child: load, measure, act once.
fn load_and_report(dir: &Path) {
    let rss0 = status_mib("VmRSS:");
    let (lines, complete) = layout::inspect(dir).expect("inspect");
    let ckpt = layout::open(dir).expect("open");
    let paper = Config::pi0_paper();
    let same = ckpt.config.vision == paper.vision && ckpt.config.paligemma_lm == paper.paligemma_lm && ckpt.config.action_expert == paper.action_expert;
    let read: usize = layout::expected_tensors(&ckpt.config).iter().map(|(_, s)| s.iter().product::<usize>()).sum();
    let f32_mib = read as f64 * 4.0 / (1 << 20) as f64;
    let t = Instant::now();
    let mut policy = Pi0Policy::load(dir).expect("load");
    let load_s = t.elapsed().as_secs_f64();
    let hwm_load = status_mib("VmHWM:");
    let rss_load = status_mib("VmRSS:");
    let t = Instant::now();
    let out = policy.infer(&[observation()]).expect("infer");
    let chunk_s = t.elapsed().as_secs_f64();
    let finite = out[0].actions.iter().flatten().all(|v| v.is_finite());
    println!("layout: {} (config from tensor shapes equals Config::pi0_paper: {same})", ckpt.layout.name());
    for l in lines.iter().filter(|l| l.starts_with("weights") || l.starts_with("not model") || l.starts_with("problem") || l.starts_with("tensors")) {
        println!("  {l}");
    }
    println!("every published tensor consumed, none missing: {complete}");
    println!("f32 model (tensors pi0 reads): {f32_mib:.0} MiB ({:.3} B values)", read as f64 / 1e9);
    println!("load: {load_s:.1} s; peak RSS {hwm_load:.0} MiB = {:.3}x the f32 model (RSS before {rss0:.0} MiB, after {rss_load:.0} MiB)", hwm_load / f32_mib);
    println!("one action chunk (2 cameras 224 px, 10 denoising steps, batch 1): {chunk_s:.1} s; actions finite: {finite}; peak RSS after {:.0} MiB", status_mib("VmHWM:"));
}

fn main() {
    let args: Vec<String> = std::env::args().skip(1).filter(|a| a != "--bench").collect();
    if args.first().map(String::as_str) == Some("--child") {
        load_and_report(Path::new(&args[1]));
        return;
    }
    let dir = args.first().map(PathBuf::from).unwrap_or_else(|| std::env::temp_dir().join("geopredict-paper-checkpoint"));
    if !dir.join("model.safetensors").exists() {
        let t = Instant::now();
        let bytes = write_checkpoint(&dir, &Config::pi0_paper()).expect("writing the synthetic checkpoint");
        println!("wrote {} ({:.2} GB bf16) in {:.0} s", dir.display(), bytes as f64 / 1e9, t.elapsed().as_secs_f64());
    }
    // A fresh process, so that its peak RSS is the load's alone.
    let status = std::process::Command::new(std::env::current_exe().unwrap()).arg("--child").arg(&dir).status().expect("spawning the load");
    std::process::exit(status.code().unwrap_or(1));
}
