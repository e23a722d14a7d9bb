//! The Rust pi0 through the binary: the golden check command, and a closed-loop LIBERO
//! episode driven by the golden (untrained) weights.

mod common;

use std::path::PathBuf;

use common::{eval, eval_ok, records};

fn golden_dir() -> PathBuf {
    geopredict_envs::pyenv::project_root().join("../shared/golden/pi0_tiny")
}

#[test]
fn policy_golden_passes_on_pi0_tiny_and_fails_cleanly_without_weights() {
    let out = eval_ok(&["policy", "golden", golden_dir().to_str().unwrap()]);
    let stdout = String::from_utf8(out.stdout).unwrap();
    let lines: Vec<&str> = stdout.lines().collect();
    assert!(lines.iter().any(|l| l.starts_with("sampled_actions ") && l.contains("max_abs_err=")), "{stdout}");
    let last = lines.last().unwrap();
    let n = lines.len() - 1;
    assert_eq!(*last, format!("golden: {n} of {n} outputs within 1e-4"));

    // A golden folder without its weights: one error line, non-zero exit.
    let tmp = tempfile::tempdir().unwrap();
    for f in ["config.json", "pi0_tiny_io.safetensors"] {
        std::os::unix::fs::symlink(golden_dir().join(f), tmp.path().join(f)).unwrap();
    }
    let out = eval(&["policy", "golden", tmp.path().to_str().unwrap()]);
    assert_eq!(out.status.code(), Some(1));
    let err = String::from_utf8(out.stderr).unwrap();
    assert!(err.starts_with("error: ") && err.trim_end().lines().count() == 1, "{err}");
}

