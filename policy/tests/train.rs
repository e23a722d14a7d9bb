//! The trainer on a tiny GeoPredict model and a fixed (seeded) batch: a few steps lower each
//! of the three losses; stopping, saving and resuming gives bit for bit the weights of an
//! uninterrupted run; a saved checkpoint loads as a policy that returns exactly the actions
//! of the in-memory model; with `ema_decay` the checkpoint holds the moving average and a
//! resumed run continues both the weights and the average bit for bit.

mod common;

use candle_core::{DType, Device, Tensor};
use candle_nn::VarBuilder;
use common::randn;
use geopredict_policy::config::Config;
use geopredict_policy::geopredict::{DepthTarget, GeoTargets};
use geopredict_policy::model::pi0::{Pi0, Pi0Inputs};
use geopredict_policy::geopredict::rasterizer::Camera;
use geopredict_policy::geopredict::render_op::world_to_cam;
use geopredict_policy::io::tokenizer::vocabulary_model;
use geopredict_policy::train::adamw::AdamWConfig;
use geopredict_policy::train::schedule::Schedule;
use geopredict_policy::train::trainer::{OptimConfig, TrainBatch, Trainer};
use geopredict_policy::train::Trainable;
use geopredict_policy::{Pi0Policy, Policy, PolicyImage, PolicyObservation};

const VOCAB: usize = 300;

fn config_json() -> serde_json::Value {
    serde_json::json!({
        "vision": {"width": 32, "depth": 1, "num_heads": 2, "mlp_dim": 64, "patch_size": 8, "image_size": 16},
        "paligemma_lm": {"width": 32, "depth": 2, "mlp_dim": 64, "num_heads": 2, "num_kv_heads": 1, "head_dim": 16, "vocab_size": VOCAB},
        "action_expert": {"width": 32, "depth": 2, "mlp_dim": 64, "num_heads": 2, "num_kv_heads": 1, "head_dim": 16},
        "action_dim": 8, "action_horizon": 4, "max_token_len": 8, "num_denoising_steps": 3,
        "image_keys": ["base_0_rgb", "left_wrist_0_rgb"],
        "geopredict": {"history_len": 2, "track_hidden": 16, "voxel_size": 0.4, "decoder_dim": 8, "gaussians_per_voxel": 2, "refine_gaussians": 2}
    })
}

fn optim() -> OptimConfig {
    OptimConfig { adamw: AdamWConfig { weight_decay: 1e-4, ..Default::default() }, schedule: Schedule { warmup_steps: 2, peak_lr: 3e-3, decay_steps: 20, end_lr: 3e-4 }, clip_grad_norm: 1.0, ema_decay: None }
}

/// A camera 1.2 m above the table plane (z = 0.9 m) looking straight down: depth 1.2 m.
fn top_view(tau: usize, x: f32) -> DepthTarget {
    let cam_to_world = [[1.0, 0.0, 0.0, x], [0.0, -1.0, 0.0, 0.0], [0.0, 0.0, -1.0, 2.1], [0.0, 0.0, 0.0, 1.0]];
    let camera = Camera { intrinsics: [[6.4, 0.0, 4.0], [0.0, 6.4, 4.0], [0.0, 0.0, 1.0]], world_to_cam: world_to_cam(&cam_to_world), height: 8, width: 8 };
    DepthTarget { tau, camera, cam_to_world, depth: vec![1.2; 64] }
}

