//! The RoboCasa adapter's conversions (envs/python/robocasa_bridge.py) on a plain robosuite 1.5
//! scene with RoboCasa365's robot (PandaOmron, its default HYBRID_MOBILE_BASE controller) and the
//! protocol's cameras mounted where a kitchen mounts them: the 12-D action built from a 7-D arm
//! command holds base and torso, the observation has the protocol's cameras, sizes and depth,
//! and the keypoints and camera poses agree; and a RoboCasa env worker (the real binary on the
//! `robocasa` stack) builds, steps and observes trials of that scene through pyo3. The kitchens
//! themselves cannot be installed here.

mod common;

use std::process::Command;
use std::time::Duration;

use geopredict_envs::messages::{FromWorker, KitchenScene, KitchenSpec, Rendering, StepActions, StepRequest, ToWorker};
use geopredict_envs::pyenv::{PythonEnv, Stack};
use geopredict_harness::workers::{Event, WorkerPool};
use serde_json::Value;

fn f(v: &Value) -> f64 {
    v.as_f64().unwrap_or_else(|| panic!("not a number: {v}"))
}

#[test]
fn a_7d_arm_command_drives_the_arm_of_robocasas_robot_and_holds_its_base() {
    let root = geopredict_envs::pyenv::project_root();
    let python = geopredict_envs::pyenv::ensure_robosuite15().unwrap().join("bin/python");
    let out = Command::new(python).arg(root.join("envs/python/tools/robocasa_adapter_check.py")).arg(&root).env("MUJOCO_GL", "egl").output().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "robocasa_adapter_check.py: {stderr}");
    let stdout = String::from_utf8_lossy(&out.stdout);
    let r: Value = serde_json::from_str(stdout.lines().last().unwrap_or("")).unwrap_or_else(|e| panic!("{e}: {stdout}"));
    let registry = geopredict_harness::robocasa::Registry::load();
    let protocol = &registry.protocol;

    assert_eq!((r["robosuite"].as_str(), r["robot"].as_str()), (Some("1.5.2"), Some(protocol.robot["1.0"].as_str())));
    // 12-D: arm 0-6, torso 6, base 7-10, gripper 10, mode 11, as robosuite lays PandaOmron out.
    assert_eq!(r["action_dim"], 12);
    assert_eq!(r["action_split"]["right"], serde_json::json!([0, 6]));
    assert_eq!(r["action_split"]["right_gripper"], serde_json::json!([10, 11]));
    let action: Vec<f64> = r["env_action"].as_array().unwrap().iter().map(f).collect();
    assert_eq!(action, [1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0, -1.0], "arm command in place, base and torso held, arm mode");
    assert!(r["bad_command_error"].as_str().unwrap().contains("7 numbers"), "{r}");

    // 15 steps of full +x in the base frame: the hand moves forward (OSC_POSE's 5 cm per step
    // at most), sideways hardly; the base and torso stay; the gripper closes.
    let d: Vec<f64> = r["eef_delta_base"].as_array().unwrap().iter().map(f).collect();
    assert!(d[0] > 0.05 && d[0] < 0.75, "eef moved {d:?}");
    assert!(d[1].abs() < 0.02 && d[2].abs() < 0.05, "eef moved {d:?}");
    assert!(f(&r["base_moved"]) < 1e-3, "base moved {}", r["base_moved"]);
    assert!(f(&r["torso_moved"]) < 1e-3, "torso moved {}", r["torso_moved"]);
    let (open, closed) = (f(&r["gripper_qpos"][0][0]), f(&r["gripper_qpos"][1][0]));
    assert!(closed < open - 0.01, "gripper {open} -> {closed}");
    assert_eq!(r["keypoints_shape"], serde_json::json!([8, 3]));
    assert!(f(&r["eef_keypoint_vs_obs"]) < 1e-9);

    // The protocol's three cameras at its size; depth in metres on the two agentview cameras only.
    let cams = r["cameras"].as_array().unwrap();
    let names: Vec<&str> = cams.iter().map(|c| c["name"].as_str().unwrap()).collect();
    assert_eq!(names, protocol.cameras.iter().map(String::as_str).collect::<Vec<_>>());
    let n = protocol.image_size as f64;
    for c in cams {
        let name = c["name"].as_str().unwrap();
        assert_eq!(c["rgb_shape"], serde_json::json!([protocol.image_size, protocol.image_size, 3]), "{name}");
        assert_eq!(c["rgb_dtype"], "uint8");
        assert!(f(&c["rgb_std"]) > 5.0, "{name} renders a blank frame");
        let has_depth = protocol.depth_cameras.iter().any(|d| d == name);
        assert_eq!(c.get("depth_shape").is_some(), has_depth, "{name}");
        if has_depth {
            assert!(f(&c["depth_min"]) > 0.1 && f(&c["depth_max"]) < 20.0, "{name}: depth {} - {} m", c["depth_min"], c["depth_max"]);
        }
        // The mounted fovy sets the intrinsics: fy = (n / 2) / tan(fovy / 2).
        if let Some(fovy) = protocol.camera_mounts[name].fovy {
            let want = n / 2.0 / (fovy.to_radians() / 2.0).tan();
            assert!((f(&c["fy"]) - want).abs() < 1e-6 * want, "{name}: fy {} vs {want}", c["fy"]);
        }
        // The hand is in view of every camera, in front of it: the mounts and the camera poses
        // the observation reports agree with where the arm is.
        let (u, v, z) = (f(&c["eef_pixel"][0]), f(&c["eef_pixel"][1]), f(&c["eef_pixel"][2]));
        assert!(z > 0.0 && (0.0..n).contains(&u) && (0.0..n).contains(&v), "{name}: end effector at ({u}, {v}), depth {z}");
    }
}

