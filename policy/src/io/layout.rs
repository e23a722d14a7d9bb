//! Which published layout a checkpoint folder is in, read as a new user's download: the
//! folder's files say which, and its config and normalisation stats are mapped to ours.
//!
//! | layout | recognised by | config | norm stats |
//! |---|---|---|---|
//! | `geopredict` (ours, the golden `pi0_tiny` format) | `config.json` with a `paligemma_lm` section | as is | `norm_stats.json` (openpi's format) |
//! | `lerobot` (0.4 on) | `config.json` with `"type": "pi0"` and `paligemma_variant` | variants, `chunk_size`, `tokenizer_max_length`, `num_inference_steps`, `input_features` | `policy_{pre,post}processor_step_*_{normalizer,unnormalizer}_processor.safetensors` (`observation.state.mean` ...) |
//! | `lerobot-0.3` | `config.json` with `"type": "pi0"`, no `paligemma_variant` | `chunk_size`, `tokenizer_max_length`, `num_steps`, `input_features` | buffers inside the weights (`normalize_inputs.buffer_observation_state.mean` ...) |
//! | `openpi-pytorch` (`examples/convert_jax_model_to_pytorch.py`) | `config.json` with `paligemma_variant` and `action_horizon` | variants, `action_horizon`, `action_dim` | `assets/<asset id>/norm_stats.json` (or `norm_stats.json`) |
//!
//! Published configs name Gemma variants but not depths or the SigLIP tower, so the
//! architecture is read from the tensors' shapes (in the safetensors headers, nothing loaded):
//! widths, depths, MLP sizes, vocabulary, patch and image size; Gemma's head layout from its
//! k/q projections (every pi0 Gemma variant has one KV head); SigLIP's head count from
//! big_vision's variant of that width (So400m: 1152 wide, 16 heads). A named variant must
//! agree with the shapes, and a config value must agree with the tensors, or loading stops
//! with one line naming both.

use crate::io::checkpoint::{canonical_name, safetensors_files};
use crate::config::{Config, GemmaConfig, TimePosembConfig, VisionConfig};
use crate::preprocess::{NormStats, Stats};
use anyhow::{bail, ensure, Context, Result};
use serde_json::Value;
use std::collections::{BTreeMap, HashMap};
use std::io::Read;
use std::path::{Path, PathBuf};

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Layout {
    Native,
    Lerobot,
    LerobotLegacy,
    OpenpiPytorch,
}

impl Layout {
    pub fn name(self) -> &'static str {
        match self {
            Layout::Native => "geopredict",
            Layout::Lerobot => "lerobot",
            Layout::LerobotLegacy => "lerobot-0.3",
            Layout::OpenpiPytorch => "openpi-pytorch",
        }
    }
}

/// One tensor as a safetensors header describes it.
#[derive(Debug, Clone, PartialEq)]
pub struct TensorInfo {
    pub dtype: String,
    pub shape: Vec<usize>,
    /// The file it is in, where its bytes start there, and how many there are.
    pub file: PathBuf,
    pub file_offset: u64,
    pub byte_len: usize,
}

/// A checkpoint folder, recognised and mapped: what loading and `policy inspect` need.
#[derive(Debug, Clone)]
pub struct CheckpointDir {
    pub dir: PathBuf,
    pub layout: Layout,
    pub config: Config,
    pub weight_files: Vec<PathBuf>,
    /// Every tensor of the weight files by its name in the file.
    pub tensors: BTreeMap<String, TensorInfo>,
    /// The stats and the file they came from.
    pub norm_stats: Option<(NormStats, PathBuf)>,
    /// Files that make up the checkpoint's identity beside the weights and tokenizer
    /// (config, norm-stats files).
    pub identity_files: Vec<PathBuf>,
}

/// What `config.json` says the folder is, without reading any weights.
pub fn detect(dir: &Path) -> Result<Layout> {
    Ok(read_config_json(dir)?.1)
}

