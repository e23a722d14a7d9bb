//! GeoPredict on the tiny config: the golden pi0 weights plus seeded GeoPredict tensors on a
//! fixed (seeded) batch. Every part of the model gets a gradient; a small gradient-descent
//! step lowers L_total by what the gradient predicts (so the gradient is right end to end,
//! through the rasterizer, voxel decoder, LM, SigLIP and expert); one AdamW step at the
//! paper's learning rate lowers L_total.

mod common;

use candle_core::{Device, Tensor};
use candle_nn::{AdamW, Optimizer, ParamsAdamW};
use common::randn;
use geopredict_policy::io::checkpoint::{safetensors_files, Weights};
use geopredict_policy::config::{Config, GeoConfig};
use geopredict_policy::geopredict::{DepthTarget, GeoTargets};
use geopredict_policy::model::pi0::Pi0Inputs;
use geopredict_policy::geopredict::rasterizer::Camera;
use geopredict_policy::geopredict::render_op::world_to_cam;
use geopredict_policy::train::Trainable;
use std::path::PathBuf;

fn golden_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../shared/golden/pi0_tiny")
}

/// The tiny GeoPredict config: golden pi0 dims, 0.2 m voxels (8 x 8 x 5 fine, 2 x 2 x 2 coarse).
fn tiny_config() -> Config {
    let mut cfg = Config::from_file(&golden_dir().join("config.json")).unwrap();
    cfg.geopredict = Some(GeoConfig { history_len: 4, track_hidden: 32, voxel_size: 0.2, decoder_dim: 16, ..GeoConfig::paper() });
    cfg
}

/// A camera 1.2 m above the table plane (z = 0.9 m) looking straight down, and the depth it
/// sees: the plane is perpendicular to the optical axis, so every pixel's depth is 1.2 m.
fn top_camera(x: f32, size: usize) -> (Camera, [[f32; 4]; 4], Vec<f32>) {
    let cam_z = 2.1f32;
    // OpenCV axes looking down: x right = world x, y down = world -y, z forward = world -z.
    let cam_to_world = [[1.0, 0.0, 0.0, x], [0.0, -1.0, 0.0, 0.0], [0.0, 0.0, -1.0, cam_z], [0.0, 0.0, 0.0, 1.0]];
    let f = size as f32 * 0.8;
    let c = size as f32 / 2.0;
    let camera = Camera { intrinsics: [[f, 0.0, c], [0.0, f, c], [0.0, 0.0, 1.0]], world_to_cam: world_to_cam(&cam_to_world), height: size, width: size };
    (camera, cam_to_world, vec![cam_z - 0.9; size * size])
}

