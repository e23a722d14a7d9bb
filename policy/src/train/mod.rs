//! Training: every weight as a candle `Var` with a seeded initialisation of the tensors a
//! checkpoint lacks (GeoPredict's, when starting from pi0; all of them, from scratch), the
//! optimiser (`adamw`), the learning-rate schedule (`schedule`) and the training step,
//! checkpoint writing and resuming (`trainer`). What a batch holds comes from the harness,
//! which knows the datasets; nothing here knows a simulator.
//!
//! Gradients: the fused CPU kernels (softmax, attention, RMSNorm, LayerNorm, RoPE) record no
//! backward, so each falls back to differentiable candle ops when its input tracks gradients
//! (`Tensor::track_op`); inference on loaded weights keeps the fast kernels. GELU's fused
//! kernel has a fused backward and runs in training too.
//! `Lin` keeps a transposed copy of each weight, so a model must be rebuilt with
//! [`Trainable::model`] after every optimiser step.

use crate::io::checkpoint::{safetensors_files, Weights};
use crate::config::{Config, GeoConfig};
use crate::model::pi0::Pi0;
use candle_core::{DType, Device, Result, Tensor, Var};
use candle_nn::{VarBuilder, VarMap};
use rand::SeedableRng;
use rand_distr::{Distribution, Normal};

pub mod adamw;
pub mod schedule;
pub mod trainer;

/// Makes every candle op run on its caller's thread, for a process that trains with shards
/// ([`trainer::Trainer::train_step_sharded`]): one shard per rayon thread, no op split
/// across cores. candle reads its thread counts from the environment (`CANDLE_NUM_THREADS`
/// for elementwise ops, once; `RAYON_NUM_THREADS` for matmuls, at every call), so rayon's
/// own pool is built first at its default size and the variables are set after. Call it
/// before the first candle op, while the process has no other thread reading the environment.
pub fn single_threaded_ops() {
    // An error means the pool already exists (built by an earlier call): nothing to do.
    let _ = rayon::ThreadPoolBuilder::new().build_global();
    // Setting the environment races only with another thread reading it; rayon's workers
    // read it only when built, above.
    std::env::set_var("CANDLE_NUM_THREADS", "1");
    std::env::set_var("RAYON_NUM_THREADS", "1");
}

pub struct Trainable {
    pub cfg: Config,
    pub varmap: VarMap,
    device: Device,
}

impl Trainable {
    /// Every checkpoint tensor becomes a `Var`. Tensors the model needs and the checkpoint
    /// lacks (GeoPredict's, when starting from pi0; every one, from scratch) are initialised
    /// from `seed`: `[out, in]` weights ~ N(0, 1/in), convolution kernels ~ N(0, 1/fan-in),
    /// biases 0, LayerNorm scales 1 (RMSNorm stores `scale - 1`, so ~0 like the rest),
    /// queries and other tensors ~ N(0, 0.02²).
    pub fn new(cfg: &Config, weights: Weights, seed: u64, dev: &Device) -> Result<Self> {
        let varmap = VarMap::new();
        {
            let mut data = varmap.data().lock().expect("varmap lock");
            for (name, t) in weights.into_tensors() {
                data.insert(name, Var::from_tensor(&t)?);
            }
        }
        let before: std::collections::HashSet<String> = varmap.data().lock().expect("varmap lock").keys().cloned().collect();
        let this = Self { cfg: cfg.clone(), varmap, device: dev.clone() };
        this.model()?; // creates the missing Vars
        let mut new: Vec<(String, Var)> =
            this.varmap.data().lock().expect("varmap lock").iter().filter(|(n, _)| !before.contains(*n)).map(|(n, v)| (n.clone(), v.clone())).collect();
        new.sort_by(|a, b| a.0.cmp(&b.0));
        let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
        for (name, var) in new {
            let dims = var.dims().to_vec();
            let layer_norm = ["layer_norm1.weight", "layer_norm2.weight", "post_layernorm.weight"].iter().any(|s| name.ends_with(s));
            if layer_norm {
                var.set(&Tensor::ones(dims, DType::F32, dev)?)?;
                continue;
            }
            let std = if name.ends_with(".bias") {
                0.0
            } else if name.ends_with(".weight") && dims.len() == 4 {
                (dims[1..].iter().product::<usize>() as f64).powf(-0.5)
            } else if name.ends_with(".weight") && dims.len() == 2 {
                (dims[1] as f64).powf(-0.5)
            } else {
                0.02
            };
            let normal = Normal::new(0.0, std).expect("finite std");
            let values: Vec<f32> = (0..var.elem_count()).map(|_| normal.sample(&mut rng) as f32).collect();
            var.set(&Tensor::from_vec(values, dims, dev)?)?;
        }
        Ok(this)
    }

