//! Scale-out and nightly tables through the binary: one run vs its two `--shard`s merged vs
//! the same two shards as Ray tasks on a local Ray instance; `report` against a baseline with
//! a history CSV and its plot.

mod common;

use std::path::{Path, PathBuf};
use std::process::Command;

use common::{eval, eval_ok, records, without_timing};
use serde_json::Value;

fn golden_dir() -> PathBuf {
    geopredict_envs::pyenv::project_root().join("../shared/golden/pi0_tiny")
}

/// The episode records without times, in file order.
fn outcomes(dir: &Path) -> Vec<Value> {
    records(dir).iter().map(without_timing).collect()
}

/// summary.json's rows (the stamp aside: dates and commands differ between runs).
fn table(dir: &Path) -> Value {
    let s: Value = serde_json::from_str(&std::fs::read_to_string(dir.join("summary.json")).unwrap()).unwrap();
    serde_json::json!({"tasks": s["tasks"], "suites": s["suites"], "overall": s["overall"]})
}

#[test]
fn one_run_two_merged_shards_and_two_ray_shards_give_one_table() {
    let tmp = tempfile::tempdir().unwrap();
    let tok = tmp.path().join("tokenizer.model");
    std::fs::write(&tok, geopredict_policy::io::tokenizer::fixture::tiny_model_bytes()).unwrap();
    let golden = golden_dir();
    // pi0 with sampling noise (the golden weights), 2 tasks x 2 init states, short episodes.
    let args: Vec<String> = [
        "--suite", "libero-object", "--tasks", "0,1", "--trials", "2", "--workers", "1", "--max-steps", "10", "--rerun", "off",
        "--policy", "pi0", "--checkpoint", golden.to_str().unwrap(), "--tokenizer", tok.to_str().unwrap(), "--no-normalize",
    ]
    .iter()
    .map(|s| s.to_string())
    .collect();
    let with = |extra: &[&str]| -> Vec<String> { args.iter().cloned().chain(extra.iter().map(|s| s.to_string())).collect() };
    let run = |extra: &[&str]| eval_ok(&with(extra).iter().map(String::as_str).collect::<Vec<_>>());

    let single = tmp.path().join("single");
    run(&["--out", single.to_str().unwrap()]);
    let (s1, s2) = (tmp.path().join("s1"), tmp.path().join("s2"));
    run(&["--shard", "2/2", "--out", s2.to_str().unwrap()]);
    // Each shard holds one whole task: the cut fell on the task boundary.
    let tasks_of = |d: &Path| records(d).iter().map(|r| r["task_index"].as_u64().unwrap()).collect::<Vec<_>>();
    assert_eq!(tasks_of(&s2), [1, 1]);

    // A shard alone does not merge; both do, into the single run's records and table.
    let partial = tmp.path().join("partial");
    let out = eval(&["merge", partial.to_str().unwrap(), s2.to_str().unwrap()]);
    assert_eq!(out.status.code(), Some(1));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("shard 1/2") && err.trim_end().lines().count() == 1, "{err}");
    assert!(!partial.exists());
    run(&["--shard", "1/2", "--out", s1.to_str().unwrap()]);
    assert_eq!(tasks_of(&s1), [0, 0]);
    let merged = tmp.path().join("merged");
    eval_ok(&["merge", merged.to_str().unwrap(), s2.to_str().unwrap(), s1.to_str().unwrap()]);
    let want = outcomes(&single);
    assert_eq!(want.len(), 4);
    assert_ne!(want[0]["final_eef_pos"], want[1]["final_eef_pos"], "the noise differs by episode");
    assert_eq!(outcomes(&merged), want);
    assert_eq!(table(&merged), table(&single));

    // A shard folder refuses to be resumed as another shard, and the merge refuses a
    // second run of another protocol.
    let out = eval(&with(&["--shard", "1/3", "--out", s1.to_str().unwrap()]).iter().map(String::as_str).collect::<Vec<_>>());
    assert_eq!(out.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&out.stderr).contains("holds shard 1/2"));
    let other = tmp.path().join("other");
    eval_ok(&["--suite", "libero-object", "--policy", "zero", "--tasks", "0", "--trials", "1", "--workers", "1", "--max-steps", "5", "--rerun", "off", "--out", other.to_str().unwrap()]);
    let out = eval(&["merge", tmp.path().join("mixed").to_str().unwrap(), single.to_str().unwrap(), other.to_str().unwrap()]);
    assert_eq!(out.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&out.stderr).contains("different protocols"));

    // The same two shards as tasks of a local Ray instance, gathered and merged by the launcher.
    let ray_python = geopredict_envs::pyenv::ensure_ray().unwrap().join("bin/python");
    let script = geopredict_envs::pyenv::project_root().join("envs/python/tools/ray_eval.py");
    let ray_out = tmp.path().join("ray");
    let mut cmd = Command::new(ray_python);
    cmd.arg(script).args(["--shards", "2", "--cpus-per-shard", "1", "--binary", common::bin().to_str().unwrap(), "--out", ray_out.to_str().unwrap(), "--"]);
    cmd.args(&args).env("RAY_TMPDIR", tmp.path().join("ray-tmp")).env("TMPDIR", tmp.path());
    std::fs::create_dir_all(tmp.path().join("ray-tmp")).unwrap();
    let out = cmd.output().unwrap();
    assert!(out.status.success(), "ray_eval.py: {}\n{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    assert_eq!(outcomes(&ray_out), want);
    assert_eq!(table(&ray_out), table(&single));
    let info: Value = serde_json::from_str(&std::fs::read_to_string(ray_out.join("run.json")).unwrap()).unwrap();
    assert_eq!(info["merged_from"].as_array().unwrap().len(), 2);
}

