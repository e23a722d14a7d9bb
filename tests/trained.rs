//! The shipped checkpoint through the README's main command (`scripts/eval.sh` with no
//! arguments, whose default arguments this test reads from the script): it loads, runs the
//! held-out init states of every task it names in closed loop (with the default's sampler,
//! `--noise-scale 0`), and succeeds at least once on each task.

mod common;

use common::{eval_ok, records};

/// `default_args=(...)` of scripts/eval.sh.
fn readme_default_args() -> Vec<String> {
    let script = std::fs::read_to_string(geopredict_envs::pyenv::project_root().join("scripts/eval.sh")).unwrap();
    let line = script.lines().find_map(|l| l.strip_prefix("default_args=(")).expect("default_args in scripts/eval.sh");
    line.trim_end_matches(')').split_whitespace().map(str::to_string).collect()
}

#[test]
fn the_shipped_checkpoint_succeeds_on_held_out_init_states() {
    // No --policy in the script: the run is the shipped default's, and it must know the
    // suite, not one task: at least one success on each task's two held-out init states.
    let args = readme_default_args();
    assert!(!args.iter().any(|a| a == "--policy"), "the main command names its own policy: {args:?}");
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("run");
    let mut full: Vec<&str> = args.iter().map(String::as_str).collect();
    full.extend(["--rerun", "off", "--out", out.to_str().unwrap()]);
    eval_ok(&full);
    let run: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(out.join("run.json")).unwrap()).unwrap();
    let default = geopredict_harness::run::spec::DefaultPolicy::load().unwrap();
    assert!(run["checkpoint_dir"].as_str().unwrap().ends_with(&default.checkpoint), "{run}");
    let recs = records(&out);
    let tasks: std::collections::BTreeSet<u64> = recs.iter().map(|r| r["task_index"].as_u64().unwrap()).collect();
    assert!(tasks.len() >= 2, "the main command runs {tasks:?}: at least two tasks");
    for r in &recs {
        assert!(r["init_state_index"].as_u64().unwrap() >= 40, "held-out init states only: {r}");
    }
    for t in tasks {
        let (wins, runs) = recs.iter().filter(|r| r["task_index"] == t).fold((0, 0), |(w, n), r| (w + (r["success"] == true) as usize, n + 1));
        assert!(wins >= 1, "the shipped checkpoint succeeded on 0 of task {t}'s {runs} held-out episodes");
    }
}

#[test]
fn a_run_without_policy_evaluates_the_shipped_default_and_says_what_it_was_trained_on() {
    // The user's own command, on a suite the default was not trained on: it runs the shipped
    // checkpoint (not silently the zero policy), and the table says what that policy knows.
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("run");
    let o = eval_ok(&["--suite", "libero-long", "--tasks", "0", "--trials", "1", "--max-steps", "5", "--rerun", "off", "--out", out.to_str().unwrap()]);
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(stderr.contains("no --policy: evaluating the shipped default"), "{stderr}");
    let default: toml::Table = toml::from_str(&std::fs::read_to_string(geopredict_envs::pyenv::project_root().join("tasks/default_policy.toml")).unwrap()).unwrap();
    let shipped = default["checkpoint"].as_str().unwrap();
    let run: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(out.join("run.json")).unwrap()).unwrap();
    assert!(run["checkpoint_dir"].as_str().unwrap().ends_with(shipped), "{run}");
    assert!(run["policy"].as_str().unwrap().starts_with("geopredict"), "{run}");
    assert!(run["policy"].as_str().unwrap().ends_with("@noise_scale=0"), "the default's sampler setting: {run}");
    let trained = run["trained_on"].as_str().unwrap();
    assert!(trained.starts_with("libero-object tasks 0-9 (") && trained.contains("init states 0-19"), "{trained}");
    let md = std::fs::read_to_string(out.join("summary.md")).unwrap();
    assert!(md.contains(&format!("- policy trained on: {trained}")), "{md}");
    assert_eq!(records(&out)[0]["steps"], 5);
}

