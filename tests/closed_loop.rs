//! Real closed-loop runs through the binary: 1 LIBERO task, 2 init states, a short horizon.

mod common;

use common::{eval, eval_ok, records, without_timing, worker_pids};
use serde_json::Value;

const INSTRUCTION: &str = "pick up the black bowl between the plate and the ramekin and place it on the plate";

fn run_args<'a>(out: &'a str, workers: &'a str, max_steps: &'a str) -> Vec<&'a str> {
    vec!["--suite", "libero-spatial", "--policy", "zero", "--tasks", "0", "--trials", "2", "--workers", workers, "--max-steps", max_steps, "--out", out]
}

#[test]
fn two_workers_write_records_and_tables_resume_and_refuse_another_protocol() {
    let tmp = tempfile::tempdir().unwrap();
    let out_dir = tmp.path().join("run");
    let out = out_dir.to_str().unwrap();
    let stdout = String::from_utf8(eval_ok(&run_args(out, "2", "10")).stdout).unwrap();
    assert!(stdout.contains("| libero-spatial |"), "summary table printed: {stdout}");

    let run: Value = serde_json::from_str(&std::fs::read_to_string(out_dir.join("run.json")).unwrap()).unwrap();
    let hash = run["protocol_hash"].as_str().unwrap().to_string();
    assert_eq!(hash.len(), 12);
    assert!(hash.chars().all(|c| c.is_ascii_hexdigit()));
    assert_eq!(run["protocol"], "openpi");
    assert_eq!(run["packages"]["mujoco"], "2.3.7", "reference stack stamped: {run}");
    assert_eq!(run["packages"]["robosuite"], "1.4.0");

    let recs = records(&out_dir);
    assert_eq!(recs.len(), 2);
    let mut inits: Vec<u64> = recs.iter().map(|r| r["init_state_index"].as_u64().unwrap()).collect();
    inits.sort();
    assert_eq!(inits, [0, 1]);
    for r in &recs {
        assert_eq!(r["suite"], "libero-spatial");
        assert_eq!(r["benchmark"], "libero_spatial");
        assert_eq!(r["task_index"], 0);
        assert_eq!(r["task_name"], INSTRUCTION.replace(' ', "_"));
        assert_eq!(r["instruction"], INSTRUCTION);
        assert_eq!(r["seed"], 7);
        // The zero policy holds still: the bowl never reaches the plate.
        assert_eq!(r["success"], false);
        assert_eq!(r["failure_kind"], "policy");
        assert_eq!(r["steps"], 10);
        assert_eq!(r["max_steps"], 10);
        assert_eq!(r["policy"], "zero");
        assert_eq!(r["protocol_hash"], hash.as_str());
        assert!(r["wall_s"].as_f64().unwrap() > 0.0);
        assert_eq!(r["infra_retries"], 0);
    }

    let csv = std::fs::read_to_string(out_dir.join("summary.csv")).unwrap();
    let mut lines = csv.lines();
    let header = lines.next().unwrap();
    for col in ["level", "suite", "task_index", "task_name", "successes", "trials", "success_pct", "wilson95_low_pct", "wilson95_high_pct", "protocol_hash"] {
        assert!(header.split(',').any(|h| h == col), "summary.csv header has {col}: {header}");
    }
    let task_row = lines.find(|l| l.starts_with("task,libero-spatial,0,")).expect("a row for task 0");
    assert!(task_row.contains(",0,2,0,0.0,"), "0 successes of 2 trials: {task_row}");
    assert!(task_row.contains(&hash));
    let json: Value = serde_json::from_str(&std::fs::read_to_string(out_dir.join("summary.json")).unwrap()).unwrap();
    assert_eq!(json["run"]["protocol_hash"], hash.as_str());
    assert_eq!(json["tasks"][0]["trials"], 2);
    let md = std::fs::read_to_string(out_dir.join("summary.md")).unwrap();
    assert!(md.contains(&hash) && md.contains("mujoco 2.3.7"), "summary.md header stamped: {md}");

    // The same command again resumes: nothing is rerun, nothing rewritten.
    let before = std::fs::read(out_dir.join("episodes.jsonl")).unwrap();
    eval_ok(&run_args(out, "2", "10"));
    assert_eq!(std::fs::read(out_dir.join("episodes.jsonl")).unwrap(), before);

    // Another protocol (here a different horizon) in the same folder is refused, in one line.
    let refused = eval(&run_args(out, "2", "11"));
    assert_eq!(refused.status.code(), Some(1));
    let err = String::from_utf8(refused.stderr).unwrap();
    assert_eq!(err.trim_end().lines().count(), 1, "one error line: {err}");
    assert!(err.starts_with("error: ") && err.contains("protocol"), "{err}");
    assert_eq!(std::fs::read(out_dir.join("episodes.jsonl")).unwrap(), before);
}