fn read_config_json(dir: &Path) -> Result<(Value, Layout)> {
    ensure!(dir.is_dir(), "checkpoint folder {} does not exist (or is not a folder)", dir.display());
    let path = dir.join("config.json");
    let text = std::fs::read_to_string(&path)
        .with_context(|| format!("{} has no config.json: not a checkpoint folder (ours, lerobot's and openpi's PyTorch checkpoints all have one)", dir.display()))?;
    let json: Value = serde_json::from_str(&text).with_context(|| format!("{} is not valid JSON", path.display()))?;
    let has = |k: &str| json.get(k).is_some();
    let layout = if has("paligemma_lm") {
        Layout::Native
    } else if let Some(kind) = json.get("type").and_then(Value::as_str) {
        ensure!(kind == "pi0", "{} is a lerobot `{kind}` checkpoint; only pi0 (`\"type\": \"pi0\"`) loads here", dir.display());
        if has("paligemma_variant") {
            Layout::Lerobot
        } else {
            Layout::LerobotLegacy
        }
    } else if has("paligemma_variant") && has("action_horizon") {
        Layout::OpenpiPytorch
    } else {
        bail!(
            "{} is none of the known checkpoint layouts: ours has a `paligemma_lm` section, lerobot's `\"type\": \"pi0\"`, openpi's PyTorch conversion `paligemma_variant` and `action_horizon`",
            path.display()
        )
    };
    Ok((json, layout))
}

/// Recognises `dir`, maps its config and finds its norm stats.
pub fn open(dir: &Path) -> Result<CheckpointDir> {
    let (json, layout) = read_config_json(dir)?;
    let weight_files = safetensors_files(dir)?.into_iter().filter(|p| !p.file_name().is_some_and(|n| n.to_string_lossy().starts_with("policy_"))).collect::<Vec<_>>();
    ensure!(!weight_files.is_empty(), "no weights (*.safetensors) in {}", dir.display());
    let mut tensors = BTreeMap::new();
    for f in &weight_files {
        for (name, info) in read_header(f)? {
            ensure!(tensors.insert(name.clone(), info).is_none(), "tensor `{name}` is in two of the weight files of {}", dir.display());
        }
    }
    let config_path = dir.join("config.json");
    let config = match layout {
        Layout::Native => Config::from_file(&config_path)?,
        _ => foreign_config(&json, layout, &tensors).with_context(|| format!("{} ({} layout)", dir.display(), layout.name()))?,
    };
    let mut identity_files = vec![config_path];
    let norm_stats = match layout {
        Layout::Native => json_norm_stats(&dir.join("norm_stats.json"))?,
        Layout::OpenpiPytorch => match json_norm_stats(&dir.join("norm_stats.json"))? {
            Some(ns) => Some(ns),
            None => openpi_assets_norm_stats(dir)?,
        },
        Layout::Lerobot => lerobot_norm_stats(dir, &json)?,
        Layout::LerobotLegacy => lerobot_legacy_norm_stats(&tensors, &json)?,
    };
    if let Some((_, p)) = &norm_stats {
        if !weight_files.contains(p) {
            identity_files.push(p.clone());
        }
    }
    if layout == Layout::Lerobot {
        // The unnormaliser of the actions may sit in the postprocessor's file.
        identity_files.extend(processor_files(dir)?);
        identity_files.sort();
        identity_files.dedup();
    }
    Ok(CheckpointDir { dir: dir.to_path_buf(), layout, config, weight_files, tensors, norm_stats, identity_files })
}

fn dtype_size(dtype: &str) -> Option<usize> {
    Some(match dtype {
        "F64" | "I64" | "U64" => 8,
        "F32" | "I32" | "U32" => 4,
        "F16" | "BF16" | "I16" | "U16" => 2,
        "F8_E4M3" | "F8_E5M2" | "I8" | "U8" | "BOOL" => 1,
        _ => return None,
    })
}