/// The next message of worker 0, or a panic with its log.
fn next_message(pool: &WorkerPool) -> FromWorker {
    match pool.recv_timeout(Duration::from_secs(300)).expect("the worker answered within 5 minutes") {
        Event::Message { msg: FromWorker::Failed { message }, .. } if !message.contains("7 numbers") && !message.contains("LIBERO tasks only") => {
            panic!("the worker failed: {message}")
        }
        Event::Message { msg, .. } => msg,
        Event::Lost { reason, .. } => panic!("worker lost: {reason}: {}", std::fs::read_to_string(pool.log_path(0)).unwrap_or_default()),
    }
}

fn plain_trial(seed: u64) -> KitchenSpec {
    let protocol = geopredict_harness::robocasa::Registry::load().protocol;
    KitchenSpec {
        env_name: "Lift".into(),
        robocasa_version: "1.0".into(),
        robot: protocol.robot["1.0"].clone(),
        scene: KitchenScene::PlainLift { camera_mounts: protocol.camera_mounts.clone() },
        seed,
        obj_instance_split: protocol.obj_instance_split.clone(),
        generative_textures: protocol.generative_textures,
        randomize_cameras: protocol.randomize_cameras,
        render_size: protocol.image_size,
        cameras: protocol.cameras.clone(),
        depth_cameras: protocol.depth_cameras.clone(),
        fixture_id: None,
    }
}

