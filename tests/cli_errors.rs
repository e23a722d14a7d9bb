//! Bad input through the binary: one clear error line, exit 1, nothing written or lost.

mod common;

use common::eval;

/// Runs the binary and returns its single stderr line, asserting exit code 1.
fn one_error_line(args: &[&str]) -> String {
    let out = eval(args);
    assert_eq!(out.status.code(), Some(1), "{args:?}: {out:?}");
    let err = String::from_utf8(out.stderr).unwrap();
    let lines: Vec<&str> = err.trim_end().lines().collect();
    assert_eq!(lines.len(), 1, "{args:?}: one line, got {err:?}");
    assert!(lines[0].starts_with("error: "), "{err}");
    lines[0].to_string()
}

#[test]
fn bad_suite_protocol_task_and_trials_are_refused_with_what_to_do() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("never");
    let o = out.to_str().unwrap();
    let err = one_error_line(&["--suite", "libero-100", "--policy", "zero", "--out", o]);
    assert!(err.contains("libero-spatial") && err.contains("libero-long"), "lists the valid suites: {err}");
    let err = one_error_line(&["--suite", "libero-goal", "--policy", "zero", "--protocol", "octo", "--out", o]);
    assert!(err.contains("openpi") && err.contains("lerobot") && err.contains("libero-official"), "{err}");
    let err = one_error_line(&["--suite", "libero-goal", "--policy", "zero", "--tasks", "12", "--out", o]);
    assert!(err.contains("0..9"), "{err}");
    let err = one_error_line(&["--suite", "libero-goal", "--policy", "zero", "--trials", "51", "--out", o]);
    assert!(err.contains("50"), "{err}");
    let err = one_error_line(&["--suite", "libero-goal", "--policy", "zero", "--noise-scale=-1", "--out", o]);
    assert!(err.contains("--noise-scale") && err.contains(">= 0"), "{err}");
    let err = one_error_line(&["--suite", "libero-goal", "--policy", "zero", "--noise-scale", "0", "--out", o]);
    assert!(err.contains("--policy pi0|geopredict"), "the zero policy samples nothing: {err}");
    assert!(!out.exists(), "nothing was written for refused runs");
}

#[test]
fn robocasa_is_refused_before_anything_starts_without_its_install() {
    // This machine has neither RoboCasa nor its kitchen assets (they cannot be downloaded here).
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("never");
    let o = out.to_str().unwrap();
    let err = one_error_line(&["--suite", "robocasa", "--policy", "zero", "--out", o]);
    assert!(err.contains("RoboCasa is not installed") || err.contains("has no kitchen assets"), "{err}");
    assert!(err.contains("README.md") || err.contains("download_kitchen_assets"), "says what to do: {err}");
    let err = one_error_line(&["--suite", "robocasa", "--policy", "zero", "--tasks", "PnP CTC9", "--out", o]);
    assert!(err.contains("unknown RoboCasa task \"PnP CTC9\""), "task names are checked first: {err}");
    let err = one_error_line(&["--suite", "kitchen", "--policy", "zero", "--out", o]);
    assert!(err.contains("robocasa"), "the valid suites include robocasa: {err}");
    assert!(!out.exists(), "nothing was written for refused runs");
}

#[test]
fn corrupt_results_are_refused_and_left_untouched() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("run");
    std::fs::create_dir(&dir).unwrap();
    let corrupt = b"{\"suite\": \"libero-goal\", trunc";
    std::fs::write(dir.join("episodes.jsonl"), corrupt).unwrap();
    let err = one_error_line(&["--suite", "libero-goal", "--policy", "zero", "--tasks", "0", "--trials", "1", "--out", dir.to_str().unwrap()]);
    assert!(err.contains("corrupt"), "{err}");
    let err = one_error_line(&["summarize", dir.to_str().unwrap()]);
    assert!(err.contains("run.json") || err.contains("corrupt"), "{err}");
    assert_eq!(std::fs::read(dir.join("episodes.jsonl")).unwrap(), corrupt);
    assert_eq!(std::fs::read_dir(&dir).unwrap().count(), 1, "no file was added");
}

#[test]
fn bad_remote_policy_settings_are_refused_with_what_to_do() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("never");
    let o = out.to_str().unwrap();
    let run = |extra: &[&str]| one_error_line(&[&["--suite", "libero-object", "--tasks", "0", "--trials", "1", "--out", o][..], extra].concat());
    let err = run(&["--policy", "wss://example.org:443"]);
    assert!(err.contains("ws://"), "{err}");
    let err = run(&["--policy", "ws://127.0.0.1:9", "--checkpoint", "checkpoints/geopredict-small-libero-object"]);
    assert!(err.contains("drop --checkpoint"), "{err}");
    let err = run(&["--api-key", "k"]);
    assert!(err.contains("ws://HOST:PORT"), "{err}");

    // Nothing listening: retried with backoff for --server-timeout, then one error line.
    let port = std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port();
    let url = format!("ws://127.0.0.1:{port}");
    let refused = eval(&["--suite", "libero-object", "--tasks", "0", "--trials", "1", "--policy", &url, "--server-timeout", "2", "--out", o]);
    assert_eq!(refused.status.code(), Some(1));
    let err = String::from_utf8(refused.stderr).unwrap();
    let last = err.trim_end().lines().last().unwrap();
    assert!(last.starts_with("error: ") && last.contains("no policy server answered") && last.contains("geopredict-eval serve"), "{err}");
    assert!(!out.exists(), "nothing was written for refused runs");

    let err = one_error_line(&["serve", "--checkpoint", tmp.path().join("missing").to_str().unwrap(), "--port", "0"]);
    assert!(err.contains("missing"), "{err}");
    let busy = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let port = busy.local_addr().unwrap().port().to_string();
    let err = one_error_line(&["serve", "--policy", "zero", "--host", "127.0.0.1", "--port", &port]);
    assert!(err.contains("choose another --port"), "{err}");
}

#[test]
fn the_ablation_script_refuses_an_unknown_column_or_seed_before_building_or_recording() {
    let script = geopredict_envs::pyenv::project_root().join("scripts/ablation.sh");
    for (args, expected) in [
        (["--columns", "pi0,depth"], "unknown column depth (one of pi0,history,future,depth_only,tracks_depth,full)"),
        (["--seeds", "7,eight"], "--seeds takes comma-separated integers (got 7,eight)"),
    ] {
        let out = std::process::Command::new("bash").arg(&script).args(args).output().unwrap();
        assert_eq!(out.status.code(), Some(2), "{out:?}");
        let err = String::from_utf8(out.stderr).unwrap();
        assert_eq!(err.trim_end().lines().count(), 1, "one line: {err:?}");
        assert!(err.contains(expected), "{err}");
        assert!(out.stdout.is_empty(), "nothing ran: {:?}", String::from_utf8_lossy(&out.stdout));
    }
}
