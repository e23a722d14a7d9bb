//! Runs that survive faults and folders that cannot mix results, through the binary: a hung
//! worker, an orchestrator killed by SIGKILL, a setup where every episode fails as infra, a
//! resume with other checkpoint content or init states, two runs into one folder.

mod common;

use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use common::{eval, eval_ok, records, without_timing, worker_pids};
use serde_json::Value;

/// libero_spatial task 0, init states 0..trials, 20 policy steps, the zero policy; the out
/// folder last.
fn run_args(out: &std::path::Path, workers: usize, trials: usize) -> Vec<String> {
    let (w, t) = (workers.to_string(), trials.to_string());
    let args = ["--suite", "libero-spatial", "--tasks", "0", "--trials", &t, "--workers", &w, "--max-steps", "20", "--policy", "zero", "--out"];
    args.iter().map(|s| s.to_string()).chain([out.to_str().unwrap().to_string()]).collect()
}

fn strs(v: &[String]) -> Vec<&str> {
    v.iter().map(String::as_str).collect()
}


/// Whether `pid` still runs (a zombie waiting for a reaper does not).
fn alive(pid: i32) -> bool {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).unwrap_or_default();
    match stat.rsplit_once(')') {
        Some((_, rest)) => !rest.trim_start().starts_with(['Z', 'X']),
        None => false,
    }
}

fn first_worker(child: &Child) -> i32 {
    let t0 = Instant::now();
    loop {
        if let Some(&pid) = worker_pids(child.id()).first() {
            return pid;
        }
        assert!(t0.elapsed() < Duration::from_secs(60), "no worker appeared");
        std::thread::sleep(Duration::from_millis(100));
    }
}

#[test]
fn a_stopped_worker_is_killed_at_its_deadline_and_the_episode_rerun_to_the_same_record() {
    let tmp = tempfile::tempdir().unwrap();
    let (calm, hung) = (tmp.path().join("calm"), tmp.path().join("hung"));
    eval_ok(&strs(&run_args(&calm, 1, 1)));

    let mut child = Command::new(common::bin())
        .args(run_args(&hung, 1, 1))
        .args(["--worker-timeout", "60"])
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let victim = first_worker(&child);
    std::thread::sleep(Duration::from_secs(6));
    // SAFETY: kill(2) of the worker this test saw under its own child. SIGSTOP is a hang that
    // no pipe reports: the process lives, holds its pipes and never answers.
    assert_eq!(unsafe { libc::kill(victim, libc::SIGSTOP) }, 0);
    let status = child.wait().unwrap();
    let mut stderr = String::new();
    std::io::Read::read_to_string(&mut child.stderr.take().unwrap(), &mut stderr).unwrap();
    assert!(status.success(), "{stderr}");
    assert!(stderr.contains("within 60 s: killed as hung"), "the hang is reported: {stderr}");
    assert!(!alive(victim), "the stopped worker was killed");

    let (a, b) = (records(&calm), records(&hung));
    assert_eq!((a.len(), b.len()), (1, 1));
    assert_eq!(b[0]["infra_retries"], 1);
    let same = |r: &Value| {
        let mut r = without_timing(r);
        r.as_object_mut().unwrap().remove("infra_retries");
        r
    };
    assert_eq!(same(&a[0]), same(&b[0]), "the rerun gives the undisturbed record");
}

#[test]
fn workers_die_with_an_orchestrator_killed_by_sigkill() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("run");
    let mut child = Command::new(common::bin()).args(run_args(&out, 2, 2)).stdout(Stdio::null()).stderr(Stdio::null()).spawn().unwrap();
    let first = first_worker(&child);
    std::thread::sleep(Duration::from_secs(3));
    let workers = worker_pids(child.id());
    assert!(workers.contains(&first));
    child.kill().unwrap(); // SIGKILL: no handler, no shutdown message, no closed-pipe read
    child.wait().unwrap();
    let t0 = Instant::now();
    while workers.iter().any(|&p| alive(p)) {
        assert!(t0.elapsed() < Duration::from_secs(10), "orphaned workers {workers:?} still run");
        std::thread::sleep(Duration::from_millis(100));
    }
}

