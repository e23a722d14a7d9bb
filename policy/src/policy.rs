//! [`Pi0Policy`]: the pi0 model behind the harness's [`Policy`] trait.
//!
//! A checkpoint directory is ours (`config.json` in the golden format, `*.safetensors`,
//! `norm_stats.json`, a SentencePiece `tokenizer.model`), lerobot's or openpi's PyTorch
//! conversion: [`crate::io::layout`] recognises it and maps its config and norm stats. One `infer`
//! call runs the whole batch through one prefix pass and one set of denoising steps.

use crate::io::checkpoint::Weights;
use crate::config::Config;
use crate::model::pi0::{Pi0, Pi0Inputs};
use crate::preprocess::{image_to_model, pad_to, NormStats};
use crate::io::tokenizer::{Tokenizer, TOKENIZER_FILES};
use crate::{Policy, PolicyObservation, PolicyOutput, Predictions};
use anyhow::{Context, Result};
use candle_core::{Device, Tensor};
use rand::SeedableRng;
use rand_distr::{Distribution, StandardNormal};
use std::path::Path;

/// Action dims returned to the robot (LIBERO: 6-DoF delta + gripper).
pub const ROBOT_ACTION_DIM: usize = 7;

pub struct Pi0Policy {
    pub model: Pi0,
    pub norm_stats: Option<NormStats>,
    pub tokenizer: Option<Tokenizer>,
    /// The published layout the checkpoint folder was recognised as.
    pub layout: crate::io::layout::Layout,
    /// Leading action dims returned (default [`ROBOT_ACTION_DIM`]).
    pub robot_action_dim: usize,
    /// GeoPredict only: also decode the Gaussians of the current step and render each env
    /// camera's predicted depth (for the Rerun recording; never needed for actions).
    pub predict_depth: bool,
    /// Standard deviation of the initial sampling noise (pi0: 1.0).
    pub noise_scale: f32,
}

/// Initial sampling noise `[horizon * action_dim]`, N(0,1), from its own seeded RNG so that a
/// request's result does not depend on batching or order.
pub fn noise_for_seed(seed: u64, horizon: usize, action_dim: usize) -> Vec<f32> {
    let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
    (0..horizon * action_dim).map(|_| StandardNormal.sample(&mut rng)).collect()
}

impl Pi0Policy {
    /// Loads a checkpoint directory; its tokenizer, if any, from the directory itself.
    pub fn load(dir: &Path) -> Result<Self> {
        Self::load_with_tokenizer(dir, None)
    }

    /// As [`Pi0Policy::load`], with the tokenizer from `tokenizer` when given (openpi keeps
    /// PaliGemma's tokenizer apart from the weights).
    pub fn load_with_tokenizer(dir: &Path, tokenizer: Option<&Path>) -> Result<Self> {
        let dev = Device::Cpu;
        let ckpt = crate::io::layout::open(dir)?;
        let cfg = ckpt.config;
        let weights = Weights::load(&ckpt.weight_files, &dev)?;
        let model = Pi0::new(&cfg, weights.into_var_builder(&dev))
            .with_context(|| format!("loading pi0 weights from {} ({} layout)", dir.display(), ckpt.layout.name()))?;
        let norm_stats = ckpt.norm_stats.map(|(ns, _)| ns);
        let tokenizer = match tokenizer {
            Some(path) => Some(Tokenizer::from_file(path)?),
            None => Tokenizer::find_in(dir)?,
        };
        if let Some(t) = &tokenizer {
            let vocab = cfg.paligemma_lm.vocab_size;
            anyhow::ensure!(
                t.vocab_size() <= vocab,
                "the tokenizer has {} pieces but the checkpoint's vocabulary has {vocab} embeddings: not this model's tokenizer",
                t.vocab_size()
            );
        }
        Ok(Self { model, norm_stats, tokenizer, layout: ckpt.layout, robot_action_dim: ROBOT_ACTION_DIM, predict_depth: false, noise_scale: 1.0 })
    }

    /// Builds the batched model inputs (images, masks, tokens, normalised padded state).
    pub fn inputs(&self, batch: &[PolicyObservation]) -> Result<Pi0Inputs> {
        model_inputs(&self.model.cfg, self.norm_stats.as_ref(), self.tokenizer.as_ref(), batch, self.model.device())
    }