/// The tensors a safetensors file's header describes, checked against the file's length: a
/// truncated download or a file that is not safetensors is one error line naming it.
pub fn read_header(path: &Path) -> Result<BTreeMap<String, TensorInfo>> {
    let bad = |why: String| anyhow::anyhow!("{} is not a valid safetensors file ({why}); download or write it again", path.display());
    let mut f = std::fs::File::open(path).with_context(|| format!("cannot read {}", path.display()))?;
    let file_len = f.metadata()?.len();
    let mut len = [0u8; 8];
    f.read_exact(&mut len).map_err(|_| bad(format!("{file_len} bytes, shorter than a header")))?;
    let n = u64::from_le_bytes(len);
    if n > 100 << 20 || 8 + n > file_len {
        return Err(bad(format!("header of {n} bytes in a file of {file_len}")));
    }
    let mut header = vec![0u8; n as usize];
    f.read_exact(&mut header).map_err(|e| bad(e.to_string()))?;
    let json: serde_json::Map<String, Value> = serde_json::from_slice(&header).map_err(|e| bad(format!("header is not JSON: {e}")))?;
    let mut out = BTreeMap::new();
    let mut data_end = 0u64;
    for (name, v) in json {
        if name == "__metadata__" {
            continue;
        }
        let dtype = v.get("dtype").and_then(Value::as_str).ok_or_else(|| bad(format!("`{name}` has no dtype")))?.to_string();
        let shape: Vec<usize> = v
            .get("shape")
            .and_then(Value::as_array)
            .and_then(|a| a.iter().map(|d| d.as_u64().map(|d| d as usize)).collect())
            .ok_or_else(|| bad(format!("`{name}` has no shape")))?;
        let offsets: Vec<u64> = v
            .get("data_offsets")
            .and_then(Value::as_array)
            .and_then(|a| a.iter().map(Value::as_u64).collect())
            .filter(|o: &Vec<u64>| o.len() == 2 && o[0] <= o[1])
            .ok_or_else(|| bad(format!("`{name}` has no data_offsets")))?;
        let size = dtype_size(&dtype).ok_or_else(|| bad(format!("`{name}` has unknown dtype {dtype}")))?;
        let want = shape.iter().product::<usize>() as u64 * size as u64;
        if offsets[1] - offsets[0] != want {
            return Err(bad(format!("`{name}` {dtype} {shape:?} needs {want} bytes, its offsets span {}", offsets[1] - offsets[0])));
        }
        data_end = data_end.max(offsets[1]);
        out.insert(name, TensorInfo { dtype, shape, file: path.to_path_buf(), file_offset: 8 + n + offsets[0], byte_len: want as usize });
    }
    if 8 + n + data_end > file_len {
        bail!("{} is truncated: its header describes {} bytes of tensors, the file holds {}; download or write it again", path.display(), data_end, file_len - 8 - n);
    }
    Ok(out)
}

/// Dims of a Gemma variant as openpi's `gemma.get_config` defines them (`_lora` variants
/// have the same dims): width, depth, mlp_dim, heads, kv heads, head_dim.
fn gemma_variant(name: &str) -> Option<[usize; 6]> {
    Some(match name.strip_suffix("_lora").unwrap_or(name) {
        "gemma_2b" => [2048, 18, 16_384, 8, 1, 256],
        "gemma_300m" => [1024, 18, 4096, 8, 1, 256],
        "dummy" => [64, 4, 128, 8, 1, 16],
        _ => return None,
    })
}

/// Heads of big_vision's ViT variant of this width (Ti, S, M, B, L, So400m, H, g, G, e).
fn siglip_heads(width: usize) -> Option<usize> {
    Some(match width {
        192 => 3,
        384 => 6,
        512 => 8,
        768 => 12,
        1024 | 1152 | 1280 | 1408 | 1664 | 1792 => 16,
        _ => return None,
    })
}

const VISION: &str = "paligemma_with_expert.paligemma.model.vision_tower.vision_model.";
const LM: &str = "paligemma_with_expert.paligemma.model.language_model.";
const EXPERT: &str = "paligemma_with_expert.gemma_expert.model.";

/// Shapes by canonical name.
struct Shapes(HashMap<String, Vec<usize>>);

impl Shapes {
    fn get(&self, name: &str) -> Result<&[usize]> {
        self.0.get(name).map(Vec::as_slice).with_context(|| format!("the weights have no tensor `{name}` (canonical name): an incomplete file or another model"))
    }

    fn dims<const N: usize>(&self, name: &str) -> Result<[usize; N]> {
        let s = self.get(name)?;
        s.try_into().map_err(|_| anyhow::anyhow!("tensor `{name}` has shape {s:?}, expected {N} dims"))
    }

    /// Layers `prefix layers.0.` .. `layers.N-1.`, with no gap.
    fn depth(&self, prefix: &str) -> Result<usize> {
        let mut seen = std::collections::BTreeSet::new();
        for name in self.0.keys() {
            if let Some(rest) = name.strip_prefix(prefix).and_then(|r| r.strip_prefix("layers.")) {
                if let Some(i) = rest.split('.').next().and_then(|i| i.parse::<usize>().ok()) {
                    seen.insert(i);
                }
            }
        }
        let n = seen.len();
        ensure!(n > 0, "the weights have no `{prefix}layers.*` tensors");
        ensure!(seen.iter().copied().eq(0..n), "`{prefix}layers.*` skips a layer index (found {:?})", seen);
        Ok(n)
    }