/// A 2-D float64 .npy file of `rows x cols` zeros.
fn write_npy(path: &std::path::Path, rows: usize, cols: usize) {
    let mut header = format!("{{'descr': '<f8', 'fortran_order': False, 'shape': ({rows}, {cols}), }}");
    while (10 + header.len() + 1) % 64 != 0 {
        header.push(' ');
    }
    header.push('\n');
    let mut bytes = b"\x93NUMPY\x01\x00".to_vec();
    bytes.extend((header.len() as u16).to_le_bytes());
    bytes.extend(header.as_bytes());
    bytes.extend(std::iter::repeat_n(0u8, rows * cols * 8));
    std::fs::write(path, bytes).unwrap();
}

#[test]
fn a_run_whose_first_episodes_all_fail_as_infra_stops_with_one_error_and_keeps_its_records() {
    let tmp = tempfile::tempdir().unwrap();
    let (states, out) = (tmp.path().join("wrong.npy"), tmp.path().join("run"));
    // 10 numbers per state where the task's MuJoCo state has dozens: every reset raises.
    write_npy(&states, 5, 10);
    let mut args = run_args(&out, 1, 5);
    args.extend(["--max-retries", "0", "--init-states", states.to_str().unwrap()].map(String::from));
    let o = eval(&strs(&args));
    let stderr = String::from_utf8(o.stderr).unwrap();
    assert_eq!(o.status.code(), Some(1), "{stderr}");
    let last = stderr.trim_end().lines().last().unwrap();
    assert!(last.starts_with("error: stopping: the first 3 episodes all failed as infra"), "{stderr}");
    assert!(last.contains("rerun the same command"), "says what to do: {last}");
    let recs = records(&out);
    assert_eq!(recs.len(), 3, "the records so far are kept");
    assert!(recs.iter().all(|r| r["failure_kind"] == "infra" && r["infra_retries"] == 0), "{recs:?}");
}

/// Copies a checkpoint folder's files (not its subfolders).
fn copy_checkpoint(from: &std::path::Path, to: &std::path::Path) {
    std::fs::create_dir_all(to).unwrap();
    for e in std::fs::read_dir(from).unwrap().flatten() {
        if e.path().is_file() {
            std::fs::copy(e.path(), to.join(e.file_name())).unwrap();
        }
    }
}

fn refused_in_one_line(args: &[String], needle: &str) {
    let o = eval(&strs(args));
    let err = String::from_utf8(o.stderr).unwrap();
    assert_eq!(o.status.code(), Some(1), "{err}");
    assert_eq!(err.trim_end().lines().count(), 1, "one line: {err}");
    assert!(err.starts_with("error: ") && err.contains(needle), "{needle:?} in {err}");
}