    /// The model over the current values of the Vars.
    pub fn model(&self) -> Result<Pi0> {
        Pi0::new(&self.cfg, VarBuilder::from_varmap(&self.varmap, DType::F32, &self.device))
    }

    pub fn vars(&self) -> Vec<Var> {
        self.named_vars().into_iter().map(|(_, v)| v).collect()
    }

    /// Every variable with its checkpoint name, sorted by name (a fixed order for the
    /// optimiser's state).
    pub fn named_vars(&self) -> Vec<(String, Var)> {
        let data = self.varmap.data().lock().expect("varmap lock");
        let mut named: Vec<(String, Var)> = data.iter().map(|(n, v)| (n.clone(), v.clone())).collect();
        named.sort_by(|a, b| a.0.cmp(&b.0));
        named
    }

    /// Writes `dir/model.safetensors` (canonical names) and `dir/config.json`.
    pub fn save(&self, dir: &std::path::Path, config_json: &serde_json::Value) -> anyhow::Result<()> {
        std::fs::create_dir_all(dir)?;
        self.varmap.save(dir.join("model.safetensors"))?;
        std::fs::write(dir.join("config.json"), serde_json::to_string_pretty(config_json)?)?;
        Ok(())
    }
}

/// Files besides the weights that a checkpoint directory may hold and a derived one keeps.
const CARRIED_FILES: [&str; 3] = ["norm_stats.json", "tokenizer.model", "paligemma_tokenizer.model"];

/// Makes a GeoPredict checkpoint from a pi0 one: `out/config.json` is the pi0 config plus a
/// `geopredict` section (`geo`, the paper's settings by default), `out/model.safetensors`
/// holds the pi0 weights and the new tensors initialised from `seed` (the starting point of
/// GeoPredict fine-tuning, as in the paper). Tokenizer and norm stats are copied. Refuses an
/// existing `out` so that nothing is overwritten.
pub fn init_geopredict(pi0_dir: &std::path::Path, out: &std::path::Path, geo: &GeoConfig, seed: u64) -> anyhow::Result<()> {
    use anyhow::Context;
    anyhow::ensure!(!out.exists(), "{} already exists; choose a new output folder (nothing was written)", out.display());
    let config_path = pi0_dir.join("config.json");
    let text = std::fs::read_to_string(&config_path).with_context(|| format!("reading {}", config_path.display()))?;
    let mut json: serde_json::Value = serde_json::from_str(&text).with_context(|| format!("parsing {}", config_path.display()))?;
    let obj = json.as_object_mut().with_context(|| format!("{} is not a JSON object", config_path.display()))?;
    anyhow::ensure!(!obj.contains_key("geopredict"), "{} is already a GeoPredict checkpoint", pi0_dir.display());
    // Through text: f32 fields print as written (0.04), where to_value would widen them to f64.
    obj.insert("geopredict".into(), serde_json::from_str(&serde_json::to_string(geo)?)?);
    let cfg: Config = serde_json::from_value(json.clone())?;
    cfg.validate()?;
    let dev = Device::Cpu;
    let weights = Weights::load(&safetensors_files(pi0_dir)?, &dev)?;
    let trainable = Trainable::new(&cfg, weights, seed, &dev).context("building GeoPredict on the pi0 weights")?;
    let tmp = out.with_extension("partial");
    let _ = std::fs::remove_dir_all(&tmp);
    trainable.save(&tmp, &json)?;
    for f in CARRIED_FILES {
        let src = pi0_dir.join(f);
        if src.exists() {
            std::fs::copy(&src, tmp.join(f)).with_context(|| format!("copying {}", src.display()))?;
        }
    }
    std::fs::rename(&tmp, out).with_context(|| format!("moving the checkpoint to {}", out.display()))?;
    Ok(())
}