    /// `[B, horizon, action_dim]` noise, one seeded RNG per observation.
    pub fn noise(&self, batch: &[PolicyObservation]) -> Result<Tensor> {
        let cfg = &self.model.cfg;
        let scale = self.noise_scale;
        let data: Vec<f32> =
            batch.iter().flat_map(|o| noise_for_seed(o.noise_seed, cfg.action_horizon, cfg.action_dim)).map(|n| n * scale).collect();
        Ok(Tensor::from_vec(data, (batch.len(), cfg.action_horizon, cfg.action_dim), self.model.device())?)
    }
}

/// GeoPredict's track-encoder input `[K][len][3]` (flattened): the last `len` past keypoint
/// positions, oldest first. Before the episode has `len` of them the oldest known position
/// (at the first call: the current one) is repeated, as for a robot at rest.
fn history_window(obs: &PolicyObservation, k: usize, len: usize) -> Result<Vec<f32>> {
    anyhow::ensure!(obs.keypoints.len() == k, "GeoPredict tracks {k} keypoints; the observation has {}", obs.keypoints.len());
    let past = &obs.keypoint_history[obs.keypoint_history.len().saturating_sub(len)..];
    anyhow::ensure!(past.iter().all(|p| p.len() == k), "keypoint history rows must hold {k} keypoints");
    let oldest = past.first().unwrap_or(&obs.keypoints);
    let mut out = Vec::with_capacity(k * len * 3);
    for kp in 0..k {
        for i in 0..len {
            let row = if i + past.len() >= len { &past[i + past.len() - len] } else { oldest };
            out.extend_from_slice(&row[kp]);
        }
    }
    Ok(out)
}

/// The prompt's token ids and real-token mask, `max_token_len` long.
pub fn prompt_tokens(tokenizer: Option<&Tokenizer>, prompt: &str, len: usize) -> Result<(Vec<u32>, Vec<bool>)> {
    match tokenizer {
        Some(t) => Ok(t.tokenize_prompt(prompt, len)),
        None if prompt.trim().is_empty() => {
            // Gemma BOS alone; no tokenizer is needed to say nothing.
            let mut ids = vec![0; len];
            ids[0] = 2;
            Ok((ids, (0..len).map(|i| i == 0).collect()))
        }
        None => anyhow::bail!(
            "checkpoint has no tokenizer (looked for {TOKENIZER_FILES:?}); cannot tokenize prompt {prompt:?}"
        ),
    }
}

/// The batched model inputs (images, masks, tokens, normalised padded state, keypoint
/// history) of `batch`: what inference feeds the model, and what training feeds it, so the
/// two cannot differ.
pub fn model_inputs(cfg: &Config, norm_stats: Option<&NormStats>, tokenizer: Option<&Tokenizer>, batch: &[PolicyObservation], dev: &Device) -> Result<Pi0Inputs> {
    let (b, size) = (batch.len(), cfg.vision.image_size);
    let mut images = Vec::with_capacity(cfg.image_keys.len());
    let mut image_masks = Vec::with_capacity(cfg.image_keys.len());
    for key in &cfg.image_keys {
        let mut data = Vec::with_capacity(b * size * size * 3);
        let mut mask = Vec::with_capacity(b);
        for obs in batch {
            match obs.images.iter().find(|im| &im.key == key) {
                Some(im) => {
                    anyhow::ensure!(im.height > 0 && im.width > 0, "image {key} is {}x{}: an image needs pixels", im.height, im.width);
                    anyhow::ensure!(im.rgb.len() == im.height * im.width * 3, "image {key}: {} bytes for {}x{}x3", im.rgb.len(), im.height, im.width);
                    data.extend(image_to_model(&im.rgb, im.height, im.width, size));
                    mask.push(true);
                }
                None => {
                    data.extend(std::iter::repeat_n(-1.0f32, size * size * 3));
                    mask.push(false);
                }
            }
        }
        images.push(Tensor::from_vec(data, (b, size, size, 3), dev)?);
        image_masks.push(mask);
    }
    let (mut ids, mut token_mask) = (Vec::new(), Vec::new());
    let mut state = Vec::with_capacity(b * cfg.action_dim);
    for obs in batch {
        let (t, m) = prompt_tokens(tokenizer, &obs.prompt, cfg.max_token_len)?;
        ids.extend(t);
        token_mask.push(m);
        anyhow::ensure!(obs.state.len() <= cfg.action_dim, "the state has {} values; this model reads at most {} (its action_dim)", obs.state.len(), cfg.action_dim);
        let mut s = obs.state.clone();
        if let Some(ns) = norm_stats {
            ns.state.normalize(&mut s);
        }
        state.extend(pad_to(&s, cfg.action_dim));
    }
    let keypoint_history = match &cfg.geopredict {
        Some(geo) => {
            let data: Vec<f32> = batch.iter().map(|o| history_window(o, geo.num_keypoints, geo.history_len)).collect::<Result<Vec<_>>>()?.concat();
            Some(Tensor::from_vec(data, (b, geo.num_keypoints, geo.history_len, 3), dev)?)
        }
        None => None,
    };
    Ok(Pi0Inputs {
        images,
        image_masks,
        tokens: Tensor::from_vec(ids, (b, cfg.max_token_len), dev)?,
        token_mask,
        state: Tensor::from_vec(state, (b, cfg.action_dim), dev)?,
        keypoint_history,
    })
}

