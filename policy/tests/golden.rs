//! The golden check of issue 3: every output of the original JAX pi0 on the tiny config is
//! reproduced within 1e-4 absolute; and, since the time embedding is computed in float32 as
//! JAX does, within 2e-6 of each output's scale; the same model in f64 is as close, so what
//! is left is float32 rounding on both sides. The JAX sets under tests/golden (made here by
//! envs/python/tools/golden_jax.py from openpi's own JAX pi0) check other dims the same way.

use std::path::PathBuf;

fn golden_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../shared/golden/pi0_tiny")
}

const OUTPUTS: [&str; 14] = [
    "img_tokens.base_0_rgb",
    "img_tokens.left_wrist_0_rgb",
    "img_tokens.right_wrist_0_rgb",
    "prefix_embs",
    "prefix_out",
    "kv_cache_k",
    "kv_cache_v",
    "suffix_embs_t1",
    "v_t_at_t1",
    "sampled_actions",
    "sampled_actions.compact_prefix",
    "loss_v_t",
    "loss_elementwise",
    "loss",
];

#[test]
fn pi0_tiny_matches_jax_within_1e4_and_2e6_relative() {
    let report = geopredict_policy::golden::run(&golden_dir()).unwrap();
    println!("{report}");
    for name in OUTPUTS {
        let line = report.lines.iter().find(|l| l.name == name).unwrap_or_else(|| panic!("{name} not checked"));
        assert!(line.max_abs_err <= 1e-4, "{name}: max_abs_err {}", line.max_abs_err);
        // Float32 rounding of values up to ~40 (the f64 time embedding of the first port was
        // 7e-6 relative on suffix_embs_t1).
        assert!(line.rel_err() < 2e-6, "{name}: relative error {}", line.rel_err());
        // The f64 model really ran in f64 (its outputs differ from ours by our rounding).
        let own = line.f32_vs_f64.expect("f32 vs f64 computed");
        assert!(own > 0.0 && own < 2e-6 * line.ref_max_abs.max(1.0), "{name}: own rounding {own}");
    }
    assert!(report.all_within(), "{report}");
    // One line per layer of the prefix pass's cache (the tiny LM has 4), whose largest error is
    // the whole cache's.
    for kv in ["kv_cache_k", "kv_cache_v"] {
        let layers: Vec<f32> = (0..4).map(|l| report.get(&format!("{kv}.layer{l}")).unwrap_or_else(|| panic!("{kv}.layer{l} not checked"))).collect();
        assert!(report.get(&format!("{kv}.layer4")).is_none());
        assert_eq!(layers.iter().cloned().fold(0.0, f32::max), report.get(kv).unwrap(), "{kv}: {layers:?}");
    }
}

/// The f64 model from the same weights: its error against the reference is the reference's
/// own float32 rounding, so it is no larger than the f32 model's by more than our rounding.
#[test]
fn the_f64_model_is_as_close_to_jax_as_rounding_allows() {
    let f32_report = geopredict_policy::golden::run(&golden_dir()).unwrap();
    let f64_report = geopredict_policy::golden::run_as(&golden_dir(), candle_core::DType::F64).unwrap();
    println!("{f64_report}");
    for name in OUTPUTS {
        let (a, b) = (f32_report.lines.iter().find(|l| l.name == name).unwrap(), f64_report.lines.iter().find(|l| l.name == name).unwrap());
        assert!(b.max_abs_err <= a.max_abs_err + a.f32_vs_f64.unwrap(), "{name}: f64 {} vs f32 {}", b.max_abs_err, a.max_abs_err);
        assert!(b.rel_err() < 2e-6, "{name}: f64 relative error {}", b.rel_err());
    }
}

fn jax_sets() -> [PathBuf; 2] {
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../tests/golden");
    [root.join("pi0_mu14"), root.join("pi0_mixed")]
}

/// openpi's JAX pi0 at other dims (tests/golden/*/config.json): `pi0_mu14` is SigLIP mu/14
/// (width 32, depth 1, 2 heads of 16) on the shared set's inputs; `pi0_mixed` is mu/14 at
/// 112 px, an LM of width 96 and an expert of width 48 (4 heads of 32, 2 KV heads), 8-D
/// actions over 10 steps, a 24-token prompt with no padding beside a BOS-only one, the base
/// camera of one example and a wrist camera of the other masked, loss times 0.05 and 0.999.
#[test]
fn jax_sets_at_other_dims_match_within_1e4_and_4e6_relative() {
    for dir in jax_sets() {
        let report = geopredict_policy::golden::run(&dir).unwrap();
        let f64_report = geopredict_policy::golden::run_as(&dir, candle_core::DType::F64).unwrap();
        println!("{}:\n{report}", dir.display());
        for name in OUTPUTS {
            let line = report.lines.iter().find(|l| l.name == name).unwrap_or_else(|| panic!("{name} not checked"));
            assert!(line.max_abs_err <= 1e-4, "{}: {name}: max_abs_err {}", dir.display(), line.max_abs_err);
            // Our own rounding here reaches 2.1e-6 of prefix_out's scale (f32 vs f64).
            assert!(line.rel_err() < 4e-6, "{}: {name}: relative error {}", dir.display(), line.rel_err());
            let f64_line = f64_report.lines.iter().find(|l| l.name == name).unwrap();
            assert!(f64_line.rel_err() < 4e-6, "{}: {name}: f64 relative error {}", dir.display(), f64_line.rel_err());
        }
        assert!(report.all_within(), "{report}");
    }
}