fn batch(cfg: &Config) -> TrainBatch {
    let dev = Device::Cpu;
    let (b, h, d, k) = (2, cfg.action_horizon, cfg.action_dim, 8);
    let size = cfg.vision.image_size;
    let tracks: Vec<f32> = (0..b).flat_map(|e| (0..k).flat_map(move |kp| (0..=h).flat_map(move |tau| [-0.3 + 0.05 * tau as f32, -0.2 + 0.05 * kp as f32, 1.0 + 0.1 * e as f32]))).collect();
    TrainBatch {
        inputs: Pi0Inputs {
            images: (0..2).map(|c| randn(c, (b, size, size, 3), 0.5)).collect(),
            image_masks: vec![vec![true; b]; 2],
            tokens: Tensor::new(&[[2u32, 270, 271, 260, 0, 0, 0, 0], [2, 272, 260, 0, 0, 0, 0, 0]], &dev).unwrap(),
            token_mask: vec![(0..8).map(|i| i < 4).collect(), (0..8).map(|i| i < 3).collect()],
            state: randn(10, (b, d), 1.0),
            keypoint_history: Some((randn(11, (b, k, 2, 3), 0.05) + 1.0).unwrap()),
        },
        actions: randn(13, (b, h, d), 0.5),
        // The second example's episode ends after 2 steps.
        action_valid: Tensor::new(&[[1f32, 1.0, 1.0, 1.0], [1.0, 1.0, 0.0, 0.0]], &dev).unwrap(),
        noise: randn(12, (b, h, d), 1.0),
        time: vec![0.3, 0.7],
        geo: Some(GeoTargets {
            tracks: Tensor::from_vec(tracks, (b, k, h + 1, 3), &dev).unwrap(),
            track_valid: Some(Tensor::new(&[[1f32, 1.0, 1.0, 1.0, 1.0], [1.0, 1.0, 1.0, 0.0, 0.0]], &dev).unwrap()),
            depth: vec![vec![top_view(0, -0.2), top_view(4, 0.2)], vec![top_view(2, 0.0)]],
        }),
    }
}

fn new_trainer(cfg: &Config) -> Trainer {
    Trainer::new(Trainable::new(cfg, Default::default(), 3, &Device::Cpu).unwrap(), optim()).unwrap()
}

fn weights(t: &Trainer) -> Vec<(String, Vec<f32>)> {
    t.trainable.named_vars().into_iter().map(|(n, v)| (n, v.as_tensor().flatten_all().unwrap().to_vec1::<f32>().unwrap())).collect()
}