#[test]
fn the_same_episodes_give_identical_records_whatever_the_worker_count() {
    let tmp = tempfile::tempdir().unwrap();
    let (a, b) = (tmp.path().join("a"), tmp.path().join("b"));
    // One worker runs both episodes in one env (the second after the first); two workers run
    // one each in fresh envs. Records must not depend on that.
    eval_ok(&run_args(a.to_str().unwrap(), "1", "15"));
    eval_ok(&run_args(b.to_str().unwrap(), "2", "15"));
    let key = |r: &Value| r["init_state_index"].as_u64().unwrap();
    let mut ra = records(&a);
    let mut rb = records(&b);
    ra.sort_by_key(key);
    rb.sort_by_key(key);
    assert_eq!(ra.len(), 2);
    for (x, y) in ra.iter().zip(&rb) {
        assert_eq!(without_timing(x), without_timing(y));
    }
    // The fingerprint is a real trajectory end, not a default.
    assert_ne!(ra[0]["final_eef_pos"], ra[1]["final_eef_pos"]);
}


#[test]
fn a_worker_killed_mid_episode_is_replaced_and_the_episode_rerun() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("run");
    let args = ["--suite", "libero-spatial", "--policy", "zero", "--tasks", "0", "--trials", "1", "--workers", "1", "--max-steps", "20"];
    let mut child = std::process::Command::new(common::bin())
        .args(args)
        .arg("--out")
        .arg(&out)
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    // Wait for the worker, let it start Python and begin building the env, then kill it.
    let t0 = std::time::Instant::now();
    let victim = loop {
        if let Some(&pid) = worker_pids(child.id()).first() {
            break pid;
        }
        assert!(t0.elapsed().as_secs() < 60, "no worker appeared");
        std::thread::sleep(std::time::Duration::from_millis(100));
    };
    std::thread::sleep(std::time::Duration::from_secs(4));
    // SAFETY: plain kill(2) of a process this test saw as our child's worker.
    assert_eq!(unsafe { libc::kill(victim, libc::SIGKILL) }, 0);
    let status = child.wait().unwrap();
    let mut stderr = String::new();
    std::io::Read::read_to_string(&mut child.stderr.take().unwrap(), &mut stderr).unwrap();
    assert!(status.success(), "{stderr}");
    assert!(stderr.contains("worker failure"), "the failure is reported: {stderr}");
    let recs = records(&out);
    assert_eq!(recs.len(), 1);
    // Rerun from scratch in a fresh worker: a normal episode that remembers the retry.
    assert_eq!(recs[0]["infra_retries"], 1);
    assert_eq!(recs[0]["failure_kind"], "policy");
    assert_eq!(recs[0]["steps"], 20);
}

#[test]
fn lerobot_and_libero_official_protocols_run_closed_loop_with_their_own_seeds() {
    let tmp = tempfile::tempdir().unwrap();
    for (protocol, trials, seeds) in [("lerobot", "2", vec![1000, 1001]), ("libero-official", "1", vec![10000])] {
        let out = tmp.path().join(protocol);
        let args = ["--suite", "libero-goal", "--policy", "zero", "--tasks", "1", "--trials", trials, "--workers", "1", "--max-steps", "3"];
        let mut args = args.to_vec();
        args.extend(["--rerun", "off", "--protocol", protocol, "--out", out.to_str().unwrap()]);
        eval_ok(&args);
        let mut recs = records(&out);
        recs.sort_by_key(|r| r["init_state_index"].as_u64());
        let got: Vec<u64> = recs.iter().map(|r| r["seed"].as_u64().unwrap()).collect();
        assert_eq!(got, seeds, "{protocol} seeds");
        for r in &recs {
            assert_eq!(r["protocol"], protocol);
            assert_eq!(r["steps"], 3);
            assert_eq!(r["failure_kind"], "policy");
        }
    }
}