#[test]
fn a_robocasa_worker_builds_steps_and_observes_one_env_per_trial() {
    let venv = geopredict_envs::pyenv::ensure_robosuite15().unwrap();
    let tmp = tempfile::tempdir().unwrap();
    let mut pool = WorkerPool::spawn_exe(&common::bin(), 1, &PythonEnv { stack: Stack::RoboCasa, venv }, tmp.path()).unwrap();
    let FromWorker::Hello(hello) = next_message(&pool) else { panic!("no Hello first") };
    assert_eq!(hello.packages["robosuite"], "1.5.2", "{:?}", hello.packages);
    assert_eq!(hello.packages["robocasa"], "missing", "{:?}", hello.packages);

    let size = plain_trial(0).render_size;
    let mut first_depth = None;
    // Three trials in one worker: each builds its own env (no in-env rebuild), and each one's
    // depth is whole (robosuite 1.5's hard reset returned broken depth frames here).
    for seed in 0..3 {
        pool.send(0, &ToWorker::StartKitchen(plain_trial(seed)));
        let FromWorker::KitchenStarted(started) = next_message(&pool) else { panic!("trial {seed} did not start") };
        assert_eq!(started.episode.action_dim, 12, "PandaOmron's full action");
        assert_eq!((started.episode.layout_id, started.episode.style_id), (None, None));
        assert_eq!(started.episode.objects.len(), 1);
        assert!(started.env_build_s > 0.0);
        let names: Vec<&str> = started.obs.cameras.iter().map(|c| c.name.as_str()).collect();
        assert_eq!(names, ["robot0_agentview_left", "robot0_agentview_right", "robot0_eye_in_hand"]);
        for cam in &started.obs.cameras {
            assert_eq!((cam.height, cam.width, cam.rgb.len()), (size, size, size * size * 3), "{}", cam.name);
            if cam.name == "robot0_eye_in_hand" {
                assert!(cam.depth_m.is_empty(), "the wrist camera renders no depth");
            } else {
                assert_eq!(cam.depth_m.len(), size * size, "{}", cam.name);
                let (lo, hi) = cam.depth_m.iter().fold((f32::MAX, f32::MIN), |(lo, hi), &d| (lo.min(d), hi.max(d)));
                assert!(lo > 0.1 && hi < 20.0, "trial {seed} {}: depth {lo} - {hi} m", cam.name);
            }
        }
        // Every trial starts from the scene's initial pose, not where the last trial's pushes
        // left the arm (a fresh env): its depth view equals the first trial's but where the
        // seeded cube placement differs.
        let depth = started.obs.cameras[0].depth_m.clone();
        match &first_depth {
            None => first_depth = Some(depth),
            Some(d0) => {
                let moved = d0.iter().zip(&depth).filter(|(a, b)| (*a - *b).abs() > 0.02).count();
                assert!(moved < depth.len() / 30, "trial {seed} starts elsewhere: {moved} of {} depth pixels differ", depth.len());
            }
        }

        // Ten steps of +x in the base frame with the gripper open: the hand moves forward.
        let x0 = started.obs.eef_pos[0];
        let push = vec![vec![1.0, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0]; 10];
        pool.send(0, &ToWorker::Step(StepRequest { actions: StepActions::Given(push), observe_each_step: false, rendering: Rendering::RGB }));
        let FromWorker::Stepped(stepped) = next_message(&pool) else { panic!("trial {seed}: no Stepped") };
        assert_eq!((stepped.steps_run, stepped.done), (10, false), "the cube is not lifted by pushing past it");
        assert!(stepped.obs.eef_pos[0] > x0 + 0.05, "hand x {x0} -> {}", stepped.obs.eef_pos[0]);
    }

    // A 6-D command and an expert step are refused in one line each, and the worker answers the
    // next trial.
    let bad = StepActions::Given(vec![vec![0.0; 6]]);
    pool.send(0, &ToWorker::Step(StepRequest { actions: bad, observe_each_step: false, rendering: Rendering::RGB }));
    let FromWorker::Failed { message } = next_message(&pool) else { panic!("a 6-D command was accepted") };
    assert!(message.contains("7 numbers"), "{message}");
    pool.send(0, &ToWorker::StartKitchen(plain_trial(7)));
    assert!(matches!(next_message(&pool), FromWorker::KitchenStarted(_)));
    pool.send(0, &ToWorker::Step(StepRequest { actions: StepActions::Expert { steps: 1 }, observe_each_step: false, rendering: Rendering::RGB }));
    let FromWorker::Failed { message } = next_message(&pool) else { panic!("an expert step ran on RoboCasa") };
    assert!(message.contains("LIBERO tasks only"), "{message}");
    pool.send(0, &ToWorker::Shutdown);
    pool.shutdown();
}