    fn gemma(&self, prefix: &str, vocab: usize) -> Result<GemmaConfig> {
        let depth = self.depth(prefix)?;
        let l = format!("{prefix}layers.0.");
        let [q, width] = self.dims(&format!("{l}self_attn.q_proj.weight"))?;
        let [k, _] = self.dims(&format!("{l}self_attn.k_proj.weight"))?;
        let [mlp, _] = self.dims(&format!("{l}mlp.gate_proj.weight"))?;
        // One KV head (all of pi0's Gemma variants): k_proj's rows are one head.
        ensure!(k > 0 && q % k == 0, "`{l}self_attn.q_proj.weight` has {q} rows, not a multiple of k_proj's {k}");
        Ok(GemmaConfig { width, depth, mlp_dim: mlp, num_heads: q / k, num_kv_heads: 1, head_dim: k, vocab_size: vocab, rms_norm_eps: 1e-6, rope_max_wavelength: 10_000.0 })
    }
}

fn check_variant(json: &Value, key: &str, got: &GemmaConfig, tensor: &str) -> Result<()> {
    let Some(name) = json.get(key).and_then(Value::as_str) else {
        return Ok(());
    };
    let want = gemma_variant(name).with_context(|| format!("config.json names {key} `{name}`, which is none of gemma_2b, gemma_300m, dummy (or their _lora forms)"))?;
    let have = [got.width, got.depth, got.mlp_dim, got.num_heads, got.num_kv_heads, got.head_dim];
    ensure!(
        want == have,
        "config.json names {key} `{name}` (width {}, depth {}, mlp {}, {} heads of {}) but the weights are width {}, depth {}, mlp {}, {} heads of {} (from `{tensor}`)",
        want[0],
        want[1],
        want[2],
        want[3],
        want[5],
        have[0],
        have[1],
        have[2],
        have[3],
        have[5]
    );
    Ok(())
}

fn usize_of(json: &Value, key: &str) -> Result<Option<usize>> {
    match json.get(key) {
        None | Some(Value::Null) => Ok(None),
        Some(v) => v.as_u64().map(|v| Some(v as usize)).with_context(|| format!("config.json's `{key}` is {v}, not a whole number")),
    }
}

