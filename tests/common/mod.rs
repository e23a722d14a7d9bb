//! Shared helpers of the integration tests: the built binary, the project's venv, run folders.
#![allow(dead_code)]

use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::time::Duration;

use geopredict_envs::messages::{FromWorker, Observation, ResetRequest, ToWorker};
use geopredict_envs::pyenv::{self, PythonEnv, Stack};
use geopredict_harness::workers::{Event, WorkerPool};
use serde_json::Value;

/// The `geopredict-eval` binary cargo built for these tests.
pub fn bin() -> PathBuf {
    PathBuf::from(env!("CARGO_BIN_EXE_geopredict-eval"))
}

/// The reference stack's venv, installed on first use like the binary does.
pub fn python() -> PythonEnv {
    pyenv::ensure(Stack::Reference).expect("installing the reference Python stack")
}

/// Runs `geopredict-eval ARGS` and returns its output (no progress bar: stderr is not a tty).
pub fn eval(args: &[&str]) -> Output {
    Command::new(bin()).args(args).output().expect("running geopredict-eval")
}

/// Runs it and panics with its stderr unless it exits 0.
pub fn eval_ok(args: &[&str]) -> Output {
    let out = eval(args);
    assert!(out.status.success(), "geopredict-eval {args:?} failed: {}", String::from_utf8_lossy(&out.stderr));
    out
}

/// The JSON records of a run folder's episodes.jsonl, in file order.
pub fn records(dir: &Path) -> Vec<Value> {
    let text = std::fs::read_to_string(dir.join("episodes.jsonl")).expect("episodes.jsonl");
    text.lines().map(|l| serde_json::from_str(l).expect("a JSON record per line")).collect()
}

/// A record without the fields that measure time, for comparing two runs of one episode.
pub fn without_timing(rec: &Value) -> Value {
    let mut r = rec.clone();
    for key in ["wall_s", "env_build_s", "started_at"] {
        r.as_object_mut().unwrap().remove(key).unwrap_or_else(|| panic!("record has no {key}"));
    }
    r
}

/// Runs a script of `envs/python/tools` with the venv's Python.
pub fn python_tool(script: &str, args: &[&str]) -> Output {
    let env = python();
    let path = pyenv::project_root().join("envs/python/tools").join(script);
    let out = Command::new(env.python()).arg(path).args(args).env("MUJOCO_GL", "egl").output().expect("running python");
    assert!(out.status.success(), "{script} failed: {}", String::from_utf8_lossy(&out.stderr));
    out
}

/// The pinned `rerun` CLI (pip rerun-sdk of the Rust crate's version), installed on first use.
pub fn rerun_cli() -> PathBuf {
    pyenv::ensure_viewer().expect("installing the viewer tools").join("bin").join("rerun")
}

/// Python of the venv with PyPI's `openpi-client`, installed on first use.
pub fn openpi_client_python() -> PathBuf {
    pyenv::ensure_openpi_client().expect("installing openpi-client").join("bin").join("python")
}

/// Pids of the running `geopredict-eval worker` processes whose parent is `parent`.
pub fn worker_pids(parent: u32) -> Vec<i32> {
    let mut pids = Vec::new();
    for entry in std::fs::read_dir("/proc").unwrap().flatten() {
        let Ok(pid) = entry.file_name().to_string_lossy().parse::<i32>() else { continue };
        let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).unwrap_or_default();
        let cmdline = std::fs::read(format!("/proc/{pid}/cmdline")).unwrap_or_default();
        // stat: "pid (comm) state ppid ..."; comm may hold spaces, so split after the ')'.
        let ppid = stat.rsplit_once(')').and_then(|(_, rest)| rest.split_whitespace().nth(1)?.parse::<u32>().ok());
        if ppid == Some(parent) && cmdline.split(|&b| b == 0).any(|a| a == b"worker") {
            pids.push(pid);
        }
    }
    pids
}

/// The observation after each reset and its wait steps, run in this order by one fresh worker.
pub fn reset_observations(resets: &[ResetRequest]) -> Vec<Observation> {
    let tmp = tempfile::tempdir().unwrap();
    let mut pool = WorkerPool::spawn_exe(&bin(), 1, &python(), tmp.path()).unwrap();
    let mut pending = resets.iter();
    let mut observations = Vec::new();
    while observations.len() < resets.len() {
        match pool.recv_timeout(Duration::from_secs(600)).expect("worker answered within 10 minutes") {
            Event::Message { msg: FromWorker::Hello(_), .. } if observations.is_empty() => {
                pool.send(0, &ToWorker::Reset(pending.next().unwrap().clone()));
            }
            Event::Message { msg: FromWorker::EpisodeStarted(s), .. } => {
                observations.push(s.obs);
                if let Some(next) = pending.next() {
                    pool.send(0, &ToWorker::Reset(next.clone()));
                }
            }
            Event::Message { msg, .. } => panic!("unexpected {msg:?}"),
            Event::Lost { reason, .. } => panic!("worker lost: {reason}: {}", std::fs::read_to_string(pool.log_path(0)).unwrap_or_default()),
        }
    }
    pool.shutdown();
    observations
}
