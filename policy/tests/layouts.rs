//! Published checkpoint layouts: the golden pi0_tiny weights written as lerobot (0.4 on and
//! 0.3), and openpi's PyTorch conversion would write them, load and act exactly as the same
//! weights in our own layout; bad folders fail with one line naming the tensor or file.

use candle_core::{DType, Device, Tensor};
use candle_nn::var_builder::SimpleBackend;
use candle_nn::VarBuilder;
use geopredict_policy::config::Config;
use geopredict_policy::io::layout::{self, Layout};
use geopredict_policy::io::tokenizer::vocabulary_model;
use geopredict_policy::{Pi0Policy, Policy, PolicyImage, PolicyObservation};
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::Mutex;

fn golden_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../shared/golden/pi0_tiny")
}

fn tmp_dir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("gpe-layouts-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

const PROMPT: &str = "pick up the bowl";
const STATE_MEAN: [f32; 8] = [0.1, -0.2, 0.3, 0.0, 0.5, -0.1, 0.2, 0.04];
const STATE_STD: [f32; 8] = [0.5, 0.4, 0.3, 1.0, 0.2, 0.6, 0.7, 0.01];
const ACTION_MEAN: [f32; 7] = [0.0, 0.1, -0.1, 0.02, 0.0, 0.03, 0.5];
const ACTION_STD: [f32; 7] = [0.3, 0.2, 0.4, 0.05, 0.06, 0.07, 0.9];

/// The golden weights by canonical name.
fn golden_tensors() -> HashMap<String, Tensor> {
    candle_core::safetensors::load(golden_dir().join("pi0_tiny.safetensors"), &Device::Cpu).unwrap()
}

fn vec_t(v: &[f32]) -> Tensor {
    Tensor::new(v, &Device::Cpu).unwrap()
}

fn write_common(dir: &Path) {
    std::fs::write(dir.join("tokenizer.model"), vocabulary_model(&[PROMPT.to_string()])).unwrap();
}

const EMBED: &str = "paligemma_with_expert.paligemma.model.language_model.embed_tokens.weight";
const LM_HEAD: &str = "paligemma_with_expert.paligemma.lm_head.weight";

/// Ours: the golden folder's config and weights, norm_stats.json in openpi's format.
fn write_native(dir: &Path) {
    std::fs::copy(golden_dir().join("config.json"), dir.join("config.json")).unwrap();
    std::fs::copy(golden_dir().join("pi0_tiny.safetensors"), dir.join("model.safetensors")).unwrap();
    let ns = serde_json::json!({"norm_stats": {"state": {"mean": STATE_MEAN, "std": STATE_STD}, "actions": {"mean": ACTION_MEAN, "std": ACTION_STD}}});
    std::fs::write(dir.join("norm_stats.json"), ns.to_string()).unwrap();
    write_common(dir);
}

/// openpi's `convert_jax_model_to_pytorch.py`: canonical names, the tied embedding saved as
/// lm_head, a 5-key config.json, stats under assets/<asset id>/.
fn write_openpi(dir: &Path) {
    let mut t = golden_tensors();
    let embed = t.remove(EMBED).unwrap();
    t.insert(LM_HEAD.into(), embed);
    candle_core::safetensors::save(&t, dir.join("model.safetensors")).unwrap();
    let cfg = serde_json::json!({"action_dim": 32, "action_horizon": 50, "paligemma_variant": "dummy", "action_expert_variant": "dummy", "precision": "float32"});
    std::fs::write(dir.join("config.json"), cfg.to_string()).unwrap();
    let assets = dir.join("assets/physical-intelligence/libero");
    std::fs::create_dir_all(&assets).unwrap();
    let ns = serde_json::json!({"norm_stats": {"state": {"mean": STATE_MEAN, "std": STATE_STD, "q01": STATE_MEAN, "q99": STATE_STD}, "actions": {"mean": ACTION_MEAN, "std": ACTION_STD}}});
    std::fs::write(assets.join("norm_stats.json"), ns.to_string()).unwrap();
    write_common(dir);
}

fn lerobot_config(variant: bool) -> serde_json::Value {
    let image = serde_json::json!({"type": "VISUAL", "shape": [3, 224, 224]});
    let mut cfg = serde_json::json!({
        "type": "pi0", "n_obs_steps": 1,
        "normalization_mapping": {"VISUAL": "IDENTITY", "STATE": "MEAN_STD", "ACTION": "MEAN_STD"},
        "input_features": {
            "observation.images.base_0_rgb": image, "observation.images.left_wrist_0_rgb": image,
            "observation.images.right_wrist_0_rgb": image, "observation.state": {"type": "STATE", "shape": [8]}
        },
        "output_features": {"action": {"type": "ACTION", "shape": [7]}},
        "chunk_size": 50, "n_action_steps": 50, "max_state_dim": 32, "max_action_dim": 32, "tokenizer_max_length": 48
    });
    let m = cfg.as_object_mut().unwrap();
    if variant {
        m.insert("paligemma_variant".into(), "dummy".into());
        m.insert("action_expert_variant".into(), "dummy".into());
        m.insert("num_inference_steps".into(), 10.into());
        m.insert("min_period".into(), 0.004.into());
        m.insert("max_period".into(), 4.0.into());
    } else {
        m.insert("proj_width".into(), 64.into());
        m.insert("num_steps".into(), 10.into());
        m.insert("resize_imgs_with_padding".into(), serde_json::json!([224, 224]));
    }
    cfg
}

/// lerobot 0.4 on (`save_pretrained`): `model.` + openpi's names, lm_head only, the expert's
/// unused lm_head, stats in the processors' safetensors files.
fn write_lerobot(dir: &Path) {
    let mut t: HashMap<String, Tensor> = golden_tensors().into_iter().map(|(n, v)| (format!("model.{n}"), v)).collect();
    let embed = t.remove(&format!("model.{EMBED}")).unwrap();
    t.insert(format!("model.{LM_HEAD}"), embed);
    t.insert("model.paligemma_with_expert.gemma_expert.lm_head.weight".into(), Tensor::zeros((1024, 64), DType::F32, &Device::Cpu).unwrap());
    candle_core::safetensors::save(&t, dir.join("model.safetensors")).unwrap();
    std::fs::write(dir.join("config.json"), lerobot_config(true).to_string()).unwrap();
    let pre = HashMap::from([
        ("observation.state.mean".to_string(), vec_t(&STATE_MEAN)),
        ("observation.state.std".to_string(), vec_t(&STATE_STD)),
        ("action.mean".to_string(), vec_t(&ACTION_MEAN)),
        ("action.std".to_string(), vec_t(&ACTION_STD)),
    ]);
    candle_core::safetensors::save(&pre, dir.join("policy_preprocessor_step_5_normalizer_processor.safetensors")).unwrap();
    let post = HashMap::from([("action.mean".to_string(), vec_t(&ACTION_MEAN)), ("action.std".to_string(), vec_t(&ACTION_STD))]);
    candle_core::safetensors::save(&post, dir.join("policy_postprocessor_step_0_unnormalizer_processor.safetensors")).unwrap();
    std::fs::write(dir.join("policy_preprocessor.json"), r#"{"name": "policy_preprocessor", "steps": []}"#).unwrap();
    std::fs::write(dir.join("policy_postprocessor.json"), r#"{"name": "policy_postprocessor", "steps": []}"#).unwrap();
    write_common(dir);
}

/// lerobot 0.3 (transformers 4.48 names, normalisation buffers among the weights).
fn write_lerobot_legacy(dir: &Path) {
    let mut t = HashMap::new();
    for (n, v) in golden_tensors() {
        let n = n
            .replace("paligemma.model.language_model.", "paligemma.language_model.model.")
            .replace("paligemma.model.vision_tower.", "paligemma.vision_tower.")
            .replace("paligemma.model.multi_modal_projector.", "paligemma.multi_modal_projector.");
        t.insert(format!("model.{n}"), v);
    }
    let tied = t["model.paligemma_with_expert.paligemma.language_model.model.embed_tokens.weight"].clone();
    t.insert("model.paligemma_with_expert.paligemma.language_model.lm_head.weight".into(), tied);
    for (k, v) in [
        ("normalize_inputs.buffer_observation_state.mean", &STATE_MEAN[..]),
        ("normalize_inputs.buffer_observation_state.std", &STATE_STD[..]),
        ("normalize_targets.buffer_action.mean", &ACTION_MEAN[..]),
        ("normalize_targets.buffer_action.std", &ACTION_STD[..]),
        ("unnormalize_outputs.buffer_action.mean", &ACTION_MEAN[..]),
        ("unnormalize_outputs.buffer_action.std", &ACTION_STD[..]),
    ] {
        t.insert(k.to_string(), vec_t(v));
    }
    candle_core::safetensors::save(&t, dir.join("model.safetensors")).unwrap();
    std::fs::write(dir.join("config.json"), lerobot_config(false).to_string()).unwrap();
    write_common(dir);
}

fn observation() -> PolicyObservation {
    let img = |k: &str, salt: usize| PolicyImage { key: k.to_string(), height: 32, width: 32, rgb: (0..32 * 32 * 3).map(|i| ((i * 7 + salt * 31) % 256) as u8).collect() };
    PolicyObservation {
        images: vec![img("base_0_rgb", 1), img("left_wrist_0_rgb", 2)],
        state: vec![0.2, -0.1, 0.9, 0.3, -0.4, 0.1, 0.04, -0.04],
        prompt: PROMPT.into(),
        keypoints: Vec::new(),
        keypoint_history: Vec::new(),
        cameras: Vec::new(),
        noise_seed: 11,
    }
}

fn actions(p: &mut Pi0Policy) -> Vec<Vec<f32>> {
    p.infer(&[observation()]).unwrap().remove(0).actions
}

#[test]
fn every_layout_loads_and_acts_as_the_same_weights_in_ours() {
    let native_dir = tmp_dir("native");
    write_native(&native_dir);
    let mut native = Pi0Policy::load(&native_dir).unwrap();
    assert_eq!(native.layout, Layout::Native);
    let want = actions(&mut native);
    // lerobot divides by std + 1e-8, openpi (and our norm_stats.json) by std + 1e-6.
    for ns in native.norm_stats.iter_mut() {
        ns.state.eps = 1e-8;
        ns.actions.eps = 1e-8;
    }
    let want_lerobot = actions(&mut native);
    assert_ne!(want, want_lerobot, "a std of 0.01 makes the eps visible");

    let cases: [(&str, fn(&Path), Layout, &Vec<Vec<f32>>); 3] = [
        ("openpi", write_openpi, Layout::OpenpiPytorch, &want),
        ("lerobot", write_lerobot, Layout::Lerobot, &want_lerobot),
        ("lerobot03", write_lerobot_legacy, Layout::LerobotLegacy, &want_lerobot),
    ];
    let native_cfg = Config::from_file(&golden_dir().join("config.json")).unwrap();
    for (name, write, layout_kind, expected) in cases {
        let dir = tmp_dir(name);
        write(&dir);
        assert_eq!(layout::detect(&dir).unwrap(), layout_kind, "{name}");
        let ckpt = layout::open(&dir).unwrap();
        assert_eq!(ckpt.config.vision, native_cfg.vision, "{name}: vision dims from the tensors");
        assert_eq!(ckpt.config.paligemma_lm, native_cfg.paligemma_lm, "{name}");
        assert_eq!(ckpt.config.action_expert, native_cfg.action_expert, "{name}");
        assert_eq!((ckpt.config.action_dim, ckpt.config.action_horizon, ckpt.config.max_token_len), (32, 50, 48), "{name}");
        assert_eq!(ckpt.config.image_keys, native_cfg.image_keys, "{name}");
        let (lines, complete) = layout::inspect(&dir).unwrap();
        assert!(complete, "{name}: {lines:#?}");
        assert!(lines.iter().any(|l| l == &format!("layout: {}", layout_kind.name())), "{lines:#?}");
        assert!(lines.iter().any(|l| l.starts_with("norm stats: ")), "{name}: {lines:#?}");
        // Published checkpoints were trained in JAX (or converted from it): JAX's rounding.
        assert!(lines.iter().any(|l| l == "time embedding: periods 0.004 to 4, rounded as jax"), "{name}: {lines:#?}");
        let mut p = Pi0Policy::load(&dir).unwrap();
        assert_eq!(p.layout, layout_kind);
        assert_eq!(&actions(&mut p), expected, "{name}: actions differ from the same weights in our layout");
        let _ = std::fs::remove_dir_all(&dir);
    }
    let (lines, complete) = layout::inspect(&native_dir).unwrap();
    assert!(complete, "{lines:#?}");
    let _ = std::fs::remove_dir_all(&native_dir);
}

fn load_err(dir: &Path) -> String {
    let e = match Pi0Policy::load(dir) {
        Ok(_) => panic!("{} loaded", dir.display()),
        Err(e) => format!("{e:#}"),
    };
    assert!(!e.contains('\n'), "one line: {e}");
    e
}

/// Rewrites the openpi folder's weights through `edit`.
fn edited_openpi(name: &str, edit: impl FnOnce(&mut HashMap<String, Tensor>)) -> PathBuf {
    let dir = tmp_dir(name);
    write_openpi(&dir);
    let mut t = candle_core::safetensors::load(dir.join("model.safetensors"), &Device::Cpu).unwrap();
    edit(&mut t);
    candle_core::safetensors::save(&t, dir.join("model.safetensors")).unwrap();
    dir
}

#[test]
fn bad_checkpoints_fail_with_one_line_naming_the_tensor_or_file() {
    // Misnamed: the loader misses the right name, inspect lists the stray one.
    let dir = edited_openpi("misnamed", |t| {
        let w = t.remove("action_out_proj.weight").unwrap();
        t.insert("action_out_proj.weights".into(), w);
    });
    let e = load_err(&dir);
    assert!(e.contains("`action_out_proj.weight` is missing") && e.contains("[32, 64]"), "{e}");
    let (lines, complete) = layout::inspect(&dir).unwrap();
    assert!(!complete);
    assert!(lines.iter().any(|l| l.contains("missing tensor `action_out_proj.weight`")), "{lines:#?}");
    assert!(lines.iter().any(|l| l.contains("`action_out_proj.weights` is not read")), "{lines:#?}");
    let _ = std::fs::remove_dir_all(&dir);

    // Misshaped.
    let dir = edited_openpi("misshaped", |t| {
        t.insert("action_out_proj.weight".into(), Tensor::zeros((32, 32), DType::F32, &Device::Cpu).unwrap());
    });
    let e = load_err(&dir);
    assert!(e.contains("`action_out_proj.weight` has shape [32, 32], expected [32, 64]"), "{e}");
    let (lines, _) = layout::inspect(&dir).unwrap();
    assert!(lines.iter().any(|l| l.contains("`action_out_proj.weight` has shape [32, 32], this config needs [32, 64]")), "{lines:#?}");
    let _ = std::fs::remove_dir_all(&dir);

    // Missing.
    let dir = edited_openpi("missing", |t| {
        t.remove("paligemma_with_expert.gemma_expert.model.norm.weight");
    });
    let e = load_err(&dir);
    assert!(e.contains("`paligemma_with_expert.gemma_expert.model.norm.weight` is missing"), "{e}");
    let _ = std::fs::remove_dir_all(&dir);

    // A config that contradicts the weights.
    let dir = tmp_dir("contradicts");
    write_openpi(&dir);
    let cfg = serde_json::json!({"action_dim": 16, "action_horizon": 50, "paligemma_variant": "dummy", "action_expert_variant": "dummy"});
    std::fs::write(dir.join("config.json"), cfg.to_string()).unwrap();
    let e = load_err(&dir);
    assert!(e.contains("config.json says action dim 16 but `action_in_proj.weight` takes 32"), "{e}");
    let mut lerobot = lerobot_config(true);
    lerobot["paligemma_variant"] = "gemma_2b".into();
    let dir2 = tmp_dir("contradicts-lerobot");
    write_lerobot(&dir2);
    std::fs::write(dir2.join("config.json"), lerobot.to_string()).unwrap();
    let e = load_err(&dir2);
    assert!(e.contains("names paligemma_variant `gemma_2b` (width 2048") && e.contains("weights are width 64"), "{e}");
    let _ = std::fs::remove_dir_all(&dir2);

    // Truncated and not-safetensors weight files.
    let bytes = std::fs::read(dir.join("model.safetensors")).unwrap();
    std::fs::write(dir.join("model.safetensors"), &bytes[..bytes.len() - 100]).unwrap();
    std::fs::write(dir.join("config.json"), serde_json::json!({"action_dim": 32, "action_horizon": 50, "paligemma_variant": "dummy"}).to_string()).unwrap();
    let e = load_err(&dir);
    assert!(e.contains("model.safetensors is truncated"), "{e}");
    std::fs::write(dir.join("model.safetensors"), b"not a safetensors file at all").unwrap();
    let e = load_err(&dir);
    assert!(e.contains("model.safetensors is not a valid safetensors file"), "{e}");

    // No config.json, an unknown layout, a pi0.5 folder.
    std::fs::remove_file(dir.join("config.json")).unwrap();
    assert!(load_err(&dir).contains("has no config.json"));
    std::fs::write(dir.join("config.json"), r#"{"hidden_size": 8}"#).unwrap();
    assert!(load_err(&dir).contains("is none of the known checkpoint layouts"));
    std::fs::write(dir.join("config.json"), r#"{"type": "pi05"}"#).unwrap();
    assert!(load_err(&dir).contains("is a lerobot `pi05` checkpoint; only pi0"));
    let _ = std::fs::remove_dir_all(&dir);
}

/// Records what `Pi0::new` asks a VarBuilder for.
struct Recorder(Mutex<Vec<(String, Vec<usize>)>>);

impl SimpleBackend for Recorder {
    fn get(&self, s: candle_core::Shape, name: &str, _: candle_nn::Init, dtype: DType, dev: &Device) -> candle_core::Result<Tensor> {
        self.0.lock().unwrap().push((name.to_string(), s.dims().to_vec()));
        Tensor::zeros(s, dtype, dev)
    }
    fn get_unchecked(&self, name: &str, _: DType, _: &Device) -> candle_core::Result<Tensor> {
        Err(candle_core::Error::Msg(format!("{name}: unchecked get")))
    }
    fn contains_tensor(&self, _: &str) -> bool {
        true
    }
}

#[test]
fn expected_tensors_are_exactly_what_the_model_reads() {
    let cfg = Config::from_file(&golden_dir().join("config.json")).unwrap();
    let rec = Box::leak(Box::new(Recorder(Mutex::new(Vec::new()))));
    let backend: Box<dyn SimpleBackend> = Box::new(RecorderRef(rec));
    geopredict_policy::model::pi0::Pi0::new(&cfg, VarBuilder::from_backend(backend, DType::F32, Device::Cpu)).unwrap();
    let mut got = rec.0.lock().unwrap().clone();
    got.sort();
    got.dedup();
    let mut want = layout::expected_tensors(&cfg);
    want.sort();
    assert_eq!(got, want);
    // And the golden file holds exactly those tensors.
    let file: Vec<(String, Vec<usize>)> = {
        let mut v: Vec<_> = layout::read_header(&golden_dir().join("pi0_tiny.safetensors")).unwrap().into_iter().map(|(n, t)| (n, t.shape)).collect();
        v.sort();
        v
    };
    assert_eq!(file, want);
}

struct RecorderRef(&'static Recorder);

impl SimpleBackend for RecorderRef {
    fn get(&self, s: candle_core::Shape, name: &str, h: candle_nn::Init, dtype: DType, dev: &Device) -> candle_core::Result<Tensor> {
        self.0.get(s, name, h, dtype, dev)
    }
    fn get_unchecked(&self, name: &str, dtype: DType, dev: &Device) -> candle_core::Result<Tensor> {
        self.0.get_unchecked(name, dtype, dev)
    }
    fn contains_tensor(&self, name: &str) -> bool {
        self.0.contains_tensor(name)
    }
}