/// A run folder of `n` episodes of libero-object task 0 whose outcomes are `success(i)`,
/// made through the binary's own `summarize` path: records written as the harness writes them.
fn synthetic_run(dir: &Path, created: &str, success: impl Fn(usize) -> bool, n: usize) {
    let info = serde_json::json!({
        "harness_version": "0.1.0", "git_revision": "test", "protocol": "openpi", "protocol_hash": "h", "protocol_settings": null,
        "policy": "zero", "python_stack": "reference", "packages": {}, "created": created, "command": []
    });
    std::fs::create_dir_all(dir).unwrap();
    std::fs::write(dir.join("run.json"), serde_json::to_string(&info).unwrap()).unwrap();
    let mut lines = String::new();
    for i in 0..n {
        let rec = serde_json::json!({
            "suite": "libero-object", "benchmark": "libero_object", "task_index": 0, "task_name": "t", "instruction": "i",
            "init_state_index": i, "seed": 7, "success": success(i), "steps": 10, "max_steps": 280, "wall_s": 1.0, "env_build_s": 0.0,
            "started_at": 0.0, "failure_kind": if success(i) { Value::Null } else { "policy".into() }, "infra_retries": 0, "error": null,
            "final_eef_pos": [0.0, 0.0, 0.0], "policy": "zero", "protocol": "openpi", "protocol_hash": "h"
        });
        lines.push_str(&serde_json::to_string(&rec).unwrap());
        lines.push('\n');
    }
    std::fs::write(dir.join("episodes.jsonl"), lines).unwrap();
}

#[test]
fn report_flags_a_regression_keeps_a_history_and_plots_it() {
    let tmp = tempfile::tempdir().unwrap();
    let (night1, night2) = (tmp.path().join("night1"), tmp.path().join("night2"));
    synthetic_run(&night1, "2026-12-15T02:00:00Z", |_| true, 10);
    synthetic_run(&night2, "2026-12-16T02:00:00Z", |i| i < 2, 10);
    let history = tmp.path().join("history.csv");
    let h = history.to_str().unwrap();
    eval_ok(&["report", night1.to_str().unwrap(), "--history", h]);
    let out = eval(&["report", night2.to_str().unwrap(), "--baseline", night1.to_str().unwrap(), "--history", h, "--fail-on-regression"]);
    assert_eq!(out.status.code(), Some(1), "8 of 10 lost is significant (p = 2/256)");
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("significant regression") && err.trim_end().lines().count() == 1, "{err}");
    let md = std::fs::read_to_string(night2.join("report/report.md")).unwrap();
    assert!(md.contains("**regression**") && md.contains("-80.0 (n = 10)") && md.contains("0.008"), "{md}");
    // The paper's LIBERO-object numbers beside ours.
    assert!(md.contains("98.2") && md.contains("97.2"), "{md}");

    // One history row per run and suite; reporting night 2 again replaces its row.
    eval(&["report", night2.to_str().unwrap(), "--baseline", night1.to_str().unwrap(), "--history", h]);
    let text = std::fs::read_to_string(&history).unwrap();
    let rows: Vec<&str> = text.lines().collect();
    assert_eq!(rows.len(), 3, "{text}");
    assert!(rows[1].contains("2026-12-15") && rows[2].contains("2026-12-16") && rows[2].ends_with(",true"), "{text}");

    // The plot decodes and is not blank.
    let png = image::open(history.with_extension("png")).expect("history.png decodes").to_rgb8();
    assert!(png.width() > 300 && png.height() > 200);
    let first = png.get_pixel(0, 0);
    let differing = png.pixels().filter(|p| *p != first).count();
    assert!(differing > (png.width() * png.height()) as usize / 100, "the plot is blank ({differing} pixels differ)");
}