#[test]
fn one_training_step_lowers_the_total_loss_and_reaches_every_module() {
    let dev = Device::Cpu;
    let cfg = tiny_config();
    let geo = cfg.geopredict.clone().unwrap();
    let weights = Weights::load(&safetensors_files(&golden_dir()).unwrap(), &dev).unwrap();
    let trainable = Trainable::new(&cfg, weights, 7, &dev).unwrap();

    let (b, h, k) = (1, cfg.action_horizon, geo.num_keypoints);
    let size = cfg.vision.image_size;
    let inputs = Pi0Inputs {
        images: (0..cfg.image_keys.len() as u64).map(|c| randn(c, (b, size, size, 3), 0.5)).collect(),
        image_masks: vec![vec![true]; cfg.image_keys.len()],
        tokens: Tensor::new(&[[2u32, 17, 40, 9, 0, 0, 0, 0]], &dev).unwrap().pad_with_zeros(1, 0, cfg.max_token_len - 8).unwrap(),
        token_mask: vec![(0..cfg.max_token_len).map(|i| i < 4).collect()],
        state: randn(10, (b, cfg.action_dim), 1.0),
        keypoint_history: Some((randn(11, (b, k, geo.history_len, 3), 0.05) + 1.0).unwrap()),
    };
    let noise = randn(12, (b, h, cfg.action_dim), 1.0);
    let actions = randn(13, (b, h, cfg.action_dim), 0.5);
    // Ground-truth tracks: each keypoint moves along x through the workspace.
    let tracks: Vec<f32> = (0..k)
        .flat_map(|kp| (0..=h).flat_map(move |tau| [-0.4 + 0.016 * tau as f32, -0.3 + 0.08 * kp as f32, 1.1]))
        .collect();
    let depth = [-0.3f32, 0.3]
        .iter()
        .flat_map(|&x| {
            let (camera, cam_to_world, d) = top_camera(x, 16);
            (0..=h).map(move |tau| DepthTarget { tau, camera: camera.clone(), cam_to_world, depth: d.clone() })
        })
        .collect();
    let targets = GeoTargets { tracks: Tensor::from_vec(tracks, (b, k, h + 1, 3), &dev).unwrap(), track_valid: None, depth: vec![depth] };

    let loss_of = |t: &Trainable| t.model().unwrap().geo_loss(&inputs, &noise, &actions, &[0.4], &targets).unwrap();
    let before = loss_of(&trainable);
    let scalar = |x: &Tensor| x.to_scalar::<f32>().unwrap();
    let (a0, t0, d0, total0) = (scalar(&before.action), scalar(&before.track), scalar(&before.depth), scalar(&before.total));
    println!("before: action {a0} track {t0} depth {d0} total {total0}");
    assert!(a0 > 0.0 && t0 > 0.0 && d0 > 0.0);
    assert!((total0 - (a0 + t0 + d0)).abs() < 1e-4 * total0, "weights are all 1.0");

    let grads = before.total.backward().unwrap();
    let data = trainable.varmap.data().lock().unwrap();
    for name in [
        "paligemma_with_expert.paligemma.model.vision_tower.vision_model.encoder.layers.0.self_attn.q_proj.weight",
        "paligemma_with_expert.paligemma.model.vision_tower.vision_model.encoder.layers.0.layer_norm1.weight",
        "paligemma_with_expert.paligemma.model.language_model.layers.0.input_layernorm.weight",
        "paligemma_with_expert.paligemma.model.language_model.layers.0.self_attn.q_proj.weight",
        "paligemma_with_expert.gemma_expert.model.layers.0.mlp.gate_proj.weight",
        "action_in_proj.weight",
        "geopredict.track_encoder.point_mlp.fc1.weight",
        "geopredict.track_encoder.history_query",
        "geopredict.future_track_queries",
        "geopredict.track_decoder.mlp.fc2.weight",
        "geopredict.spatial_queries",
        "geopredict.voxel_decoder.up.1.weight",
        "geopredict.voxel_decoder.gaussian_head.weight",
        "geopredict.voxel_decoder.refine.fc2.weight",
    ] {
        let var = data.get(name).unwrap_or_else(|| panic!("no var {name}"));
        let g = grads.get(var.as_tensor()).unwrap_or_else(|| panic!("no gradient reaches {name}"));
        let norm = scalar(&g.sqr().unwrap().sum_all().unwrap());
        assert!(norm > 0.0 && norm.is_finite(), "{name}: gradient norm² {norm}");
    }
    drop(data);

    // Gradient descent by eta: first order, L drops by eta |g|^2. A wrong gradient anywhere
    // (a missing chain rule, a sign) makes the drop disagree or the loss rise. Checked for
    // L_total and for L_depth alone (its gradient runs through the rasterizer's backward; a
    // smaller step there: the L1 and the rasterizer's thresholds are only piecewise smooth).
    let vars = trainable.vars();
    let descent_ratio = |frac: f32, loss: &Tensor, grads: &candle_core::backprop::GradStore, pick: &dyn Fn(&geopredict_policy::geopredict::GeoLoss) -> f32| {
        let l0 = scalar(loss);
        let with_grad: Vec<(&candle_core::Var, Tensor)> = vars.iter().filter_map(|v| grads.get(v.as_tensor()).map(|g| (v, g.clone()))).collect();
        let g2: f32 = with_grad.iter().map(|(_, g)| scalar(&g.sqr().unwrap().sum_all().unwrap())).sum();
        let eta = frac * l0 / g2;
        let saved: Vec<Tensor> = with_grad.iter().map(|(v, _)| v.as_tensor().copy().unwrap()).collect();
        for (v, g) in &with_grad {
            v.set(&(v.as_tensor() - (g * eta as f64).unwrap()).unwrap()).unwrap();
        }
        let l1 = pick(&loss_of(&trainable));
        for ((v, _), t) in with_grad.iter().zip(&saved) {
            v.set(t).unwrap();
        }
        (l0, l1, (l0 - l1) / (eta * g2))
    };
    let (l0, l1, ratio) = descent_ratio(0.01, &before.total, &grads, &|l| scalar(&l.total));
    println!("L_total gradient step: {l0} -> {l1}, drop / (eta |g|^2) = {ratio}");
    assert!((0.8..1.2).contains(&ratio), "L_total: the drop disagrees with the gradient (ratio {ratio})");
    let depth_grads = before.depth.backward().unwrap();
    let (l0, l1, ratio) = descent_ratio(0.001, &before.depth, &depth_grads, &|l| scalar(&l.depth));
    println!("L_depth gradient step: {l0} -> {l1}, drop / (eta |g|^2) = {ratio}");
    assert!((0.8..1.2).contains(&ratio), "L_depth: the drop disagrees with the gradient (ratio {ratio})");

    let mut opt = AdamW::new(vars, ParamsAdamW { lr: 2.5e-5, weight_decay: 0.0, ..Default::default() }).unwrap();
    opt.step(&grads).unwrap();
    let after = loss_of(&trainable);
    let total1 = scalar(&after.total);
    println!("after AdamW: action {} track {} depth {} total {total1}", scalar(&after.action), scalar(&after.track), scalar(&after.depth));
    assert!(total1 < total0, "one AdamW step did not lower L_total: {total0} -> {total1}");
}