/// Our [`Config`] for a lerobot or openpi-PyTorch folder: dims from the tensors, the rest from
/// its config.json.
fn foreign_config(json: &Value, layout: Layout, tensors: &BTreeMap<String, TensorInfo>) -> Result<Config> {
    let shapes = Shapes(tensors.iter().filter_map(|(n, t)| canonical_name(n).map(|c| (c, t.shape.clone()))).collect());
    let embed = ["paligemma_with_expert.paligemma.model.language_model.embed_tokens.weight", "paligemma_with_expert.paligemma.lm_head.weight"]
        .into_iter()
        .find(|n| shapes.0.contains_key(*n))
        .context("the weights have neither the LM's embed_tokens nor lm_head")?;
    let [vocab, _] = shapes.dims(embed)?;
    let paligemma_lm = shapes.gemma(LM, vocab)?;
    let action_expert = shapes.gemma(EXPERT, 0)?;
    check_variant(json, "paligemma_variant", &paligemma_lm, &format!("{LM}layers.0.self_attn.q_proj.weight"))?;
    check_variant(json, "action_expert_variant", &action_expert, &format!("{EXPERT}layers.0.self_attn.q_proj.weight"))?;

    let patch_name = format!("{VISION}embeddings.patch_embedding.weight");
    let [width, channels, patch, patch_w] = shapes.dims(&patch_name)?;
    ensure!(channels == 3 && patch == patch_w, "`{patch_name}` has shape {:?}, expected [width, 3, p, p]", [width, channels, patch, patch_w]);
    let [positions, _] = shapes.dims(&format!("{VISION}embeddings.position_embedding.weight"))?;
    let side = (positions as f64).sqrt().round() as usize;
    ensure!(side * side == positions, "the SigLIP position embedding has {positions} rows, not a square grid of patches");
    let [mlp_dim, _] = shapes.dims(&format!("{VISION}encoder.layers.0.mlp.fc1.weight"))?;
    let num_heads = siglip_heads(width)
        .with_context(|| format!("a {width}-wide SigLIP tower is no big_vision variant, so its head count is unknown (published pi0 uses So400m: 1152 wide, 16 heads)"))?;
    let vision = VisionConfig { width, depth: shapes.depth(&format!("{VISION}encoder."))?, num_heads, mlp_dim, patch_size: patch, image_size: side * patch, layer_norm_eps: 1e-6 };

    let [_, action_dim] = shapes.dims("action_in_proj.weight")?;
    let [_, state_dim] = shapes.dims("state_proj.weight")?;
    ensure!(state_dim == action_dim, "state_proj takes {state_dim} dims but action_in_proj {action_dim}: pi0 pads both to one width");
    let lerobot = matches!(layout, Layout::Lerobot | Layout::LerobotLegacy);
    let declared_dim = usize_of(json, if lerobot { "max_action_dim" } else { "action_dim" })?;
    if let Some(d) = declared_dim {
        ensure!(d == action_dim, "config.json says action dim {d} but `action_in_proj.weight` takes {action_dim}");
    }
    if let Some(w) = usize_of(json, "proj_width")? {
        ensure!(w == action_expert.width, "config.json says proj_width {w} but the action expert is {} wide", action_expert.width);
    }
    let action_horizon = usize_of(json, if lerobot { "chunk_size" } else { "action_horizon" })?.unwrap_or(50);
    let max_token_len = usize_of(json, "tokenizer_max_length")?.unwrap_or(48);
    let steps_key = if layout == Layout::LerobotLegacy { "num_steps" } else { "num_inference_steps" };
    let num_denoising_steps = usize_of(json, steps_key)?.unwrap_or(10);
    let period = |k: &str, d: f64| json.get(k).and_then(Value::as_f64).unwrap_or(d);
    let time_posemb = TimePosembConfig { min_period: period("min_period", 0.004), max_period: period("max_period", 4.0), ..TimePosembConfig::default() };
    // lerobot feeds its cameras in `input_features` order; base checkpoints list none.
    let mut image_keys: Vec<String> = json
        .get("input_features")
        .and_then(Value::as_object)
        .map(|f| f.keys().filter_map(|k| k.strip_prefix("observation.images.").map(str::to_string)).collect())
        .unwrap_or_default();
    if image_keys.is_empty() {
        image_keys = ["base_0_rgb", "left_wrist_0_rgb", "right_wrist_0_rgb"].map(String::from).to_vec();
    }
    let cfg = Config { vision, paligemma_lm, action_expert, action_dim, action_horizon, max_token_len, num_denoising_steps, time_posemb, image_keys, geopredict: None };
    cfg.validate()?;
    Ok(cfg)
}

fn json_norm_stats(path: &Path) -> Result<Option<(NormStats, PathBuf)>> {
    if !path.exists() {
        return Ok(None);
    }
    Ok(Some((NormStats::from_file(path)?, path.to_path_buf())))
}

/// openpi keeps the stats per asset id (`assets/physical-intelligence/libero/norm_stats.json`).
fn openpi_assets_norm_stats(dir: &Path) -> Result<Option<(NormStats, PathBuf)>> {
    let mut found = Vec::new();
    let mut stack = vec![dir.join("assets")];
    while let Some(d) = stack.pop() {
        let Ok(entries) = std::fs::read_dir(&d) else {
            continue;
        };
        for e in entries.flatten() {
            let p = e.path();
            if p.is_dir() {
                stack.push(p);
            } else if p.file_name().is_some_and(|n| n == "norm_stats.json") {
                found.push(p);
            }
        }
    }
    found.sort();
    match found.as_slice() {
        [] => Ok(None),
        [one] => json_norm_stats(one),
        many => bail!(
            "{} holds norm stats of {} asset ids ({}); keep the one of the robot you evaluate (openpi picks it by asset_id)",
            dir.join("assets").display(),
            many.len(),
            many.iter().map(|p| p.parent().unwrap_or(p).strip_prefix(dir.join("assets")).unwrap_or(p).display().to_string()).collect::<Vec<_>>().join(", ")
        ),
    }
}

fn processor_files(dir: &Path) -> Result<Vec<PathBuf>> {
    let mut files: Vec<PathBuf> = std::fs::read_dir(dir)?
        .flatten()
        .map(|e| e.path())
        .filter(|p| {
            p.file_name().is_some_and(|n| {
                let n = n.to_string_lossy();
                n.starts_with("policy_preprocessor") || n.starts_with("policy_postprocessor")
            })
        })
        .collect();
    files.sort();
    Ok(files)
}