#[test]
fn pi0_drives_a_closed_loop_libero_episode() {
    let tmp = tempfile::tempdir().unwrap();
    let golden = golden_dir();
    let golden = golden.to_str().unwrap();
    let common_args = ["--suite", "libero-object", "--tasks", "0", "--trials", "1", "--workers", "1", "--max-steps", "10"];

    // Without a tokenizer the run is refused before anything is written.
    let refused_dir = tmp.path().join("refused");
    let mut args = common_args.to_vec();
    args.extend(["--policy", "pi0", "--checkpoint", golden, "--out", refused_dir.to_str().unwrap()]);
    let out = eval(&args);
    assert_eq!(out.status.code(), Some(1));
    assert!(String::from_utf8(out.stderr).unwrap().contains("--tokenizer"));
    assert!(!refused_dir.exists());

    // The golden dims have a 1024-entry vocabulary: a small SentencePiece model fits it.
    let tok = tmp.path().join("tokenizer.model");
    std::fs::write(&tok, geopredict_policy::io::tokenizer::fixture::tiny_model_bytes()).unwrap();
    let pi0_dir = tmp.path().join("pi0");
    let mut args = common_args.to_vec();
    args.extend(["--policy", "pi0", "--checkpoint", golden, "--tokenizer", tok.to_str().unwrap()]);
    let unnormalised = tmp.path().join("unnormalised");
    let mut refused = args.clone();
    refused.extend(["--out", unnormalised.to_str().unwrap()]);
    let out = eval(&refused);
    assert_eq!(out.status.code(), Some(1));
    assert!(String::from_utf8(out.stderr).unwrap().contains("has no norm stats"), "the golden weights have no stats");
    assert!(!unnormalised.exists());
    // The golden test weights have no norm stats: run them as they are, on purpose.
    args.extend(["--no-normalize", "--out", pi0_dir.to_str().unwrap()]);
    eval_ok(&args);
    let rec = &records(&pi0_dir)[0];
    assert_eq!(rec["steps"], 10);
    assert!(rec["policy"].as_str().unwrap().starts_with("pi0:"), "{rec}");
    let run_json = |dir: &std::path::Path| -> serde_json::Value { serde_json::from_str(&std::fs::read_to_string(dir.join("run.json")).unwrap()).unwrap() };
    assert_eq!(run_json(&pi0_dir)["checkpoint_layout"], "geopredict");

    // The same weights as openpi's PyTorch conversion lays them out (its 5-key config.json,
    // the stats under assets/<asset id>/) evaluate as they are, stamped with that layout.
    let openpi = tmp.path().join("openpi-ckpt");
    std::fs::create_dir_all(openpi.join("assets/physical-intelligence/libero")).unwrap();
    std::fs::copy(golden_dir().join("pi0_tiny.safetensors"), openpi.join("model.safetensors")).unwrap();
    let cfg = serde_json::json!({"action_dim": 32, "action_horizon": 50, "paligemma_variant": "dummy", "action_expert_variant": "dummy", "precision": "float32"});
    std::fs::write(openpi.join("config.json"), cfg.to_string()).unwrap();
    let unit = serde_json::json!({"mean": vec![0.0; 32], "std": vec![1.0; 32]});
    std::fs::write(openpi.join("assets/physical-intelligence/libero/norm_stats.json"), serde_json::json!({"norm_stats": {"state": unit, "actions": unit}}).to_string()).unwrap();
    let openpi_run = tmp.path().join("openpi-run");
    let mut args = common_args.to_vec();
    args.extend(["--policy", "pi0", "--checkpoint", openpi.to_str().unwrap(), "--tokenizer", tok.to_str().unwrap(), "--out", openpi_run.to_str().unwrap()]);
    eval_ok(&args);
    let info = run_json(&openpi_run);
    assert_eq!(info["checkpoint_layout"], "openpi-pytorch");
    assert_ne!(info["checkpoint_hash"], run_json(&pi0_dir)["checkpoint_hash"], "the stats file is part of its identity");
    assert_eq!(records(&openpi_run)[0]["steps"], 10);

    // A lerobot folder whose cameras are named as its dataset's: the protocol feeds none of
    // them, so every image would be masked. Refused before anything is written.
    let lerobot = tmp.path().join("lerobot-ckpt");
    std::fs::create_dir_all(&lerobot).unwrap();
    std::fs::copy(golden_dir().join("pi0_tiny.safetensors"), lerobot.join("model.safetensors")).unwrap();
    let image = serde_json::json!({"type": "VISUAL", "shape": [3, 256, 256]});
    let cfg = serde_json::json!({"type": "pi0", "paligemma_variant": "dummy", "action_expert_variant": "dummy", "chunk_size": 50, "max_action_dim": 32,
        "input_features": {"observation.images.image": image, "observation.images.wrist_image": image}});
    std::fs::write(lerobot.join("config.json"), cfg.to_string()).unwrap();
    let refused = tmp.path().join("lerobot-run");
    let mut args = common_args.to_vec();
    args.extend(["--policy", "pi0", "--checkpoint", lerobot.to_str().unwrap(), "--tokenizer", tok.to_str().unwrap(), "--no-normalize", "--out", refused.to_str().unwrap()]);
    let out = eval(&args);
    assert_eq!(out.status.code(), Some(1));
    let err = String::from_utf8(out.stderr).unwrap();
    assert!(err.contains("reads cameras image, wrist_image but protocol openpi feeds base_0_rgb, left_wrist_0_rgb"), "{err}");
    assert!(!refused.exists());

    // Its actions moved the arm away from where the zero policy leaves it.
    let zero_dir = tmp.path().join("zero");
    let mut args = common_args.to_vec();
    args.extend(["--out", zero_dir.to_str().unwrap()]);
    eval_ok(&args);
    let (a, b) = (&rec["final_eef_pos"], &records(&zero_dir)[0]["final_eef_pos"]);
    let moved: f64 = (0..3).map(|i| (a[i].as_f64().unwrap() - b[i].as_f64().unwrap()).powi(2)).sum::<f64>().sqrt();
    assert!(moved > 1e-3, "pi0 moved the end effector {moved} m from the zero policy's");
}