#[test]
fn the_instruction_reaches_the_shipped_default() {
    // Same images, state and keypoints; only the prompt differs (two LIBERO-object tasks, one
    // scene): the deterministic sampler's chunk must move with it, and not with a repeat.
    use geopredict_policy::{PolicyImage, PolicyObservation};
    let default = geopredict_harness::run::spec::DefaultPolicy::load().unwrap();
    let mut policy = geopredict_harness::policies::load_policy(&default.policy, Some(&default.checkpoint()), None, false, false, 0.0).unwrap();
    let image = |key: &str, seed: u32| PolicyImage {
        key: key.into(),
        height: 224,
        width: 224,
        rgb: (0..224 * 224 * 3u32).map(|i| (i.wrapping_mul(2_654_435_761).wrapping_add(seed) >> 24) as u8).collect(),
    };
    let obs = |prompt: &str| PolicyObservation {
        images: vec![image("base_0_rgb", 1), image("left_wrist_0_rgb", 2)],
        state: vec![-0.05, 0.0, 1.15, 3.1, 0.0, 0.0, 0.04, -0.04],
        prompt: prompt.into(),
        keypoints: (0..8).map(|k| [-0.6, 0.0, 0.9 + 0.05 * k as f32]).collect(),
        keypoint_history: Vec::new(),
        cameras: Vec::new(),
        noise_seed: 0,
    };
    let own = obs("pick up the alphabet soup and place it in the basket");
    let other = obs("pick up the cream cheese and place it in the basket");
    let out = policy.infer(&[own.clone(), other, own]).unwrap();
    let diff = |a: &[Vec<f32>], b: &[Vec<f32>]| a.iter().flatten().zip(b.iter().flatten()).map(|(x, y)| (x - y).abs()).fold(0f32, f32::max);
    assert_eq!(diff(&out[0].actions, &out[2].actions), 0.0, "the same observation twice gave two chunks");
    let moved = diff(&out[0].actions, &out[1].actions);
    assert!(moved > 1e-3, "another task's instruction moved the chunk by only {moved}");
}

#[test]
fn instruction_shift_prompts_each_scene_with_another_tasks_instruction() {
    // Through the workers: task 0's scene prompted with task 1's words (its cream cheese is in
    // task 0's scene). The record says which words ran and whether their goal was reached,
    // the deterministic default's trajectory moves with them, and a folder of own-instruction
    // episodes refuses shifted ones.
    let tmp = tempfile::tempdir().unwrap();
    let (own, shifted) = (tmp.path().join("own"), tmp.path().join("shifted"));
    let base = ["--suite", "libero-object", "--tasks", "0", "--first-trial", "40", "--trials", "1", "--max-steps", "10", "--workers", "1", "--rerun", "off"];
    eval_ok(&[&base[..], &["--out", own.to_str().unwrap()]].concat());
    eval_ok(&[&base[..], &["--instruction-shift", "1", "--out", shifted.to_str().unwrap()]].concat());
    let (a, b) = (&records(&own)[0], &records(&shifted)[0]);
    assert_eq!(a["instruction"], "pick up the alphabet soup and place it in the basket", "{a}");
    assert!(a.get("instruction_task").is_none() && a.get("instruction_goal_reached").is_none(), "{a}");
    assert_eq!(b["instruction"], "pick up the cream cheese and place it in the basket", "{b}");
    assert_eq!((b["instruction_task"].as_u64(), b["task_index"].as_u64()), (Some(1), Some(0)), "{b}");
    // Checked in the scene after every policy call; 10 steps cannot carry the cheese to the basket.
    assert_eq!(b["instruction_goal_reached"], false, "{b}");
    assert_ne!(a["final_eef_pos"], b["final_eef_pos"], "another task's instruction left the trajectory where it was");
    let md = std::fs::read_to_string(shifted.join("summary.md")).unwrap();
    assert!(md.contains("- instructions: shifted by 1") && md.contains("| 0 / 1 |"), "{md}");

    let mixed = common::eval(&[&base[..], &["--instruction-shift", "1", "--out", own.to_str().unwrap()]].concat());
    let stderr = String::from_utf8_lossy(&mixed.stderr);
    assert!(!mixed.status.success() && stderr.contains("instructions"), "{stderr}");
    assert_eq!(records(&own).len(), 1, "the refused run touched the folder");
    // A shift of the suite's whole length is every task's own instruction: refused, not run.
    let whole = common::eval(&[&base[..], &["--instruction-shift", "10", "--out", tmp.path().join("whole").to_str().unwrap()]].concat());
    let stderr = String::from_utf8_lossy(&whole.stderr);
    assert!(!whole.status.success() && stderr.contains("use 1..9"), "{stderr}");
    assert!(!tmp.path().join("whole").exists());
}