/// lerobot's normalisation of STATE and ACTION must be mean/std (pi0's; pi0.5 uses quantiles).
fn lerobot_mapping_is_mean_std(json: &Value) -> Result<()> {
    if let Some(map) = json.get("normalization_mapping").and_then(Value::as_object) {
        for key in ["STATE", "ACTION"] {
            if let Some(mode) = map.get(key).and_then(Value::as_str) {
                ensure!(mode == "MEAN_STD", "config.json normalises {key} by {mode}; only MEAN_STD (pi0's) is supported");
            }
        }
    }
    Ok(())
}

/// Reads `{prefix}mean` / `{prefix}std` vectors from a safetensors file; None if absent or
/// never filled (lerobot initialises its buffers to inf).
fn stats_from_safetensors(path: &Path, mean: &str, std: &str, eps: f32) -> Result<Option<Stats>> {
    let header = read_header(path)?;
    let mut file = std::fs::File::open(path).with_context(|| format!("cannot read {}", path.display()))?;
    let mut buf = Vec::new();
    let mut get = |name: &str| -> Result<Option<Vec<f32>>> {
        let Some(info) = header.get(name) else { return Ok(None) };
        Ok(Some(crate::io::checkpoint::read_f32(&mut file, name, info, &mut buf, &candle_core::Device::Cpu)?.flatten_all()?.to_vec1()?))
    };
    let (Some(m), Some(s)) = (get(mean)?, get(std)?) else {
        return Ok(None);
    };
    if m.iter().chain(&s).any(|v| !v.is_finite()) {
        return Ok(None);
    }
    ensure!(m.len() == s.len(), "{}: `{mean}` has {} values, `{std}` {}", path.display(), m.len(), s.len());
    Ok(Some(Stats { mean: m, std: s, q01: None, q99: None, eps }))
}

/// lerobot's eps in `(x - mean) / (std + eps)`.
const LEROBOT_EPS: f32 = 1e-8;

fn lerobot_norm_stats(dir: &Path, json: &Value) -> Result<Option<(NormStats, PathBuf)>> {
    lerobot_mapping_is_mean_std(json)?;
    let files: Vec<PathBuf> = processor_files(dir)?.into_iter().filter(|p| p.extension().is_some_and(|x| x == "safetensors")).collect();
    let (mut state, mut actions, mut source) = (None, None, None);
    for f in &files {
        let post = f.file_name().is_some_and(|n| n.to_string_lossy().starts_with("policy_postprocessor"));
        if state.is_none() && !post {
            state = stats_from_safetensors(f, "observation.state.mean", "observation.state.std", LEROBOT_EPS)?;
            source.get_or_insert(f.clone());
        }
        // The postprocessor's unnormaliser is what turns the model's actions back.
        if post || actions.is_none() {
            if let Some(a) = stats_from_safetensors(f, "action.mean", "action.std", LEROBOT_EPS)? {
                actions = Some(a);
            }
        }
    }
    match (state, actions) {
        (Some(state), Some(actions)) => Ok(Some((NormStats { state, actions }, source.expect("set with the state")))),
        _ => Ok(None),
    }
}

fn lerobot_legacy_norm_stats(tensors: &BTreeMap<String, TensorInfo>, json: &Value) -> Result<Option<(NormStats, PathBuf)>> {
    lerobot_mapping_is_mean_std(json)?;
    let (sm, am) = ("normalize_inputs.buffer_observation_state.mean", "unnormalize_outputs.buffer_action.mean");
    let (Some(sf), Some(af)) = (tensors.get(sm).map(|t| &t.file), tensors.get(am).map(|t| &t.file)) else {
        return Ok(None);
    };
    let state = stats_from_safetensors(sf, sm, "normalize_inputs.buffer_observation_state.std", LEROBOT_EPS)?;
    let actions = stats_from_safetensors(af, am, "unnormalize_outputs.buffer_action.std", LEROBOT_EPS)?;
    Ok(match (state, actions) {
        (Some(state), Some(actions)) => Some((NormStats { state, actions }, sf.clone())),
        _ => None,
    })
}

