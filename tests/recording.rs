//! Rerun recordings of real episodes, read back by the pinned rerun CLI.

mod common;

use std::os::unix::process::CommandExt;

use std::process::Command;

use common::{eval_ok, python_tool, records, rerun_cli};

const ARGS: [&str; 10] = ["--suite", "libero-spatial", "--tasks", "0", "--trials", "1", "--workers", "1", "--max-steps", "10"];

fn rerun(args: &[&str]) -> String {
    let out = Command::new(rerun_cli()).args(args).output().expect("running rerun");
    assert!(out.status.success(), "rerun {args:?}: {}", String::from_utf8_lossy(&out.stderr));
    String::from_utf8_lossy(&out.stdout).into_owned()
}

/// One recorded episode of `zero-predicting` (stand-in track and depth predictions): its
/// temporary folder and the .rrd in it.
fn recorded_with_predictions() -> (tempfile::TempDir, std::path::PathBuf) {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("run");
    let mut args = ARGS.to_vec();
    args.extend(["--policy", "zero-predicting", "--rerun", "all", "--out", out.to_str().unwrap()]);
    eval_ok(&args);
    let rrd = out.join("recordings/libero-spatial_task00_init00.rrd");
    (tmp, rrd)
}

#[test]
fn rerun_all_writes_an_rrd_the_viewer_reads_with_every_stream() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("run");
    let mut args = ARGS.to_vec();
    args.extend(["--policy", "zero"]);
    args.extend(["--rerun", "all", "--out", out.to_str().unwrap()]);
    eval_ok(&args);
    let rrd = out.join("recordings/libero-spatial_task00_init00.rrd");
    assert!(rrd.exists(), "recording written");
    let files: Vec<_> = std::fs::read_dir(out.join("recordings")).unwrap().map(|e| e.unwrap().file_name()).collect();
    assert_eq!(files.len(), 1, "no partial files left: {files:?}");

    rerun(&["rrd", "verify", rrd.to_str().unwrap()]);
    // `-v`: one line per chunk naming its columns as `/entity@Archetype:field`.
    let printed = rerun(&["rrd", "print", "-v", rrd.to_str().unwrap()]);
    for (entity, component) in [
        ("/world/cameras/agentview", "Transform3D"),
        ("/world/cameras/agentview/image", "Pinhole"),
        ("/world/cameras/agentview/image/rgb", "EncodedImage"),
        ("/world/cameras/agentview/image/depth", "DepthImage"),
        ("/world/cameras/robot0_eye_in_hand/image/depth", "DepthImage"),
        ("/world/keypoints", "Points3D"),
        ("/world/keypoints/trajectories", "LineStrips3D"),
        ("/policy/input/base_0_rgb", "Image"),
        ("/policy/chunk", "Tensor"),
        ("/actions/executed", "Scalars"),
        ("/episode/task", "TextDocument"),
        ("/episode/outcome", "TextDocument"),
        ("/episode/success", "Scalars"),
    ] {
        let column = format!("{entity}@{component}:");
        assert!(printed.contains(&column), "{column} in the recording:\n{}", &printed[..printed.len().min(4000)]);
    }
    // The layout is in the file (a blueprint store), each view once, named for what it shows.
    let data = rerun(&["rrd", "print", "-vvv", rrd.to_str().unwrap()]);
    assert!(data.contains("ViewBlueprint:display_name") && data.contains("TimePanelBlueprint:play_state"), "a blueprint store in the recording");
    for view in [
        "scene: RGB-D points, keypoints (blue paths), predicted tracks (orange)",
        "executed actions (dots: a new chunk starts)",
        "policy input base_0_rgb",
        "policy input left_wrist_0_rgb",
        "agentview depth",
    ] {
        assert_eq!(data.matches(view).count(), 1, "view {view:?} once in the blueprint");
    }
    assert!(!data.contains("predicted depth"), "no predicted-depth views for a policy that predicts none");
    for (entity, component) in [("/episode/summary", "TextDocument"), ("/world/scene/points", "Points3D"), ("/world/keypoints/eef", "Points3D"), ("/actions/new_chunk", "SeriesPoints")] {
        let column = format!("{entity}@{component}:");
        assert!(printed.contains(&column), "{column} in the recording");
    }
    // `-vv`: chunk headers, with the time columns each chunk is indexed by.
    let headers = rerun(&["rrd", "print", "-vv", rrd.to_str().unwrap()]);
    for timeline in ["sim_step", "replan"] {
        assert!(headers.contains(&format!("index_name: {timeline}")), "timeline {timeline}");
    }
    assert_eq!(records(&out)[0]["success"], false);
}

