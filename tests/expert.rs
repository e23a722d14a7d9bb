//! The privileged scripted expert, closed loop through the binary, and the datasets `record`
//! makes with it: real LIBERO workers, short runs (1-2 init states).

mod common;

use std::path::Path;

use common::{eval, eval_ok, python_tool, records, rerun_cli, without_timing};
use geopredict_harness::dataset::{self, Episode};
use serde_json::Value;

fn expert_run(out: &Path, suite: &str, extra: &[&str]) -> Vec<Value> {
    let mut args = vec!["--suite", suite, "--tasks", "0", "--policy", "expert", "--out", out.to_str().unwrap()];
    args.extend_from_slice(extra);
    eval_ok(&args);
    records(out)
}

#[test]
fn expert_solves_a_libero_object_and_a_libero_spatial_task_closed_loop() {
    let tmp = tempfile::tempdir().unwrap();
    for (suite, max_steps) in [("libero-object", 280), ("libero-spatial", 220)] {
        let recs = expert_run(&tmp.path().join(suite), suite, &["--trials", "2", "--no-render", "--rerun", "off"]);
        assert_eq!(recs.len(), 2, "{suite}");
        for r in &recs {
            // Success is the env's own `done`, which ends the episode before the step limit.
            assert_eq!(r["success"], true, "{suite}: {r}");
            assert!(r["steps"].as_u64().unwrap() < max_steps, "{suite}: {r}");
            assert!(r["policy"].as_str().unwrap().starts_with("expert:"), "{r}");
        }
        let csv = std::fs::read_to_string(tmp.path().join(suite).join("summary.csv")).unwrap();
        let row = csv.lines().find(|l| l.starts_with(&format!("task,{suite},0,"))).unwrap();
        assert!(row.contains(",2,2,0,100.0,"), "2 of 2, no infra failure, in the table: {row}");
    }
}

#[test]
fn cone_expert_solves_the_task_on_its_own_path() {
    // --expert-cone replaces approach-then-descend by one funnel onto the grasp point: another
    // trajectory (other step counts), the same successes, and its own policy id on records.
    let tmp = tempfile::tempdir().unwrap();
    let phased_flags = ["--trials", "2", "--no-render", "--rerun", "off", "--expert-gain", "0.3"];
    let phased = expert_run(&tmp.path().join("phased"), "libero-object", &phased_flags);
    let cone = expert_run(&tmp.path().join("cone"), "libero-object", &[&phased_flags[..], &["--expert-cone"]].concat());
    assert_eq!(cone.len(), 2);
    for r in &cone {
        assert_eq!(r["success"], true, "{r}");
        assert!(r["policy"].as_str().unwrap().ends_with(":gain=0.3:cone"), "{r}");
    }
    let steps = |recs: &[Value]| recs.iter().map(|r| r["steps"].as_u64().unwrap()).collect::<Vec<_>>();
    assert_ne!(steps(&phased), steps(&cone), "the cone takes its own path");
}

#[test]
fn rendering_does_not_change_what_the_expert_does() {
    // The render-free runs measure the expert; with the protocol's cameras on, the same
    // episode takes the same steps to the same end.
    let tmp = tempfile::tempdir().unwrap();
    let plain = expert_run(&tmp.path().join("plain"), "libero-spatial", &["--trials", "1", "--no-render", "--rerun", "off"]);
    let rendered = expert_run(&tmp.path().join("rendered"), "libero-spatial", &["--trials", "1", "--fast-render", "--rerun", "all"]);
    let strip = |r: &Value| {
        let mut r = without_timing(r);
        r.as_object_mut().unwrap().remove("protocol_hash");
        r.as_object_mut().unwrap().remove("frames_rendered");
        r
    };
    // Records equal to the final MuJoCo state's hash: cameras never touch the physics.
    assert_eq!(strip(&plain[0]), strip(&rendered[0]));
    assert_eq!((plain[0]["frames_rendered"].as_u64(), rendered[0]["frames_rendered"].as_u64().is_some_and(|n| n > 0)), (Some(0), true));
    assert_ne!(plain[0]["protocol_hash"], rendered[0]["protocol_hash"], "--no-render is stamped on results");

    // The expert's episode is in Rerun like any policy's, with the plan phase of every step.
    let rrd = tmp.path().join("rendered/recordings/libero-spatial_task00_init00.rrd");
    let out = std::process::Command::new(rerun_cli()).args(["rrd", "print", "-v", rrd.to_str().unwrap()]).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let printed = String::from_utf8_lossy(&out.stdout);
    for column in ["/expert/phase@TextLog:", "/world/cameras/agentview/image/depth@DepthImage:", "/actions/executed@Scalars:"] {
        assert!(printed.contains(column), "{column} in the recording");
    }
}