/// Every tensor pi0 reads for `cfg` (canonical names, `[out, in]` shapes), GeoPredict's
/// `geopredict.*` tensors aside. A test checks it against what [`crate::model::pi0::Pi0::new`] asks
/// for, so `policy inspect` can say what a checkpoint lacks without building the model.
pub fn expected_tensors(cfg: &Config) -> Vec<(String, Vec<usize>)> {
    let mut out: Vec<(String, Vec<usize>)> = Vec::new();
    let mut put = |name: String, shape: &[usize]| out.push((name, shape.to_vec()));
    let v = &cfg.vision;
    let n = (v.image_size / v.patch_size).pow(2);
    put(format!("{VISION}embeddings.patch_embedding.weight"), &[v.width, 3, v.patch_size, v.patch_size]);
    put(format!("{VISION}embeddings.patch_embedding.bias"), &[v.width]);
    put(format!("{VISION}embeddings.position_embedding.weight"), &[n, v.width]);
    for l in 0..v.depth {
        let p = format!("{VISION}encoder.layers.{l}.");
        for norm in ["layer_norm1", "layer_norm2"] {
            put(format!("{p}{norm}.weight"), &[v.width]);
            put(format!("{p}{norm}.bias"), &[v.width]);
        }
        for proj in ["q_proj", "k_proj", "v_proj", "out_proj"] {
            put(format!("{p}self_attn.{proj}.weight"), &[v.width, v.width]);
            put(format!("{p}self_attn.{proj}.bias"), &[v.width]);
        }
        put(format!("{p}mlp.fc1.weight"), &[v.mlp_dim, v.width]);
        put(format!("{p}mlp.fc1.bias"), &[v.mlp_dim]);
        put(format!("{p}mlp.fc2.weight"), &[v.width, v.mlp_dim]);
        put(format!("{p}mlp.fc2.bias"), &[v.width]);
    }
    put(format!("{VISION}post_layernorm.weight"), &[v.width]);
    put(format!("{VISION}post_layernorm.bias"), &[v.width]);
    let lm = &cfg.paligemma_lm;
    put("paligemma_with_expert.paligemma.model.multi_modal_projector.linear.weight".into(), &[lm.width, v.width]);
    put("paligemma_with_expert.paligemma.model.multi_modal_projector.linear.bias".into(), &[lm.width]);
    put(format!("{LM}embed_tokens.weight"), &[lm.vocab_size, lm.width]);
    for (prefix, g) in [(LM, lm), (EXPERT, &cfg.action_expert)] {
        let (q, kv) = (g.num_heads * g.head_dim, g.num_kv_heads * g.head_dim);
        for l in 0..g.depth {
            let p = format!("{prefix}layers.{l}.");
            put(format!("{p}input_layernorm.weight"), &[g.width]);
            put(format!("{p}post_attention_layernorm.weight"), &[g.width]);
            put(format!("{p}self_attn.q_proj.weight"), &[q, g.width]);
            put(format!("{p}self_attn.k_proj.weight"), &[kv, g.width]);
            put(format!("{p}self_attn.v_proj.weight"), &[kv, g.width]);
            put(format!("{p}self_attn.o_proj.weight"), &[g.width, q]);
            put(format!("{p}mlp.gate_proj.weight"), &[g.mlp_dim, g.width]);
            put(format!("{p}mlp.up_proj.weight"), &[g.mlp_dim, g.width]);
            put(format!("{p}mlp.down_proj.weight"), &[g.width, g.mlp_dim]);
        }
        put(format!("{prefix}norm.weight"), &[g.width]);
    }
    let (w, a) = (cfg.action_expert.width, cfg.action_dim);
    for (name, shape) in [("state_proj", [w, a]), ("action_in_proj", [w, a]), ("action_out_proj", [a, w]), ("action_time_mlp_in", [w, 2 * w]), ("action_time_mlp_out", [w, w])] {
        put(format!("{name}.weight"), &shape);
        put(format!("{name}.bias"), &shape[..1]);
    }
    out
}

