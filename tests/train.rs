//! `geopredict-eval train` end to end: a real recorded episode, a tiny GeoPredict config,
//! resuming equal to an uninterrupted run (weights bit for bit, same losses), the checkpoint
//! evaluated through the harness, and bad input refused with nothing overwritten.

mod common;

use common::{eval, eval_ok, records};
use std::path::Path;

const TINY: &str = r#"
description = "tiny test config"
seed = 3
steps = 4
batch_size = 4
save_every = 2

[data]
protocol = "openpi"
init_states = "all"
depth_size = 16
depth_steps = [0, 5]

[optim]
[optim.schedule]
warmup_steps = 1
peak_lr = 1e-3
decay_steps = 4
end_lr = 1e-4

[model]
action_dim = 8
action_horizon = 10
max_token_len = 20
num_denoising_steps = 2
image_keys = ["base_0_rgb", "left_wrist_0_rgb"]
[model.vision]
width = 32
depth = 1
num_heads = 2
mlp_dim = 64
patch_size = 8
image_size = 16
[model.paligemma_lm]
width = 32
depth = 1
mlp_dim = 64
num_heads = 2
num_kv_heads = 1
head_dim = 16
vocab_size = 0
[model.action_expert]
width = 32
depth = 1
mlp_dim = 64
num_heads = 2
num_kv_heads = 1
head_dim = 16
[model.geopredict]
history_len = 2
track_hidden = 16
workspace_min = [-0.8, -0.8, -0.05]
voxel_size = 0.4
decoder_dim = 8
gaussians_per_voxel = 2
refine_gaussians = 2
"#;

fn train(config: &Path, data: &Path, out: &Path, extra: &[&str]) -> std::process::Output {
    let mut args = vec!["train", "--config", config.to_str().unwrap(), "--data", data.to_str().unwrap(), "--out", out.to_str().unwrap()];
    args.extend_from_slice(extra);
    eval(&args)
}

fn ds_steps(data: &Path) -> usize {
    let info: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(data.join("dataset.json")).unwrap()).unwrap();
    info["episodes"][0]["steps"].as_u64().unwrap() as usize
}

/// losses.csv without the columns that measure time.
fn losses(dir: &Path) -> Vec<String> {
    let text = std::fs::read_to_string(dir.join("losses.csv")).unwrap();
    text.lines().map(|l| l.split(',').take(7).collect::<Vec<_>>().join(",")).collect()
}