fn tmp_dir(name: &str) -> std::path::PathBuf {
    let d = std::env::temp_dir().join(format!("gp-train-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    d
}

#[test]
fn a_few_steps_lower_each_loss() {
    let cfg: Config = serde_json::from_value(config_json()).unwrap();
    cfg.validate().unwrap();
    let b = batch(&cfg);
    let mut t = new_trainer(&cfg);
    let first = t.train_step(&b).unwrap();
    assert!(first.action > 0.0 && first.track > 0.0 && first.depth > 0.0, "{first:?}");
    let mut last = first;
    for _ in 0..12 {
        last = t.train_step(&b).unwrap();
    }
    println!("first {first:?}\nlast {last:?}");
    assert!(last.action < first.action, "L_action {} -> {}", first.action, last.action);
    assert!(last.track < first.track, "L_track {} -> {}", first.track, last.track);
    assert!(last.depth < first.depth, "L_depth {} -> {}", first.depth, last.depth);
    assert_eq!(last.step, 12);
}

#[test]
fn resuming_gives_the_weights_of_an_uninterrupted_run() {
    let cfg: Config = serde_json::from_value(config_json()).unwrap();
    let b = batch(&cfg);
    let mut straight = new_trainer(&cfg);
    for _ in 0..4 {
        straight.train_step(&b).unwrap();
    }
    let dir = tmp_dir("resume");
    let mut first = new_trainer(&cfg);
    for _ in 0..2 {
        first.train_step(&b).unwrap();
    }
    first.save(&dir, &config_json()).unwrap();
    drop(first);
    let mut resumed = Trainer::resume(&dir, &cfg, optim(), &Device::Cpu).unwrap();
    assert_eq!(resumed.step(), 2);
    for _ in 0..2 {
        resumed.train_step(&b).unwrap();
    }
    assert_eq!(resumed.step(), 4);
    let (a, r) = (weights(&straight), weights(&resumed));
    assert_eq!(a.len(), r.len());
    for ((na, wa), (nr, wr)) in a.iter().zip(&r) {
        assert_eq!(na, nr);
        assert!(wa == wr, "{na} differs after resuming");
    }
    // A checkpoint whose two files disagree on the step is refused.
    let mut other = new_trainer(&cfg);
    other.train_step(&b).unwrap();
    let torn = tmp_dir("torn");
    other.save(&torn, &config_json()).unwrap();
    std::fs::copy(dir.join("model.safetensors"), torn.join("model.safetensors")).unwrap();
    let err = Trainer::resume(&torn, &cfg, optim(), &Device::Cpu).err().expect("torn checkpoint refused").to_string();
    assert!(err.contains("torn"), "{err}");
    let _ = std::fs::remove_dir_all(&dir);
    let _ = std::fs::remove_dir_all(&torn);
}

#[test]
fn a_saved_checkpoint_loads_as_a_policy_with_the_in_memory_actions() {
    let cfg: Config = serde_json::from_value(config_json()).unwrap();
    let b = batch(&cfg);
    let mut t = new_trainer(&cfg);
    for _ in 0..3 {
        t.train_step(&b).unwrap();
    }
    let dir = tmp_dir("load");
    t.save(&dir, &config_json()).unwrap();
    std::fs::write(dir.join("tokenizer.model"), vocabulary_model(&["pick up the bowl".to_string()])).unwrap();
    let mut loaded = Pi0Policy::load(&dir).unwrap();
    assert_eq!(loaded.name(), "geopredict");
    // The in-memory model over the trained values (detached: the inference kernels).
    let tensors = t.trainable.named_vars().into_iter().map(|(n, v)| (n, v.as_tensor().detach())).collect();
    let model = Pi0::new(&cfg, VarBuilder::from_tensors(tensors, DType::F32, &Device::Cpu)).unwrap();
    let mut in_memory = Pi0Policy { model, norm_stats: None, tokenizer: loaded.tokenizer.clone(), layout: loaded.layout, robot_action_dim: 7, predict_depth: false, noise_scale: 1.0 };
    let obs = PolicyObservation {
        images: ["base_0_rgb", "left_wrist_0_rgb"].iter().map(|k| PolicyImage { key: k.to_string(), height: 16, width: 16, rgb: (0..768).map(|i| (i * 7 % 256) as u8).collect() }).collect(),
        state: vec![0.1; 8],
        prompt: "pick up the bowl".into(),
        keypoints: vec![[0.0, 0.1, 1.0]; 8],
        keypoint_history: vec![vec![[0.0, 0.0, 1.0]; 8]],
        cameras: Vec::new(),
        noise_seed: 5,
    };
    let want = in_memory.infer(std::slice::from_ref(&obs)).unwrap();
    let got = loaded.infer(std::slice::from_ref(&obs)).unwrap();
    assert_eq!(got[0].actions.len(), 4);
    assert_eq!(got[0].actions, want[0].actions);
    assert_eq!(got[0].predictions, want[0].predictions);
    // `--noise-scale 0`: the sampler integrates from zero noise, one chunk whatever the seed,
    // and not pi0's N(0, 1) chunk.
    loaded.noise_scale = 0.0;
    let other_seed = PolicyObservation { noise_seed: 6, ..obs.clone() };
    let zero = loaded.infer(std::slice::from_ref(&obs)).unwrap();
    assert_eq!(zero[0].actions, loaded.infer(std::slice::from_ref(&other_seed)).unwrap()[0].actions);
    assert_ne!(zero[0].actions, got[0].actions);
    loaded.noise_scale = 1.0;
    assert_ne!(loaded.infer(std::slice::from_ref(&other_seed)).unwrap()[0].actions, got[0].actions, "at scale 1 the seed matters");
    // And the training moved the weights: a fresh model acts differently.
    let fresh = new_trainer(&cfg);
    let tensors = fresh.trainable.named_vars().into_iter().map(|(n, v)| (n, v.as_tensor().detach())).collect();
    let model = Pi0::new(&cfg, VarBuilder::from_tensors(tensors, DType::F32, &Device::Cpu)).unwrap();
    let mut untrained = Pi0Policy { model, norm_stats: None, tokenizer: loaded.tokenizer.clone(), layout: loaded.layout, robot_action_dim: 7, predict_depth: false, noise_scale: 1.0 };
    assert_ne!(untrained.infer(std::slice::from_ref(&obs)).unwrap()[0].actions, want[0].actions);
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn with_ema_the_checkpoint_holds_the_average_and_resuming_continues_both() {
    let cfg: Config = serde_json::from_value(config_json()).unwrap();
    let b = batch(&cfg);
    let ema_optim = OptimConfig { ema_decay: Some(0.9), ..optim() };
    let ema_trainer = || Trainer::new(Trainable::new(&cfg, Default::default(), 3, &Device::Cpu).unwrap(), ema_optim).unwrap();
    let tensors = |w: Vec<(String, Tensor)>| w.into_iter().map(|(n, t)| (n, t.flatten_all().unwrap().to_vec1::<f32>().unwrap())).collect::<Vec<_>>();
    // One step: the average is 0.9 · initial + 0.1 · stepped, and training itself is unchanged by it.
    let mut plain = new_trainer(&cfg);
    let initial = weights(&plain);
    plain.train_step(&b).unwrap();
    let mut straight = ema_trainer();
    straight.train_step(&b).unwrap();
    assert_eq!(weights(&straight), weights(&plain), "EMA must not change the trained weights");
    let stepped = weights(&plain);
    let avg = tensors(straight.eval_weights());
    let mut moved = false;
    for (((n, a), (_, w0)), (_, w1)) in avg.iter().zip(&initial).zip(&stepped) {
        for ((x, y0), y1) in a.iter().zip(w0).zip(w1) {
            let want = 0.9 * y0 + 0.1 * y1;
            assert!((x - want).abs() <= 1e-6 * (1.0 + want.abs()), "{n}: {x} vs {want}");
            moved |= x != y1;
        }
    }
    assert!(moved, "the average must lag the weights");
    // The average records no graph: otherwise each step's would keep every earlier one alive.
    assert!(straight.eval_weights().iter().all(|(_, t)| !t.track_op()), "the average tracks gradients");
    // Four steps straight against two, save, resume, two: the same weights and average.
    for _ in 0..3 {
        straight.train_step(&b).unwrap();
    }
    let dir = tmp_dir("ema");
    let mut first = ema_trainer();
    for _ in 0..2 {
        first.train_step(&b).unwrap();
    }
    first.save(&dir, &config_json()).unwrap();
    let saved = tensors(first.eval_weights());
    drop(first);
    // model.safetensors is the average: what `--checkpoint` evaluates.
    let file = candle_core::safetensors::load(dir.join("model.safetensors"), &Device::Cpu).unwrap();
    for (n, want) in &saved {
        assert!(&file[n].flatten_all().unwrap().to_vec1::<f32>().unwrap() == want, "{n}: the model file is not the average");
    }
    let mut resumed = Trainer::resume(&dir, &cfg, ema_optim, &Device::Cpu).unwrap();
    for _ in 0..2 {
        resumed.train_step(&b).unwrap();
    }
    assert!(weights(&resumed) == weights(&straight), "weights differ after resuming");
    assert!(tensors(resumed.eval_weights()) == tensors(straight.eval_weights()), "the average differs after resuming");
    // A checkpoint saved without EMA cannot be resumed as one (the raw weights are missing).
    let no_ema = tmp_dir("no-ema");
    plain.save(&no_ema, &config_json()).unwrap();
    let err = Trainer::resume(&no_ema, &cfg, ema_optim, &Device::Cpu).err().expect("refused").to_string();
    assert!(err.contains("without optim.ema_decay"), "{err}");
    let bad = OptimConfig { ema_decay: Some(1.0), ..optim() };
    let err = Trainer::new(Trainable::new(&cfg, Default::default(), 3, &Device::Cpu).unwrap(), bad).err().expect("decay 1 refused").to_string();
    assert!(err.contains("[0, 1)"), "{err}");
    let _ = std::fs::remove_dir_all(&dir);
    let _ = std::fs::remove_dir_all(&no_ema);
}

/// Paper Table 3's columns as configs: each builds, trains a step, and has exactly the
/// tensors and losses of its parts.
#[test]
fn every_ablation_column_is_a_config_with_only_its_parts() {
    let columns: [(&str, Option<serde_json::Value>); 5] = [
        ("pi0", None),
        ("+history", Some(serde_json::json!({"history": true, "future_tracks": false, "depth": "none"}))),
        ("+future tracks", Some(serde_json::json!({"history": true, "future_tracks": true, "depth": "none"}))),
        ("+depth (G^init)", Some(serde_json::json!({"history": true, "future_tracks": true, "depth": "init"}))),
        ("+refinement (G^total)", Some(serde_json::json!({"history": true, "future_tracks": true, "depth": "total"}))),
    ];
    for (name, flags) in columns {
        let mut json = config_json();
        match &flags {
            None => {
                json.as_object_mut().unwrap().remove("geopredict");
            }
            Some(f) => {
                let geo = json["geopredict"].as_object_mut().unwrap();
                for (k, v) in f.as_object().unwrap() {
                    geo.insert(k.clone(), v.clone());
                }
            }
        }
        let cfg: Config = serde_json::from_value(json).unwrap();
        cfg.validate().unwrap();
        let mut b = batch(&cfg);
        if flags.is_none() {
            b.geo = None;
        }
        let mut t = new_trainer(&cfg);
        let names: Vec<String> = t.trainable.named_vars().into_iter().map(|(n, _)| n).collect();
        let has = |part: &str| names.iter().any(|n| n.starts_with(&format!("geopredict.{part}")));
        let on = |k: &str| flags.as_ref().is_some_and(|f| f[k] == true);
        let depth = flags.as_ref().map_or("none", |f| f["depth"].as_str().unwrap());
        assert_eq!(has("track_encoder"), on("history"), "{name}");
        assert_eq!(has("future_track_queries") && has("track_decoder"), on("future_tracks"), "{name}");
        assert_eq!(has("spatial_queries") && has("voxel_decoder"), depth != "none", "{name}");
        let r = t.train_step(&b).unwrap();
        assert!(r.action > 0.0, "{name}");
        assert_eq!(r.track > 0.0, on("future_tracks"), "{name}: {r:?}");
        assert_eq!(r.depth > 0.0, depth != "none", "{name}: {r:?}");
    }
    // Refinement needs predicted keypoints.
    let mut json = config_json();
    json["geopredict"]["future_tracks"] = false.into();
    let cfg: Config = serde_json::from_value(json).unwrap();
    assert!(cfg.validate().unwrap_err().to_string().contains("future_tracks"));
}

/// Example `i` of a batch as a batch of one.
fn example(b: &TrainBatch, i: usize) -> TrainBatch {
    let one = |t: &Tensor| t.narrow(0, i, 1).unwrap();
    let geo = b.geo.as_ref().unwrap();
    TrainBatch {
        inputs: Pi0Inputs {
            images: b.inputs.images.iter().map(one).collect(),
            image_masks: b.inputs.image_masks.iter().map(|m| vec![m[i]]).collect(),
            tokens: one(&b.inputs.tokens),
            token_mask: vec![b.inputs.token_mask[i].clone()],
            state: one(&b.inputs.state),
            keypoint_history: b.inputs.keypoint_history.as_ref().map(one),
        },
        actions: one(&b.actions),
        action_valid: one(&b.action_valid),
        noise: one(&b.noise),
        time: vec![b.time[i]],
        geo: Some(GeoTargets { tracks: one(&geo.tracks), track_valid: geo.track_valid.as_ref().map(one), depth: vec![geo.depth[i].clone()] }),
    }
}

#[test]
fn a_batch_in_shards_trains_as_the_whole_batch() {
    // Shards of unequal weight (4 and 2 real action steps, 5 and 3 real track steps, depth
    // at 2 and 1 views): each loss must be its share of the whole batch's mean, not a mean of means.
    let cfg: Config = serde_json::from_value(config_json()).unwrap();
    let b = batch(&cfg);
    let (mut whole, mut sharded) = (new_trainer(&cfg), new_trainer(&cfg));
    for step in 0..3 {
        let w = whole.train_step(&b).unwrap();
        let s = sharded.train_step_sharded(&[example(&b, 0), example(&b, 1)]).unwrap();
        for (name, x, y) in [("total", w.total, s.total), ("action", w.action, s.action), ("track", w.track, s.track), ("depth", w.depth, s.depth), ("grad norm", w.grad_norm, s.grad_norm)] {
            assert!((x - y).abs() <= 1e-5 * x.abs().max(1e-3), "step {step} {name}: whole {x} vs shards {y}");
        }
    }
    // (Weights are not compared: a gradient that is zero in exact arithmetic, such as a key
    // bias's under softmax, is rounding noise either way, and AdamW's first steps move its
    // weight by about the learning rate whatever its size.)
    // A mean of the shards' own means would weigh the short example's steps double.
    let mean_of_means = {
        let (a, c) = (new_trainer(&cfg).train_step(&example(&b, 0)).unwrap(), new_trainer(&cfg).train_step(&example(&b, 1)).unwrap());
        (a.action + c.action) / 2.0
    };
    let first = new_trainer(&cfg).train_step(&b).unwrap();
    assert!((first.action - mean_of_means).abs() > 1e-4, "the test batch cannot tell a mean of means from the mean");
}