#[test]
fn tasks_without_an_expert_plan_are_refused_before_any_worker_starts() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("run");
    let res = eval(&["--suite", "libero-goal", "--tasks", "0", "--policy", "expert", "--out", out.to_str().unwrap()]);
    assert_eq!(res.status.code(), Some(1));
    let err = String::from_utf8(res.stderr).unwrap();
    assert_eq!(err.trim_end().lines().count(), 1, "{err}");
    assert!(err.contains("no plan for libero-goal task(s) 0"), "{err}");
    assert!(!out.exists(), "nothing written");

    // `record` into a folder that is not a dataset is refused, and the folder untouched.
    std::fs::create_dir_all(&out).unwrap();
    std::fs::write(out.join("notes.txt"), "mine").unwrap();
    let res = eval(&["record", "--suite", "libero-object", "--tasks", "0", "--episodes", "1", "--out", out.to_str().unwrap()]);
    assert_eq!(res.status.code(), Some(1));
    let err = String::from_utf8(res.stderr).unwrap();
    assert!(err.contains("is not a dataset folder"), "{err}");
    assert_eq!(std::fs::read_dir(&out).unwrap().count(), 1);
}

#[test]
fn recorded_dataset_reads_back_replays_and_back_projects_onto_the_table() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("data");
    let d = data.to_str().unwrap();
    let args = [
        "record", "--suite", "libero-object", "--tasks", "0", "--episodes", "1", "--image-size", "64", "--expert-noise", "0.1",
        "--expert-randomize", "--fast-render", "--out", d,
    ];
    let stdout = String::from_utf8(eval_ok(&args).stdout).unwrap();
    assert!(stdout.contains("dataset: 1 episodes"), "{stdout}");

    let info = dataset::read_info(&data).unwrap();
    assert_eq!(info.episodes.len(), 1);
    assert_eq!(info.image_size, 64);
    let meta = &info.episodes[0];
    assert_eq!(meta.key, "libero-object_task00_init00");
    let ep = Episode::load(&dataset::episode_path(&data, meta)).unwrap();
    let rec = &records(&data)[0];
    assert_eq!(rec["success"], true);
    // T frames, one per executed action; the record counts the same steps.
    let t = ep.steps();
    assert_eq!(t as u64, rec["steps"].as_u64().unwrap());
    assert_eq!((ep.keypoints.len(), ep.state.len(), ep.action_label.len()), (t, t, t));
    assert_eq!(ep.cameras.len(), 2);
    for cam in &ep.cameras {
        assert_eq!((cam.height, cam.width, cam.rgb.len(), cam.depth_m.len()), (64, 64, t * 64 * 64 * 3, t * 64 * 64));
    }
    // The expert's frame-0 keypoint 8 is the end effector, and the state starts with it.
    for k in 0..3 {
        assert!((ep.keypoints[0][7][k] - ep.eef_pos[0][k]).abs() < 1e-9);
        assert!((ep.state[0][k] as f64 - ep.eef_pos[0][k]).abs() < 1e-6);
    }
    // DART: executed actions carry noise, labels are the clean commands.
    let diff: f32 = ep.action.iter().zip(&ep.action_label).map(|(a, l)| (0..6).map(|i| (a[i] - l[i]).abs()).sum::<f32>()).sum();
    assert!(diff / (t as f32 * 6.0) > 0.02, "noise on the executed actions: mean |a - label| = {}", diff / (t as f32 * 6.0));
    assert!(ep.action.iter().zip(&ep.action_label).all(|(a, l)| a[6] == l[6]), "the gripper command carries no noise");

    // Recorded depth back-projects onto the table: libero_object's objects rest on z = 0, and
    // most of the agentview's pixels (the floor-level table) back-project to that height.
    let cam = ep.cameras.iter().find(|c| c.name == "agentview").unwrap();
    let (k, pose) = (cam.intrinsics, cam.cam_to_world[0]);
    let mut bins = std::collections::BTreeMap::<i64, usize>::new();
    for r in 0..cam.height {
        for c in 0..cam.width {
            let z = cam.depth_m[r * cam.width + c] as f64;
            let p = [(c as f64 - k[0][2]) / k[0][0] * z, (r as f64 - k[1][2]) / k[1][1] * z, z];
            let world_z = pose[2][0] * p[0] + pose[2][1] * p[1] + pose[2][2] * p[2] + pose[2][3];
            *bins.entry((world_z * 100.0 + 0.5).floor() as i64).or_default() += 1;
        }
    }
    // (Measured: 78 % of the pixels within 1.5 cm of z = 0; a wrong K or pose scatters them.)
    let near_table: usize = bins.range(-1..=1).map(|(_, n)| n).sum();
    assert!(near_table > cam.height * cam.width / 2, "{near_table} of {} pixels within 1.5 cm of the table: {bins:?}", cam.height * cam.width);

    // Replaying the file's actions in a fresh env reproduces every frame it holds, and the
    // task's success: keypoints at t+tau in the file are the sim's at t+tau.
    let path = dataset::episode_path(&data, meta);
    let out = python_tool("read_dataset.py", &[path.to_str().unwrap(), "--replay"]);
    let replay: Value = serde_json::from_str(String::from_utf8(out.stdout).unwrap().lines().last().unwrap()).unwrap();
    assert_eq!(replay["steps"], t);
    assert_eq!(replay["success"], true, "{replay}");
    let worst = &replay["max_abs_diff"];
    for key in ["keypoints", "eef_pos", "joint_pos", "depth"] {
        assert!(worst[key].as_f64().unwrap() < 1e-6, "{key}: {replay}");
    }
    assert_eq!(worst["rgb"], 0, "{replay}");

    // The same command again resumes: nothing rerun, nothing rewritten.
    let before = std::fs::read(path.clone()).unwrap();
    let stdout = String::from_utf8(eval_ok(&args).stdout).unwrap();
    assert!(stdout.contains("dataset: 1 episodes"), "{stdout}");
    assert_eq!(std::fs::read(path).unwrap(), before);
    assert_eq!(records(&data).len(), 1);
}

