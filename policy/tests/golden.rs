//! The golden check of issue 3: every output of the original JAX pi0 on the tiny config is
//! reproduced within 1e-4 absolute; and, since the time embedding is computed in float32 as
//! JAX does, within 2e-6 of each output's scale; the same model in f64 is as close, so what
//! is left is float32 rounding on both sides.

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

/// Golden-style cases of our own at dims no JAX set here covers: the second JAX set's SigLIP
/// variant (width 32, depth 1, 2 heads of 16, patch 14), grouped-query attention with head
/// dim 32, and GeoPredict-small's pi0 dims (48 px, patch 8, 2 layers of 128, 8-D actions);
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