/// With the time embedding's periods rounded as this port did before it followed XLA's
/// linspace (`i / (n-1)` instead of `i * (1/(n-1))`), the 48-wide expert's embedding is off
/// by up to 6e-5 at t = 0.999 and the loss by more than the golden tolerance: the JAX
/// arithmetic is what the mixed set needs, and the set tells the two apart.
#[test]
fn the_mixed_jax_set_needs_jaxs_linspace_rounding() {
    let src = &jax_sets()[1];
    let tmp = tempfile::tempdir().unwrap();
    for f in ["pi0_tiny.safetensors", "pi0_tiny_io.safetensors"] {
        std::os::unix::fs::symlink(src.join(f), tmp.path().join(f)).unwrap();
    }
    let mut config: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(src.join("config.json")).unwrap()).unwrap();
    config["time_posemb"]["periods"] = "f32-div".into();
    std::fs::write(tmp.path().join("config.json"), config.to_string()).unwrap();
    let report = geopredict_policy::golden::run(tmp.path()).unwrap();
    println!("{report}");
    let loss = report.get("loss_elementwise").unwrap();
    assert!(loss > 1e-4, "with i/(n-1) periods loss_elementwise is {loss}");
    assert!(report.get("suffix_embs_t1").unwrap() > 1e-5);
}

/// Golden-style cases of our own, with the model in f64 as the reference (any dims, no JAX
/// needed): SigLIP mu/14 (width 32, depth 1, 2 heads of 16, patch 14), grouped-query
/// attention with head dim 32 at 64 px, and GeoPredict-small's pi0 dims (48 px, patch 8, 2 layers of 128, 8-D actions);
/// each with a masked camera and a padded prompt. The reference is the same model in f64, so
/// this bounds our float32 rounding at each: within the golden tolerance and as small,
/// relative to each output's scale, as on the golden set.
#[test]
fn own_cases_at_other_dims_round_as_little_as_the_golden_set() {
    use geopredict_policy::config::Config;
    let golden = Config::from_file(&golden_dir().join("config.json")).unwrap();
    let mut siglip = golden.clone();
    (siglip.vision.width, siglip.vision.depth, siglip.vision.num_heads, siglip.vision.mlp_dim) = (32, 1, 2, 128);
    let mut gqa = golden.clone();
    (gqa.vision.width, gqa.vision.depth, gqa.vision.num_heads, gqa.vision.mlp_dim, gqa.vision.patch_size, gqa.vision.image_size) = (64, 2, 4, 128, 16, 64);
    for g in [&mut gqa.paligemma_lm, &mut gqa.action_expert] {
        (g.width, g.depth, g.mlp_dim, g.num_heads, g.num_kv_heads, g.head_dim) = (128, 2, 256, 4, 2, 32);
    }
    let mut small = gqa.clone();
    (small.vision.width, small.vision.num_heads, small.vision.mlp_dim, small.vision.patch_size, small.vision.image_size) = (128, 4, 256, 8, 48);
    for g in [&mut small.paligemma_lm, &mut small.action_expert] {
        g.num_kv_heads = 1;
    }
    (small.action_dim, small.max_token_len, small.image_keys) = (8, 24, vec!["base_0_rgb".into(), "left_wrist_0_rgb".into()]);
    for (name, cfg) in [("siglip-32x1-p14", siglip), ("gqa-hd32", gqa), ("small", small)] {
        let report = geopredict_policy::golden::self_check(&cfg, 3).unwrap();
        println!("{name}:\n{report}");
        // One image-token line per camera, 11 others, and K and V of every LM layer.
        assert_eq!(report.lines.len(), cfg.image_keys.len() + 11 + 2 * cfg.paligemma_lm.depth, "{name}");
        for l in &report.lines {
            assert!(l.max_abs_err <= 1e-4, "{name} {}: max_abs_err {}", l.name, l.max_abs_err);
            assert!(l.max_abs_err > 0.0 || l.name.starts_with("suffix_embs"), "{name} {}: f32 and f64 agree exactly: did both run in f32?", l.name);
            assert!(l.rel_err() < 2e-6, "{name} {}: relative error {}", l.name, l.rel_err());
        }
    }
}