#[test]
fn dagger_records_the_policys_steps_with_the_experts_labels_and_keeps_failures() {
    use geopredict_harness::protocol::plan::plan_episodes;
    use geopredict_harness::run::orchestrator::expert_turn;
    use geopredict_harness::protocol::{resolve_suites, Protocol};
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("dagger");
    let ckpt = geopredict_envs::pyenv::project_root().join("checkpoints/geopredict-small-libero-object");
    let args = [
        "record", "--suite", "libero-object", "--tasks", "0", "--episodes", "1", "--max-steps", "30", "--image-size", "64", "--fast-render",
        "--policy", "geopredict", "--checkpoint", ckpt.to_str().unwrap(), "--expert-labels", "--expert-share", "0.5", "--expert-gain", "0.3",
        "--rerun", "off", "--out", data.to_str().unwrap(),
    ];
    eval_ok(&args);
    // 30 steps cannot finish the task: the failure is kept, and says so.
    let rec = &records(&data)[0];
    assert_eq!((rec["success"].as_bool(), rec["steps"].as_u64()), (Some(false), Some(30)), "{rec}");
    let info = dataset::read_info(&data).unwrap();
    assert_eq!(info.episodes.len(), 1);
    assert!(info.policy.starts_with("geopredict:") && info.policy.contains("+labels:expert:") && info.policy.ends_with(":gain=0.3:share=0.5"), "{}", info.policy);
    let meta = &info.episodes[0];
    assert!(!meta.success);
    let ep = Episode::load(&dataset::episode_path(&data, meta)).unwrap();
    assert_eq!(ep.steps(), 30);

    // Policy call k runs steps 5k..5k+4: at the expert's turns it executed its own labels
    // (no noise asked for), at the policy's the executed actions are the policy's, not them.
    let protocol = Protocol::load("openpi").unwrap();
    let plan = plan_episodes(&protocol, &resolve_suites("libero-object").unwrap(), Some(&[0]), 0..1, None).unwrap();
    let turns: Vec<bool> = (0..6u64).map(|k| expert_turn(&plan[0], k, 0.5)).collect();
    assert!(turns.contains(&true) && turns.contains(&false), "this episode's draws mix both: {turns:?}");
    for (k, &expert) in turns.iter().enumerate() {
        let steps = 5 * k..5 * k + 5;
        let same = steps.clone().all(|t| ep.action[t] == ep.action_label[t]);
        let differ = steps.clone().all(|t| ep.action[t] != ep.action_label[t]);
        assert!(if expert { same } else { differ }, "call {k} (expert's turn: {expert}): {:?} vs {:?}", &ep.action[steps.clone()], &ep.action_label[steps]);
    }
    // The labels are the expert's commands: arm within [-1, 1], the gripper fully open or closed.
    assert!(ep.action_label.iter().all(|l| l[..6].iter().all(|v| v.abs() <= 1.0) && l[6].abs() == 1.0));

    // The file's executed actions replay to the frames it holds (what the policy did is what
    // was recorded), and to the same outcome.
    let path = dataset::episode_path(&data, meta);
    let out = python_tool("read_dataset.py", &[path.to_str().unwrap(), "--replay"]);
    let replay: Value = serde_json::from_str(String::from_utf8(out.stdout).unwrap().lines().last().unwrap()).unwrap();
    assert_eq!((replay["steps"].as_u64(), replay["success"].as_bool()), (Some(30), Some(false)), "{replay}");
    for key in ["keypoints", "eef_pos", "joint_pos", "depth"] {
        assert!(replay["max_abs_diff"][key].as_f64().unwrap() < 1e-6, "{key}: {replay}");
    }
}