#[test]
fn a_resume_with_other_checkpoint_content_or_init_states_is_refused_and_nothing_touched() {
    let tmp = tempfile::tempdir().unwrap();
    let ckpt = tmp.path().join("ckpt");
    copy_checkpoint(&geopredict_envs::pyenv::project_root().join("checkpoints/geopredict-small-libero-object"), &ckpt);
    let out = tmp.path().join("run");
    let mut args = run_args(&out, 1, 1);
    args[9] = "5".into(); // --max-steps 5: the episode only has to exist
    let zero = args.iter().position(|a| a == "zero").unwrap();
    args[zero] = "geopredict".into();
    args.extend(["--checkpoint", ckpt.to_str().unwrap()].map(String::from));
    eval_ok(&strs(&args));
    let before = std::fs::read(out.join("episodes.jsonl")).unwrap();
    // Same path, other content: the weights at the path were replaced (here: their norm stats).
    let stats = ckpt.join("norm_stats.json");
    let text = std::fs::read_to_string(&stats).unwrap();
    std::fs::write(&stats, text.replacen('1', "2", 1)).unwrap();
    refused_in_one_line(&args, "checkpoint content");
    assert_eq!(std::fs::read(out.join("episodes.jsonl")).unwrap(), before);

    // An init-states file, then another one with the same shape.
    let (a, b) = (tmp.path().join("a.npy"), tmp.path().join("b.npy"));
    write_npy(&a, 2, 10);
    let mut other = std::fs::read(&a).unwrap();
    *other.last_mut().unwrap() = 0x3f; // a different last number, the same shape
    std::fs::write(&b, other).unwrap();
    let out = tmp.path().join("states");
    let mut args = run_args(&out, 1, 1);
    args.extend(["--max-retries", "0", "--init-states", a.to_str().unwrap()].map(String::from));
    // One infra record (the states do not fit the task): kept, and the run exits 1 because
    // nothing was measured, however short it is.
    let failed = eval(&strs(&args));
    assert_eq!(failed.status.code(), Some(1));
    let stderr = String::from_utf8_lossy(&failed.stderr);
    assert!(stderr.trim_end().lines().last().unwrap().starts_with("error: every episode this run finished (1) failed as infra"), "{stderr}");
    let before = std::fs::read(out.join("episodes.jsonl")).unwrap();
    let n = args.len();
    args[n - 1] = b.to_str().unwrap().into();
    refused_in_one_line(&args, "init-states file");
    assert_eq!(std::fs::read(out.join("episodes.jsonl")).unwrap(), before);
}

#[test]
fn a_second_run_into_a_folder_being_written_is_refused() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("run");
    let mut args = run_args(&out, 1, 1);
    args[9] = "400".into();
    let mut first = Command::new(common::bin()).args(&args).stdout(Stdio::null()).stderr(Stdio::null()).spawn().unwrap();
    first_worker(&first); // the folder is open and locked before any worker starts
    refused_in_one_line(&args, &format!("another geopredict-eval run (pid {})", first.id()));
    first.kill().unwrap();
    first.wait().unwrap();
}

/// Runs the command until `kill` stops it mid-run (after its first record), then reruns it to
/// the end; returns the final records, sorted.
fn interrupted_then_resumed(args: &[String], signal: i32) -> Vec<Value> {
    let out = std::path::PathBuf::from(args.last().unwrap());
    let mut child = Command::new(common::bin()).args(args).stdout(Stdio::null()).stderr(Stdio::null()).spawn().unwrap();
    let t0 = Instant::now();
    while std::fs::read_to_string(out.join("episodes.jsonl")).map_or(0, |t| t.lines().count()) == 0 {
        assert!(t0.elapsed() < Duration::from_secs(300), "no episode finished");
        std::thread::sleep(Duration::from_millis(100));
    }
    // SAFETY: kill(2) of our own child.
    unsafe { libc::kill(child.id() as i32, signal) };
    child.wait().unwrap();
    let first = records(&out).len();
    assert!((1..4).contains(&first), "stopped mid-run: {first} records");
    eval_ok(&strs(args));
    let mut recs: Vec<Value> = records(&out).iter().map(without_timing).collect();
    recs.sort_by_key(|r| r["init_state_index"].as_u64());
    recs
}

#[test]
fn a_run_stopped_by_sigint_or_sigkill_resumes_to_the_records_of_an_uninterrupted_run() {
    let tmp = tempfile::tempdir().unwrap();
    let mut calm = run_args(&tmp.path().join("calm"), 2, 4);
    calm[9] = "15".into();
    eval_ok(&strs(&calm));
    let mut expected: Vec<Value> = records(&tmp.path().join("calm")).iter().map(without_timing).collect();
    expected.sort_by_key(|r| r["init_state_index"].as_u64());
    for (name, signal) in [("int", libc::SIGINT), ("kill", libc::SIGKILL)] {
        let mut args = run_args(&tmp.path().join(name), 2, 4);
        args[9] = "15".into();
        let got = interrupted_then_resumed(&args, signal);
        assert_eq!(got.len(), 4, "{name}: no episode lost or duplicated");
        assert_eq!(got, expected, "{name}");
    }
}