impl Policy for Pi0Policy {
    fn name(&self) -> &str {
        if self.model.geo.is_some() { "geopredict" } else { "pi0" }
    }

    /// Each observation is sampled on its own, all of them in parallel: on CPU the per-op
    /// overhead of candle's element-wise ops is single-threaded, so independent samples side by
    /// side use the cores better than one batched pass (measured: 491 vs 546 ms at batch 2),
    /// and a sample's actions cannot depend on what it was batched with.
    fn image_keys(&self) -> Option<&[String]> {
        Some(&self.model.cfg.image_keys)
    }

    fn infer(&mut self, batch: &[PolicyObservation]) -> Result<Vec<PolicyOutput>> {
        use rayon::prelude::*;
        let this = &*self;
        batch.par_iter().map(|obs| this.infer_one(obs)).collect()
    }
}

impl Pi0Policy {
    fn infer_one(&self, obs: &PolicyObservation) -> Result<PolicyOutput> {
        let one = std::slice::from_ref(obs);
        let inputs = self.inputs(one)?;
        let st = self.model.prepare_compact(&inputs)?;
        let predictions = match self.model.predicted_tracks(&st)? {
            Some(t) => {
                let tracks: Vec<Vec<[f32; 3]>> =
                    t.get(0)?.to_vec3::<f32>()?.into_iter().map(|k| k.into_iter().map(|p| [p[0], p[1], p[2]]).collect()).collect();
                let depth = if self.predict_depth { self.predicted_depth(&st, &tracks, &obs.cameras)? } else { Vec::new() };
                Some(Predictions { tracks, depth })
            }
            None => None,
        };
        let actions = self.model.denoise(&st, &self.noise(one)?)?;
        let actions: Vec<Vec<Vec<f32>>> = actions.to_vec3()?;
        let dim = self.robot_action_dim.min(self.model.cfg.action_dim);
        let chunk = actions.into_iter().next().expect("one sample in, one chunk out");
        let actions = chunk
            .into_iter()
            .map(|mut a| {
                if let Some(ns) = &self.norm_stats {
                    ns.actions.unnormalize(&mut a);
                }
                a.truncate(dim);
                a
            })
            .collect();
        Ok(PolicyOutput { actions, predictions })
    }
}

