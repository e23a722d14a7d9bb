//! `geopredict-eval policy render-depth IN OUT` on files this test writes.

mod common;

use std::collections::HashMap;

use candle_core::{Device, Tensor};
use common::{eval, eval_ok};

fn scene(with_grad: bool) -> HashMap<String, Tensor> {
    let dev = Device::Cpu;
    let f = |v: Vec<f32>, shape: &[usize]| Tensor::from_vec(v, shape, &dev).unwrap();
    // One Gaussian on the ray through pixel (row 19, col 23) at 1.7 m.
    let z = 1.7f32;
    let mut t = HashMap::new();
    t.insert("means".into(), f(vec![(23.5 - 24.0) / 60.0 * z, (19.5 - 20.0) / 55.0 * z, z], &[1, 3]));
    t.insert("quats".into(), f(vec![1.0, 0.0, 0.0, 0.0], &[1, 4]));
    t.insert("scales".into(), f(vec![0.05, 0.05, 0.05], &[1, 3]));
    t.insert("opacities".into(), f(vec![0.8], &[1]));
    t.insert("K".into(), f(vec![60.0, 0.0, 24.0, 0.0, 55.0, 20.0, 0.0, 0.0, 1.0], &[3, 3]));
    let eye = (0..16).map(|i| if i % 5 == 0 { 1.0 } else { 0.0 }).collect();
    t.insert("world_to_cam".into(), f(eye, &[4, 4]));
    t.insert("image_hw".into(), Tensor::from_vec(vec![40i64, 48], 2, &dev).unwrap());
    if with_grad {
        t.insert("grad_depth".into(), f(vec![1.0; 40 * 48], &[40, 48]));
    }
    t
}

#[test]
fn render_depth_writes_depth_alpha_and_gradients() {
    let tmp = tempfile::tempdir().unwrap();
    let (input, output) = (tmp.path().join("in.safetensors"), tmp.path().join("out.safetensors"));
    candle_core::safetensors::save(&scene(true), &input).unwrap();
    eval_ok(&["policy", "render-depth", input.to_str().unwrap(), output.to_str().unwrap()]);
    let out = candle_core::safetensors::load(&output, &Device::Cpu).unwrap();
    let depth: Vec<Vec<f32>> = out["depth"].to_vec2().unwrap();
    let alpha: Vec<Vec<f32>> = out["alpha"].to_vec2().unwrap();
    assert_eq!((depth.len(), depth[0].len()), (40, 48));
    assert!((alpha[19][23] - 0.8).abs() < 1e-6 && (depth[19][23] / alpha[19][23] - 1.7).abs() < 1e-5);
    // One Gaussian: depth = o G z, so d(sum depth)/d o = sum depth / o.
    let total: f32 = depth.iter().flatten().sum();
    let g_o: Vec<f32> = out["grad_opacities"].to_vec1().unwrap();
    assert!((g_o[0] - total / 0.8).abs() < 1e-3 * total, "{} vs {}", g_o[0], total / 0.8);
    for (name, dims) in [("grad_means", vec![1, 3]), ("grad_quats", vec![1, 4]), ("grad_scales", vec![1, 3])] {
        assert_eq!(out[name].dims(), &dims[..], "{name}");
    }

    // Without grad_depth: depth and alpha only.
    candle_core::safetensors::save(&scene(false), &input).unwrap();
    eval_ok(&["policy", "render-depth", input.to_str().unwrap(), output.to_str().unwrap()]);
    let out = candle_core::safetensors::load(&output, &Device::Cpu).unwrap();
    assert!(out.contains_key("depth") && !out.contains_key("grad_means"));

    // A missing tensor: one error line naming it, exit 1, no output written.
    let mut broken = scene(false);
    broken.remove("K");
    candle_core::safetensors::save(&broken, &input).unwrap();
    let missing = tmp.path().join("never.safetensors");
    let res = eval(&["policy", "render-depth", input.to_str().unwrap(), missing.to_str().unwrap()]);
    assert_eq!(res.status.code(), Some(1));
    let err = String::from_utf8(res.stderr).unwrap();
    assert!(err.starts_with("error: ") && err.contains("`K`") && err.trim_end().lines().count() == 1, "{err}");
    assert!(!missing.exists());
}