#[test]
fn trains_resumes_bit_for_bit_and_the_checkpoint_evaluates() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("data");
    eval_ok(&["record", "--suite", "libero-object", "--tasks", "0", "--episodes", "1", "--image-size", "64", "--rerun", "off", "--out", data.to_str().unwrap()]);
    let config = tmp.path().join("tiny.toml");
    std::fs::write(&config, TINY).unwrap();

    // Interrupted after 2 steps, then resumed to the config's 4 ...
    let resumed = tmp.path().join("resumed");
    let out = train(&config, &data, &resumed, &["--steps", "2"]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let first: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(resumed.join("train.json")).unwrap()).unwrap();
    assert_eq!(first["step"], 2);
    let out = train(&config, &data, &resumed, &[]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    // ... equals 4 steps in one go.
    let straight = tmp.path().join("straight");
    let out = train(&config, &data, &straight, &[]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let read = |d: &Path, f: &str| std::fs::read(d.join(f)).unwrap();
    assert!(read(&resumed, "model.safetensors") == read(&straight, "model.safetensors"), "resumed weights differ from the uninterrupted run");
    assert!(read(&resumed, "train_state.safetensors") == read(&straight, "train_state.safetensors"), "optimiser state differs");
    let l = losses(&straight);
    assert_eq!(l.len(), 5, "header + 4 steps: {l:?}");
    assert_eq!(losses(&resumed), l);
    // Every loss is live: action, track and depth (the recorded depth is in the workspace).
    let row: Vec<f32> = l[1].split(',').map(|x| x.parse().unwrap()).collect();
    assert!(row[3] > 0.0 && row[4] > 0.0 && row[5] > 0.0, "{l:?}");
    for f in ["config.json", "norm_stats.json", "tokenizer.model", "train.toml", "model_card.md"] {
        assert!(straight.join(f).exists(), "{f}");
    }
    assert_eq!(&read(&straight, "losses.png")[..8], b"\x89PNG\r\n\x1a\n");
    let ns: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(straight.join("norm_stats.json")).unwrap()).unwrap();
    assert_eq!(ns["norm_stats"]["actions"]["mean"].as_array().unwrap().len(), 7);

    // The same batches as two shards on two threads: the first step's losses (same weights,
    // same samples) equal the whole batch's to rounding, and the run says where its time went.
    // It also keeps the step-2 checkpoint as its own folder (keep_every).
    let sharded_config = tmp.path().join("tiny-shards.toml");
    std::fs::write(&sharded_config, TINY.replace("batch_size = 4\n", "batch_size = 4\nshards = 2\nkeep_every = 2\n")).unwrap();
    let sharded = tmp.path().join("sharded");
    let out = train(&sharded_config, &data, &sharded, &["--steps", "2"]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    assert!(String::from_utf8_lossy(&out.stderr).contains("(2 shard(s)"), "{}", String::from_utf8_lossy(&out.stderr));
    let whole: Vec<f64> = l[1].split(',').map(|x| x.parse().unwrap()).collect();
    let split: Vec<f64> = losses(&sharded)[1].split(',').map(|x| x.parse().unwrap()).collect();
    for i in 2..7 {
        assert!((whole[i] - split[i]).abs() <= 1e-5 * whole[i].abs().max(1e-3), "column {i}: whole batch {whole:?}, shards {split:?}");
    }
    let rec: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(sharded.join("train.json")).unwrap()).unwrap();
    assert!(rec["phase_seconds"]["backward"].as_f64().unwrap() > 0.0, "{rec}");
    assert!(read(&sharded.join("step-2"), "model.safetensors") == read(&sharded, "model.safetensors"), "step-2/ is not the step-2 checkpoint");
    for f in ["config.json", "norm_stats.json", "tokenizer.model"] {
        assert!(sharded.join("step-2").join(f).exists(), "step-2/{f}");
    }
    std::fs::write(&sharded_config, TINY.replace("batch_size = 4\n", "batch_size = 4\nshards = 5\n")).unwrap();
    let out = train(&sharded_config, &data, &tmp.path().join("too-many"), &[]);
    assert!(!out.status.success() && String::from_utf8_lossy(&out.stderr).contains("shards = 5 must be between 1 and batch_size (4)"), "{}", String::from_utf8_lossy(&out.stderr));
    assert!(!tmp.path().join("too-many").exists(), "a refused config wrote its output folder");

    // The checkpoint is a policy the harness evaluates.
    let run = tmp.path().join("run");
    eval_ok(&[
        "--suite", "libero-object", "--tasks", "0", "--trials", "1", "--max-steps", "10", "--rerun", "off",
        "--policy", "geopredict", "--checkpoint", straight.to_str().unwrap(), "--out", run.to_str().unwrap(),
    ]);
    let rec = &records(&run)[0];
    assert_eq!(rec["policy"].as_str().unwrap().split(':').next(), Some("geopredict"), "{rec}");
    assert_eq!(rec["steps"], 10);

    // Replay: the checkpoint's open-loop actions on the recorded episode, every step once.
    let csv = tmp.path().join("replay.csv");
    let out = eval(&["replay", "--checkpoint", straight.to_str().unwrap(), "--data", data.to_str().unwrap(), "--csv", csv.to_str().unwrap()]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    assert!(String::from_utf8_lossy(&out.stdout).starts_with("replay: 1 episodes"), "{}", String::from_utf8_lossy(&out.stdout));
    let rows = |p: &Path| -> Vec<Vec<f64>> {
        std::fs::read_to_string(p).unwrap().lines().skip(1).map(|l| l.split(',').skip(2).map(|v| v.parse().unwrap()).collect()).collect()
    };
    let steps = ds_steps(&data);
    let trained = rows(&csv);
    assert_eq!(trained.iter().map(|r| r[0] as usize).collect::<Vec<_>>(), (0..steps).collect::<Vec<_>>());
    // The zero policy predicts 0 and an open gripper: its error is the labels' own size.
    let out = eval(&["replay", "--policy", "zero", "--data", data.to_str().unwrap(), "--csv", csv.to_str().unwrap()]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let zero = rows(&csv);
    for (a, b) in trained.iter().zip(&zero) {
        assert_eq!(a[8..], b[8..], "labels are the recorded ones whatever the policy");
        assert_eq!(b[1..8], [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0]);
    }
    let mean_abs_x = zero.iter().map(|r| r[8].abs()).sum::<f64>() / steps as f64;
    let printed: f64 = String::from_utf8_lossy(&out.stdout).split('[').nth(1).unwrap().split(',').next().unwrap().parse().unwrap();
    assert!((printed - mean_abs_x).abs() < 1e-3, "{printed} vs {mean_abs_x}");
    let out = eval(&["replay", "--policy", "zero", "--data", data.to_str().unwrap(), "--init", "7"]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && err.contains("no episodes with init states 7") && err.lines().count() == 1, "{err}");

    // Bad input: another config into a checkpoint, a folder that is not one, a broken config.
    let before = read(&straight, "model.safetensors");
    let other = tmp.path().join("other.toml");
    std::fs::write(&other, TINY.replace("seed = 3", "seed = 4")).unwrap();
    let out = train(&other, &data, &straight, &[]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && err.contains("another config"), "{err}");
    assert_eq!(read(&straight, "model.safetensors"), before, "the refused run changed the checkpoint");
    let out = train(&config, &data, &data, &[]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && err.contains("not a training checkpoint"), "{err}");
    assert!(!data.join("model.safetensors").exists());
    std::fs::write(&other, "seed = \"x\"").unwrap();
    let out = train(&other, &data, &tmp.path().join("new"), &[]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && err.contains("not a valid training config") && err.lines().count() == 1, "{err}");
    assert!(!tmp.path().join("new").exists());
}

/// scripts/ablation.sh's table: each column pooled over its seeds and paired episode by episode
/// with the full column, on records written here (three columns, two seeds, ten init states).
#[test]
fn the_ablation_table_pools_seeds_and_pairs_each_column_with_the_full_model() {
    let tmp = tempfile::tempdir().unwrap();
    let write = |column: &str, folder: &str, seed: u64, successes: &[u64]| {
        let dir = tmp.path().join(column).join(folder);
        std::fs::create_dir_all(&dir).unwrap();
        let lines: Vec<String> = (40..50)
            .map(|i| format!(r#"{{"suite":"libero-object","task_index":0,"init_state_index":{i},"seed":{seed},"success":{}}}"#, successes.contains(&i)))
            .collect();
        std::fs::write(dir.join("episodes.jsonl"), lines.join("\n") + "\n").unwrap();
    };
    // full: 4 + 6 of 20; pi0: 1 + 1, both also full's; history: 5 + 6, 3 of them not full's.
    write("full", "eval", 7, &[40, 43, 45, 47]);
    write("full", "eval-seed8", 8, &[41, 43, 46, 47, 48, 49]);
    write("pi0", "eval", 7, &[47]);
    write("pi0", "eval-seed8", 8, &[43]);
    write("history", "eval", 7, &[40, 41, 42, 43, 45]);
    write("history", "eval-seed8", 8, &[40, 41, 43, 46, 47, 48]);
    let env = geopredict_envs::pyenv::ensure(geopredict_envs::pyenv::Stack::Reference).unwrap();
    let script = geopredict_envs::pyenv::project_root().join("envs/python/tools/ablation_table.py");
    let out = std::process::Command::new(env.python()).arg(&script).arg(tmp.path()).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let table = String::from_utf8(out.stdout).unwrap();
    let row = |label: &str| table.lines().find(|l| l.starts_with(&format!("| {label} |"))).unwrap_or_else(|| panic!("{label}: {table}")).to_string();
    // Wilson 95 % of 2/20 is 2.8-30.1 %; McNemar with 0 against 8 discordant pairs: p = 2/2^8.
    assert_eq!(
        row("pi0"),
        "| pi0 | 1 / 10 (seed 7) | 2 / 20 (seeds 7-8) | 10.0 | 2.8-30.1 | 0 / 8, p = 0.0078 (20 episodes) | 42.3 | - |"
    );
    // history: 3 episodes only it succeeds at (41, 42 at seed 7; 40 at 8), 2 only full (47; 49): p = 1.
    assert!(row("+ history track").contains("| 11 / 20 (seeds 7-8) | 55.0 | 34.2-74.2 | 3 / 2, p = 1 (20 episodes) |"), "{table}");
    assert!(row("tracks + depth (G^total, refinement)").contains("| 4 / 10 (seed 7) | 10 / 20 (seeds 7-8) | 50.0 |"), "{table}");
    assert!(row("+ future track").contains("not run"), "{table}");

    // A seed's episodes twice (a run copied under two folders) is refused, not counted twice.
    write("pi0", "eval-seed8-again", 8, &[43]);
    let out = std::process::Command::new(env.python()).arg(&script).arg(tmp.path()).output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && err.contains("repeats episode") && err.trim_end().lines().count() == 1, "{err}");
}