#[test]
fn geopredict_checkpoint_drives_libero_and_records_its_predictions() {
    let tmp = tempfile::tempdir().unwrap();
    let golden = golden_dir();
    let golden = golden.to_str().unwrap();
    let geo_dir = tmp.path().join("geopredict_tiny");
    let geo = geo_dir.to_str().unwrap();
    eval_ok(&["policy", "init-geopredict", golden, geo, "--seed", "3"]);
    let cfg: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(geo_dir.join("config.json")).unwrap()).unwrap();
    assert_eq!(cfg["geopredict"]["voxel_size"], 0.04);
    assert_eq!(cfg["vision"]["width"], 192, "the pi0 config is kept");

    // An existing output folder is refused and left as it was.
    let before = std::fs::metadata(geo_dir.join("model.safetensors")).unwrap().modified().unwrap();
    let out = eval(&["policy", "init-geopredict", golden, geo]);
    assert_eq!(out.status.code(), Some(1));
    let err = String::from_utf8(out.stderr).unwrap();
    assert!(err.contains("already exists") && err.trim_end().lines().count() == 1, "{err}");
    assert_eq!(std::fs::metadata(geo_dir.join("model.safetensors")).unwrap().modified().unwrap(), before);

    let tok = tmp.path().join("tokenizer.model");
    std::fs::write(&tok, geopredict_policy::io::tokenizer::fixture::tiny_model_bytes()).unwrap();
    let tok = tok.to_str().unwrap();
    let common_args = ["--suite", "libero-object", "--tasks", "0", "--trials", "1", "--workers", "1", "--max-steps", "10", "--tokenizer", tok, "--no-normalize"];

    // Each checkpoint kind is refused under the other policy name, before anything is written.
    for (policy, ckpt, says) in [("pi0", geo, "use --policy geopredict"), ("geopredict", golden, "no `geopredict` section")] {
        let dir = tmp.path().join(format!("refused_{policy}"));
        let mut args = common_args.to_vec();
        args.extend(["--policy", policy, "--checkpoint", ckpt, "--out", dir.to_str().unwrap()]);
        let out = eval(&args);
        assert_eq!(out.status.code(), Some(1));
        assert!(String::from_utf8(out.stderr).unwrap().contains(says));
        assert!(!dir.exists());
    }

    let run = tmp.path().join("run");
    let mut args = common_args.to_vec();
    args.extend(["--policy", "geopredict", "--checkpoint", geo, "--rerun", "all", "--predicted-depth", "--out", run.to_str().unwrap()]);
    eval_ok(&args);
    let rec = &records(&run)[0];
    assert_eq!(rec["steps"], 10);
    assert!(rec["policy"].as_str().unwrap().starts_with("geopredict:"), "{rec}");
    let rrd = run.join("recordings/libero-object_task00_init00.rrd");
    let printed = std::process::Command::new(common::rerun_cli()).args(["rrd", "print", "-v", rrd.to_str().unwrap()]).output().unwrap();
    assert!(printed.status.success());
    let printed = String::from_utf8_lossy(&printed.stdout);
    for column in [
        "/world/predictions/tracks@LineStrips3D:",
        "/world/cameras/agentview/image/predicted_depth@DepthImage:",
        "/predictions/depth_error/agentview@DepthImage:",
    ] {
        assert!(printed.contains(column), "{column} in the recording");
    }
}

#[test]
fn pi0_with_sampling_noise_gives_the_same_records_on_one_or_two_workers() {
    // Two workers batch two observations into one policy call, one worker never does: the
    // noise is seeded per episode and replan, and a batch row must not depend on its batch.
    let tmp = tempfile::tempdir().unwrap();
    let golden = golden_dir();
    let tok = tmp.path().join("tokenizer.model");
    std::fs::write(&tok, geopredict_policy::io::tokenizer::fixture::tiny_model_bytes()).unwrap();
    let run = |workers: &str| {
        let out = tmp.path().join(format!("w{workers}"));
        let args = ["--suite", "libero-object", "--tasks", "0", "--trials", "2", "--workers", workers, "--max-steps", "10"];
        let mut args = args.to_vec();
        args.extend(["--policy", "pi0", "--checkpoint", golden.to_str().unwrap(), "--tokenizer", tok.to_str().unwrap(), "--no-normalize"]);
        args.extend(["--rerun", "off", "--out", out.to_str().unwrap()]);
        eval_ok(&args);
        let mut recs = records(&out);
        recs.sort_by_key(|r| r["init_state_index"].as_u64());
        recs.iter().map(|r| common::without_timing(r)).collect::<Vec<_>>()
    };
    let (one, two) = (run("1"), run("2"));
    assert_eq!(one.len(), 2);
    assert_eq!(one, two);
    assert_ne!(one[0]["final_eef_pos"], one[1]["final_eef_pos"]);
}