#[test]
fn labeller_follows_the_state_the_policy_reached_not_its_own_clock() {
    // Held still far from the can, a plan on its own clock times out into descend and labels
    // "close" mid-air (38 of 160 labels before `Expert.label`); holding the can, a fresh
    // labeller must label lift with the gripper closed, not "open and approach".
    let out = python_tool("label_check.py", &["160"]);
    let lines: Vec<Value> = String::from_utf8(out.stdout).unwrap().lines().filter_map(|l| serde_json::from_str(l).ok()).collect();
    let still = &lines.iter().find(|l| l.get("still").is_some()).expect("a still line")["still"];
    assert_eq!(still["close_labels"], 0, "{still}");
    assert_eq!(still["phases"], serde_json::json!(["approach"]), "{still}");
    let grasped = &lines.iter().find(|l| l.get("grasped").is_some()).expect("a grasped line")["grasped"];
    assert_eq!((grasped["driver_phase"].as_str(), grasped["phase"].as_str(), grasped["gripper"].as_f64()), (Some("lift"), Some("lift"), Some(1.0)), "{grasped}");
}

#[test]
fn libero_hdf5_demonstrations_import_with_their_states_and_actions() {
    let tmp = tempfile::tempdir().unwrap();
    // Named as LIBERO names its files; the task is found from the file's bddl_file_name.
    let h5 = tmp.path().join("pick_up_the_alphabet_soup_and_place_it_in_the_basket_demo.hdf5");
    let h5s = h5.to_str().unwrap();
    python_tool("libero_hdf5.py", &["write", h5s, "libero_object", "0", "--demos", "2", "--steps", "12"]);
    let data = tmp.path().join("imported");
    let args = ["import-libero", "--suite", "libero-object", "--image-size", "64", "--out", data.to_str().unwrap(), h5s];
    let stdout = String::from_utf8(eval_ok(&args).stdout).unwrap();
    assert!(stdout.contains("dataset: 2 episodes, 24 steps"), "{stdout}");

    let info = dataset::read_info(&data).unwrap();
    let keys: Vec<&str> = info.episodes.iter().map(|e| e.key.as_str()).collect();
    assert_eq!(keys, ["libero-object_task00_demo00", "libero-object_task00_demo01"]);
    assert!(info.episodes[1].source.ends_with("_demo.hdf5#demo_1"), "{:?}", info.episodes[1]);
    let ep = Episode::load(&dataset::episode_path(&data, &info.episodes[0])).unwrap();
    assert_eq!(ep.steps(), 12);
    assert_eq!(ep.cameras.len(), 2);
    assert!(ep.cameras.iter().all(|c| c.height == 64 && c.depth_m.iter().all(|d| *d > 0.0)));
    assert_eq!(ep.action, ep.action_label, "imported demos: the recorded action is the label");

    // The states and actions in the dataset are exactly the file's.
    let out = python_tool("libero_hdf5.py", &["check", h5s, data.to_str().unwrap()]);
    let check: Value = serde_json::from_str(String::from_utf8(out.stdout).unwrap().lines().last().unwrap()).unwrap();
    assert_eq!(check["demos"], 2, "{check}");
    // Set and read back through MuJoCo: equal to the last bit but for rounding in time.
    assert!(check["max_abs_state_diff"].as_f64().unwrap() < 1e-12, "{check}");
    assert_eq!(check["max_abs_action_diff"], 0.0, "{check}");

    // Importing again skips what is there; a file of another suite is refused in one line.
    let before = std::fs::read(dataset::episode_path(&data, &info.episodes[0])).unwrap();
    eval_ok(&args);
    assert_eq!(std::fs::read(dataset::episode_path(&data, &info.episodes[0])).unwrap(), before);
    let res = eval(&["import-libero", "--suite", "libero-spatial", "--out", tmp.path().join("x").to_str().unwrap(), h5s]);
    assert_eq!(res.status.code(), Some(1));
    let err = String::from_utf8(res.stderr).unwrap();
    assert!(err.contains("matches no task of libero_spatial"), "{err}");
}
