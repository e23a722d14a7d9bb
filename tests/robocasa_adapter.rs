//! The RoboCasa adapter's conversions (envs/python/robocasa_bridge.py) on a plain robosuite 1.5
//! scene with RoboCasa365's robot (PandaOmron, its default HYBRID_MOBILE_BASE controller) and the
//! protocol's cameras mounted where a kitchen mounts them: the 12-D action built from a 7-D arm
//! command holds base and torso, the observation has the protocol's cameras, sizes and depth,
//! and the keypoints and camera poses agree. The kitchens themselves cannot be installed here.

use std::process::Command;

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