/// `policy inspect DIR`: what the folder is and what loading it would use, without loading
/// the weights. Lines to print, and whether its tensors are complete (none missing,
/// misshaped or left over; a missing tokenizer or norm stats is a warning).
pub fn inspect(dir: &Path) -> Result<(Vec<String>, bool)> {
    let ckpt = open(dir)?;
    let cfg = &ckpt.config;
    let mut lines = vec![format!("checkpoint: {}", dir.display()), format!("layout: {}", ckpt.layout.name())];
    let (v, lm, ex) = (&cfg.vision, &cfg.paligemma_lm, &cfg.action_expert);
    lines.push(format!("vision: SigLIP {} wide, {} layers, {} heads, mlp {}, patch {}, {} px", v.width, v.depth, v.num_heads, v.mlp_dim, v.patch_size, v.image_size));
    for (what, g) in [("PaliGemma LM", lm), ("action expert", ex)] {
        lines.push(format!("{what}: Gemma {} wide, {} layers, {} heads of {} ({} KV), mlp {}", g.width, g.depth, g.num_heads, g.head_dim, g.num_kv_heads, g.mlp_dim));
    }
    lines.push(format!(
        "vocabulary {}, action dim {}, horizon {}, prompt tokens {}, denoising steps {}, cameras {}",
        lm.vocab_size,
        cfg.action_dim,
        cfg.action_horizon,
        cfg.max_token_len,
        cfg.num_denoising_steps,
        cfg.image_keys.join(", ")
    ));
    let tp = &cfg.time_posemb;
    let rounding = serde_json::to_value(tp.periods).ok().and_then(|v| v.as_str().map(str::to_owned)).unwrap_or_default();
    lines.push(format!("time embedding: periods {} to {}, rounded as {rounding}", tp.min_period, tp.max_period));
    if let Some(g) = &cfg.geopredict {
        lines.push(format!("geopredict: {} keypoints, history {}, {} spatial tokens", g.num_keypoints, g.history_len, g.num_spatial_tokens()));
    }
    let params: usize = ckpt.tensors.values().map(|t| t.shape.iter().product::<usize>()).sum();
    let mut dtypes: BTreeMap<&str, usize> = BTreeMap::new();
    for t in ckpt.tensors.values() {
        *dtypes.entry(t.dtype.as_str()).or_default() += 1;
    }
    let files: Vec<String> = ckpt.weight_files.iter().map(|p| p.file_name().unwrap_or_default().to_string_lossy().into_owned()).collect();
    lines.push(format!(
        "weights: {} tensors, {:.2} M values in {} ({})",
        ckpt.tensors.len(),
        params as f64 / 1e6,
        files.join(", "),
        dtypes.iter().map(|(d, n)| format!("{n} {d}")).collect::<Vec<_>>().join(", ")
    ));

    // Canonical name -> (file name, shape), as loading maps them.
    let mut have: HashMap<String, (String, Vec<usize>)> = HashMap::new();
    let mut ignored = Vec::new();
    for (name, t) in &ckpt.tensors {
        match canonical_name(name) {
            Some(c) => {
                have.insert(c, (name.clone(), t.shape.clone()));
            }
            None => ignored.push(name.clone()),
        }
    }
    let embed = format!("{LM}embed_tokens.weight");
    if !have.contains_key(&embed) {
        if let Some(head) = have.remove("paligemma_with_expert.paligemma.lm_head.weight") {
            have.insert(embed.clone(), head);
        }
    } else if let Some((n, _)) = have.remove("paligemma_with_expert.paligemma.lm_head.weight") {
        ignored.push(n);
    }
    let mut problems = Vec::new();
    for (name, shape) in expected_tensors(cfg) {
        match have.remove(&name) {
            None => problems.push(format!("missing tensor `{name}` {shape:?}")),
            Some((file_name, got)) if got != shape => problems.push(format!("tensor `{file_name}` has shape {got:?}, this config needs {shape:?}")),
            Some(_) => {}
        }
    }
    let mut unused: Vec<String> = have.into_iter().filter(|(c, _)| !(cfg.geopredict.is_some() && c.starts_with("geopredict."))).map(|(_, (n, _))| n).collect();
    unused.sort();
    ignored.sort();
    if !ignored.is_empty() {
        lines.push(format!("not model weights (skipped): {}", ignored.join(", ")));
    }
    for n in &unused {
        problems.push(format!("tensor `{n}` is not read by this config (another model's?)"));
    }
    match &ckpt.norm_stats {
        Some((ns, path)) => lines.push(format!(
            "norm stats: {} (state {} dims, actions {} dims, eps {:e})",
            path.strip_prefix(dir).unwrap_or(path).display(),
            ns.state.mean.len(),
            ns.actions.mean.len(),
            ns.state.eps
        )),
        None => lines.push("warning: no norm stats: evaluation refuses it unless --no-normalize (test weights)".to_string()),
    }
    match crate::io::tokenizer::Tokenizer::find_in(dir)? {
        Some(t) => lines.push(format!("tokenizer: {} pieces", t.vocab_size())),
        None => lines.push("warning: no tokenizer.model: pass --tokenizer FILE (PaliGemma's SentencePiece model) when evaluating".to_string()),
    }
    let complete = problems.is_empty();
    if complete {
        lines.push("tensors: every tensor this config reads is present with its shape".to_string());
    }
    lines.extend(problems.into_iter().map(|p| format!("problem: {p}")));
    Ok((lines, complete))
}
