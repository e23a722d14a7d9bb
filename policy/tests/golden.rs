//! The golden check of issue 3: every output of the original JAX pi0 on the tiny config is
//! reproduced within 1e-4 absolute.

use std::path::PathBuf;

fn golden_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../shared/golden/pi0_tiny")
}

#[test]
fn pi0_tiny_matches_jax_within_1e4() {
    let report = geopredict_policy::golden::run(&golden_dir()).unwrap();
    println!("{report}");
    for name in [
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
        "loss_elementwise",
        "loss",
    ] {
        let err = report.get(name).unwrap_or_else(|| panic!("{name} not checked"));
        assert!(err <= 1e-4, "{name}: max_abs_err {err}");
    }
    assert!(report.all_within(), "{report}");
}