/// The orchestrator's side of `--suite robocasa`, through `run::evaluate_plan` as the CLI
/// calls it: RoboCasa365's plan for two tasks (two trials each), each trial's kitchen swapped
/// for the plain Lift scene (no kitchen assets here), run by the shipped GeoPredict checkpoint
/// through a real RoboCasa worker: trials start with `StartKitchen`, the policy is fed the three
/// cameras and the base-frame state, and records, run.json and the report say which version
/// and task names ran and what each trial ran in.
#[test]
fn the_orchestrator_runs_robocasa_trials_and_records_what_each_ran_in() {
    use clap::Parser;
    use geopredict_harness::robocasa::{Install, Registry, RoboCasaRun};

    let venv = geopredict_envs::pyenv::ensure_robosuite15().unwrap();
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("run");
    let ckpt = geopredict_envs::pyenv::project_root().join("checkpoints/geopredict-small-libero-object");
    let cli = geopredict_harness::cli::Cli::try_parse_from([
        "geopredict-eval", "--suite", "libero-object", "--policy", "geopredict", "--checkpoint", ckpt.to_str().unwrap(),
        "--trials", "2", "--rerun", "all", "--out", out.to_str().unwrap(),
    ])
    .unwrap();
    let mut spec = cli.run.lower().unwrap();
    // What `--suite robocasa --tasks "PnP CTC1,TFM" --trials 2 --max-steps 12` makes of a
    // RoboCasa 1.0 install, with the robosuite 1.5 venv standing for it.
    let registry = Registry::load();
    let install = Install { python: venv.join("bin/python"), package_dir: venv.clone(), version: "1.0.0".into() };
    spec.robocasa = Some(RoboCasaRun { install, series: "1.0".into(), tasks: vec![0, 23] });
    spec.protocol = registry.protocol("1.0");
    spec.protocol.max_steps.values_mut().for_each(|v| *v = 12);
    spec.suites.clear();
    spec.tasks = None;
    spec.stack = Stack::RoboCasa;
    let mut plan = geopredict_harness::run::plan(&spec).unwrap();
    assert_eq!(plan.len(), 4);
    let env_names: Vec<String> = plan.iter().map(|e| e.kitchen.as_ref().unwrap().spec.env_name.clone()).collect();
    assert_eq!(env_names, ["PickPlaceCounterToCabinet", "PickPlaceCounterToCabinet", "TurnOffMicrowave", "TurnOffMicrowave"]);
    for e in &mut plan {
        let k = e.kitchen.as_mut().unwrap();
        k.spec.scene = KitchenScene::PlainLift { camera_mounts: registry.protocol.camera_mounts.clone() };
        k.spec.env_name = "Lift".into();
    }
    std::env::set_var("GEOPREDICT_WORKER_EXE", common::bin());
    let interrupted = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let ev = geopredict_harness::run::evaluate_plan(&spec, plan, interrupted, false).unwrap();
    assert_eq!((ev.new_episodes, ev.all_infra.as_deref()), (4, None));

    let mut records = common::records(&out);
    records.sort_by_key(|r| (r["task_index"].as_u64(), r["init_state_index"].as_u64()));
    assert_eq!(records.len(), 4);
    for (r, (task, trial)) in records.iter().zip([("PnPCounterToCab", 0), ("PnPCounterToCab", 1), ("TurnOffMicrowave", 0), ("TurnOffMicrowave", 1)]) {
        assert_eq!((r["suite"].as_str(), r["task_name"].as_str(), r["init_state_index"].as_u64()), (Some("robocasa"), Some(task), Some(trial)), "{r}");
        assert_eq!((r["instruction"].as_str(), r["steps"].as_u64(), r["success"].as_bool()), (Some("lift the cube"), Some(12), Some(false)), "{r}");
        assert_eq!((r["failure_kind"].as_str(), r["protocol"].as_str(), r["seed"].as_u64()), (Some("policy"), Some("robocasa-human50"), Some(trial)), "{r}");
        let k = &r["kitchen"];
        assert_eq!((k["robocasa_version"].as_str(), k["env_name"].as_str(), k["robot"].as_str()), (Some("1.0.0"), Some("Lift"), Some("PandaOmron")), "{k}");
        assert!(k["layout_id"].is_null() && k["objects"][0]["category"] == "cube" && k["controller"].as_str().unwrap().contains("OSC_POSE"), "{k}");
    }
    let info: Value = serde_json::from_str(&std::fs::read_to_string(out.join("run.json")).unwrap()).unwrap();
    assert_eq!((info["robocasa"]["version"].as_str(), info["robocasa"]["task_names"].as_str()), (Some("1.0.0"), Some("1.0")), "{info}");
    assert_eq!(info["python_stack"], "robocasa");
    // One recording per trial, wrist camera without depth.
    let rrds = std::fs::read_dir(out.join("recordings")).unwrap().filter(|e| e.as_ref().unwrap().path().extension().is_some_and(|x| x == "rrd")).count();
    assert_eq!(rrds, 4);
    // The report lays the two tasks out as the paper's Table 1 and says what stood for them.
    let report = common::eval_ok(&["report", out.to_str().unwrap()]);
    let md = String::from_utf8_lossy(&report.stdout).to_string();
    assert!(md.contains("## RoboCasa in the paper's layout") && md.contains("Avg (2 of 24 tasks)"), "{md}");
    assert!(md.contains("RoboCasa 1.0.0, RoboCasa365's tasks standing for the paper's v0.2 tasks"), "{md}");
}