#[test]
fn rerun_failures_keeps_failed_episodes_only() {
    let tmp = tempfile::tempdir().unwrap();
    let goal = tmp.path().join("goal.npy");
    python_tool("make_goal_state.py", &["--benchmark", "libero_spatial", "--task", "0", "--out", goal.to_str().unwrap()]);
    let solved = tmp.path().join("solved");
    let mut args = ARGS.to_vec();
    args.extend(["--policy", "zero"]);
    args.extend(["--rerun", "failures", "--init-states", goal.to_str().unwrap(), "--out", solved.to_str().unwrap()]);
    eval_ok(&args);
    assert_eq!(records(&solved)[0]["success"], true);
    assert_eq!(std::fs::read_dir(solved.join("recordings")).unwrap().count(), 0, "a success leaves nothing behind");

    // The same task from its own init states fails with the zero policy: kept, by default,
    // within the per-task budget: the lowest init states, whichever worker finishes first.
    let failed = tmp.path().join("failed");
    let mut args = ARGS.to_vec();
    args.extend(["--policy", "zero"]);
    args[5] = "3"; // --trials
    args[7] = "2"; // --workers
    args.extend(["--rerun-max", "2", "--out", failed.to_str().unwrap()]);
    eval_ok(&args);
    assert!(records(&failed).iter().all(|r| r["success"] == false));
    let mut kept: Vec<String> = std::fs::read_dir(failed.join("recordings")).unwrap().map(|e| e.unwrap().file_name().to_string_lossy().into_owned()).collect();
    kept.sort();
    assert_eq!(kept, ["libero-spatial_task00_init00.rrd", "libero-spatial_task00_init01.rrd"]);
}

#[test]
fn video_all_writes_an_mp4_with_one_frame_per_step() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("run");
    let mut args = ARGS.to_vec();
    args.extend(["--policy", "zero"]);
    args.extend(["--rerun", "off", "--video", "all", "--out", out.to_str().unwrap()]);
    eval_ok(&args);
    assert!(!out.join("recordings").exists(), "--rerun off records nothing");
    let mp4 = out.join("videos/libero-spatial_task00_init00.mp4");
    let probe = python_tool("probe_video.py", &[mp4.to_str().unwrap()]);
    let info: serde_json::Value = serde_json::from_slice(probe.stdout.trim_ascii()).unwrap();
    // The observation after the wait steps, then one per policy step; both cameras side by side.
    assert_eq!(info["frames"], 11, "{info}");
    assert_eq!((info["width"].as_u64(), info["height"].as_u64()), (Some(512), Some(256)), "{info}");
    assert_eq!(info["fps"], 20.0);
}

#[test]
fn predictions_are_logged_beside_the_truth() {
    let (_tmp, rrd) = recorded_with_predictions();
    rerun(&["rrd", "verify", rrd.to_str().unwrap()]);
    let printed = rerun(&["rrd", "print", "-v", rrd.to_str().unwrap()]);
    for column in [
        "/world/predictions/tracks@LineStrips3D:",
        "/world/cameras/agentview/image/predicted_depth@DepthImage:",
        "/world/cameras/robot0_eye_in_hand/image/predicted_depth@DepthImage:",
        "/predictions/depth_error/agentview@DepthImage:",
    ] {
        assert!(printed.contains(column), "{column} in the recording");
    }
    let data = rerun(&["rrd", "print", "-vvv", rrd.to_str().unwrap()]);
    for view in ["agentview predicted depth", "|predicted - real| depth"] {
        assert_eq!(data.matches(view).count(), 1, "view {view:?} once in the blueprint");
    }
}