impl Pi0Policy {
    /// GeoPredict's Gaussians of the current step (τ = 0, refined where the predicted
    /// keypoints are) rendered for every env camera.
    fn predicted_depth(&self, st: &crate::model::pi0::PrefixState, tracks: &[Vec<[f32; 3]>], cameras: &[crate::CameraGeometry]) -> Result<Vec<crate::PredictedDepth>> {
        let (Some(geo), Some(layout)) = (&self.model.geo, &st.geo) else { return Ok(Vec::new()) };
        if geo.cfg.depth == crate::config::DepthSource::None {
            return Ok(Vec::new());
        }
        let now: Vec<[f32; 3]> = tracks.iter().map(|k| k[0]).collect();
        let params = geo.gaussians(&st.prefix_out, layout, 0, 0, &now)?.flatten_all()?.to_vec1::<f32>()?;
        let gaussians = crate::geopredict::render_op::unpack(&params);
        Ok(cameras
            .iter()
            .map(|c| {
                let cam = crate::geopredict::rasterizer::Camera {
                    intrinsics: c.intrinsics,
                    world_to_cam: crate::geopredict::render_op::world_to_cam(&c.cam_to_world),
                    height: c.height,
                    width: c.width,
                };
                let r = crate::geopredict::rasterizer::render_depth(&gaussians, &cam);
                crate::PredictedDepth { camera: c.name.clone(), height: c.height, width: c.width, depth_m: r.depth }
            })
            .collect())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::PolicyImage;
    use std::collections::HashMap;
    use std::path::PathBuf;

    fn golden_dir() -> PathBuf {
        PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../shared/golden/pi0_tiny")
    }

    fn golden_tensors() -> HashMap<String, Tensor> {
        candle_core::safetensors::load(golden_dir().join("pi0_tiny.safetensors"), &Device::Cpu).unwrap()
    }

    /// A checkpoint dir with the golden config and the given tensors (plus optional extras).
    fn write_ckpt(name: &str, tensors: &HashMap<String, Tensor>, tokenizer: bool) -> PathBuf {
        let dir = std::env::temp_dir().join(format!("pi0-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        std::fs::copy(golden_dir().join("config.json"), dir.join("config.json")).unwrap();
        candle_core::safetensors::save(tensors, dir.join("model.safetensors")).unwrap();
        if tokenizer {
            std::fs::write(dir.join("tokenizer.model"), crate::io::tokenizer::fixture::tiny_model_bytes()).unwrap();
        }
        dir
    }

    fn obs(seed: u64, prompt: &str) -> PolicyObservation {
        let img = |key: &str, k: u8| PolicyImage {
            key: key.into(),
            height: 224,
            width: 224,
            rgb: (0..224 * 224 * 3).map(|i| ((i as u64 * 7 + seed * 13) % 251) as u8 ^ k).collect(),
        };
        PolicyObservation {
            images: vec![img("base_0_rgb", 0), img("left_wrist_0_rgb", 5)],
            state: (0..8).map(|i| i as f32 * 0.1 - seed as f32 * 0.05).collect(),
            prompt: prompt.into(),
            keypoints: vec![[0.0; 3]; 8],
            keypoint_history: Vec::new(),
            cameras: vec![],
            noise_seed: seed,
        }
    }

    #[test]
    fn lerobot_and_unprefixed_layouts_load_the_same_numbers() {
        let plain = golden_tensors();
        let lerobot: HashMap<String, Tensor> = plain.iter().map(|(k, v)| (format!("model.{k}"), v.clone())).collect();
        let mut tied = lerobot.clone();
        let emb = "model.paligemma_with_expert.paligemma.model.language_model.embed_tokens.weight";
        let table = tied.remove(emb).unwrap();
        tied.insert("model.paligemma_with_expert.paligemma.lm_head.weight".into(), table.to_dtype(candle_core::DType::BF16).unwrap().to_dtype(candle_core::DType::F32).unwrap());
        tied.insert("model.paligemma_with_expert.gemma_expert.lm_head.weight".into(), Tensor::zeros((7, 3), candle_core::DType::BF16, &Device::Cpu).unwrap());
        let batch = [obs(1, ""), obs(2, "")];
        let mut outs = Vec::new();
        for (name, t) in [("plain", &plain), ("lerobot", &lerobot), ("tied", &tied)] {
            let mut p = Pi0Policy::load(&write_ckpt(name, t, false)).unwrap();
            outs.push(p.infer(&batch).unwrap());
        }
        assert_eq!(outs[0], outs[1], "lerobot `model.` layout differs");
        // The tied table went through bf16, so only closeness is expected there.
        let a = &outs[0][0].actions;
        let b = &outs[2][0].actions;
        assert!(a.iter().flatten().zip(b.iter().flatten()).all(|(x, y)| (x - y).abs() < 0.05));
        assert_eq!(a.len(), 50);
        assert!(a.iter().all(|row| row.len() == ROBOT_ACTION_DIM));
    }

    #[test]
    fn missing_or_misshaped_tensor_is_one_error_naming_it() {
        let name = "paligemma_with_expert.gemma_expert.model.layers.2.mlp.up_proj.weight";
        let mut t = golden_tensors();
        t.remove(name);
        let err = format!("{:#}", Pi0Policy::load(&write_ckpt("missing", &t, false)).err().unwrap());
        assert!(err.contains(name) && err.contains("missing") && err.contains("[128, 64]"), "{err}");

        let mut t = golden_tensors();
        t.insert(name.into(), Tensor::zeros((64, 128), candle_core::DType::F32, &Device::Cpu).unwrap());
        let err = format!("{:#}", Pi0Policy::load(&write_ckpt("reshaped", &t, false)).err().unwrap());
        assert!(err.contains(name) && err.contains("[64, 128]") && err.contains("expected [128, 64]"), "{err}");
    }

    #[test]
    fn results_do_not_depend_on_batching_and_prompts_need_a_tokenizer() {
        let dir = write_ckpt("tok", &golden_tensors(), true);
        let mut p = Pi0Policy::load(&dir).unwrap();
        let (a, b) = (obs(3, "pick up the bowl"), obs(4, "pick_up the\nbowl"));
        let both = p.infer(&[a.clone(), b.clone()]).unwrap();
        let alone = p.infer(std::slice::from_ref(&b)).unwrap();
        let diff = both[1].actions.iter().flatten().zip(alone[0].actions.iter().flatten()).map(|(x, y)| (x - y).abs()).fold(0f32, f32::max);
        // Samples are computed one by one, so batching changes nothing at all.
        assert_eq!(diff, 0.0, "batching changed the result by {diff}");
        assert_ne!(both[0], both[1]);
        let (ids, mask) = prompt_tokens(p.tokenizer.as_ref(), "pick up the bowl", p.model.cfg.max_token_len).unwrap();
        assert_eq!(ids[0], 2);
        assert_eq!(mask.iter().filter(|&&m| m).count(), 6);

        let mut no_tok = Pi0Policy::load(&write_ckpt("notok", &golden_tensors(), false)).unwrap();
        let err = no_tok.infer(&[a]).unwrap_err().to_string();
        assert!(err.contains("no tokenizer") && err.contains("pick up the bowl"), "{err}");
    }

    #[test]
    fn noise_is_standard_normal_and_seeded() {
        let n = noise_for_seed(7, 50, 32);
        assert_eq!(n, noise_for_seed(7, 50, 32));
        assert_ne!(n, noise_for_seed(8, 50, 32));
        let mean = n.iter().sum::<f32>() / n.len() as f32;
        let var = n.iter().map(|x| (x - mean).powi(2)).sum::<f32>() / n.len() as f32;
        assert!(mean.abs() < 0.1 && (var - 1.0).abs() < 0.1, "{mean} {var}");
    }

    #[test]
    fn norm_stats_apply_to_state_and_actions() {
        let dir = write_ckpt("ns", &golden_tensors(), false);
        let mut p = Pi0Policy::load(&dir).unwrap();
        let raw = p.infer(&[obs(5, "")]).unwrap();
        std::fs::write(dir.join("norm_stats.json"), r#"{"norm_stats": {"state": {"mean": [0,0,0,0,0,0,0,0], "std": [1,1,1,1,1,1,1,1]},
            "actions": {"mean": [10,0,0,0,0,0,0], "std": [2,1,1,1,1,1,1]}}}"#).unwrap();
        let mut p = Pi0Policy::load(&dir).unwrap();
        let scaled = p.infer(&[obs(5, "")]).unwrap();
        let (r, s) = (raw[0].actions[3][0], scaled[0].actions[3][0]);
        assert!((s - (r * (2.0 + 1e-6) + 10.0)).abs() < 1e-3, "{r} -> {s}");
    }
}