#[test]
fn rerun_connect_streams_to_a_running_viewer_instead_of_files() {
    let tmp = tempfile::tempdir().unwrap();
    let received = tmp.path().join("received.rrd");
    // A headless rerun that saves what it receives stands in for the viewer.
    let port = 20000 + std::process::id() % 20000;
    // pip's `rerun` is a wrapper that starts the real server: both get their own process
    // group, so the test can stop the server too (it would outlive the suite).
    let mut viewer = Command::new(rerun_cli())
        .args(["--port", &port.to_string(), "--save", received.to_str().unwrap()])
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .process_group(0)
        .spawn()
        .unwrap();
    let group = -(viewer.id() as i32);
    std::thread::sleep(std::time::Duration::from_secs(3));
    let out = tmp.path().join("run");
    let url = format!("rerun+http://127.0.0.1:{port}/proxy");
    let mut args = ARGS.to_vec();
    args.extend(["--policy", "zero"]);
    args.extend(["--rerun-connect", &url, "--out", out.to_str().unwrap()]);
    let result = std::panic::catch_unwind(|| eval_ok(&args));
    std::thread::sleep(std::time::Duration::from_secs(2));
    // SAFETY: kill(2) of the process group this test created. SIGINT lets the server flush
    // what it saved; SIGKILL then makes sure nothing of the group is left.
    unsafe { libc::kill(group, libc::SIGINT) };
    let t0 = std::time::Instant::now();
    while viewer.try_wait().unwrap().is_none() && t0.elapsed().as_secs() < 10 {
        std::thread::sleep(std::time::Duration::from_millis(100));
    }
    std::thread::sleep(std::time::Duration::from_secs(1));
    unsafe { libc::kill(group, libc::SIGKILL) };
    let _ = viewer.wait();
    result.unwrap();
    assert!(!out.join("recordings").exists(), "streamed, not written");
    let printed = rerun(&["rrd", "print", "-v", received.to_str().unwrap()]);
    assert!(printed.contains("/world/cameras/agentview/image/depth@DepthImage:"), "the viewer received the episode");
    let data = rerun(&["rrd", "print", "-vvv", received.to_str().unwrap()]);
    assert!(data.contains("ViewBlueprint:display_name") && data.contains("executed actions (dots: a new chunk starts)"), "the live viewer got the layout too");
}

#[test]
fn the_screenshot_command_shows_the_layout_in_the_real_viewer() {
    if Command::new("chromium").arg("--version").output().map(|o| !o.status.success()).unwrap_or(true) {
        println!("skipped: no chromium (apt-get install chromium) for scripts/rerun-screenshot.sh");
        return;
    }
    let (tmp, rrd) = recorded_with_predictions();
    let png = tmp.path().join("shot.png");
    let script = geopredict_envs::pyenv::project_root().join("scripts/rerun-screenshot.sh");
    let shot = Command::new(script).args([rrd.to_str().unwrap(), png.to_str().unwrap(), "--width", "1600", "--height", "1000"]).output().unwrap();
    assert!(shot.status.success(), "rerun-screenshot.sh: {}", String::from_utf8_lossy(&shot.stderr));
    let image = image::open(&png).unwrap().to_rgb8();
    assert_eq!(image.dimensions(), (1600, 1000));
    let distinct = |x0: u32, y0: u32, x1: u32, y1: u32| {
        let mut seen = std::collections::HashSet::new();
        for y in y0..y1 {
            for x in x0..x1 {
                seen.insert(image.get_pixel(x, y).0);
            }
        }
        seen.len()
    };
    // The 3D scene fills the top left: its RGB-D points, paths and tracks make thousands of
    // colours where the empty view's gradient has a few hundred.
    let scene = distinct(0, 60, 920, 620);
    assert!(scene > 3000, "the 3D view has {scene} distinct colours: blank or not drawn");
    // The right column holds the policy inputs and depth maps.
    let side = distinct(960, 200, 1600, 800);
    assert!(side > 3000, "the image views have {side} distinct colours");
}
