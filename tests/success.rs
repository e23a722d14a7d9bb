//! Success detection is the simulator's: an init state whose goal already holds is recorded as
//! a success, and the same task from its own init state (zero policy) as a policy failure.

mod common;

use common::{eval_ok, python_tool, records};

#[test]
fn goal_state_records_success_and_benchmark_state_records_failure() {
    let tmp = tempfile::tempdir().unwrap();
    let goal = tmp.path().join("goal.npy");
    // The bowl of libero_spatial task 0 placed on the plate through the MuJoCo state; the tool
    // itself refuses to write a state in which LIBERO's goal check does not hold.
    python_tool("make_goal_state.py", &["--benchmark", "libero_spatial", "--task", "0", "--out", goal.to_str().unwrap()]);

    let common_args = ["--suite", "libero-spatial", "--policy", "zero", "--tasks", "0", "--trials", "1", "--workers", "1", "--max-steps", "10"];
    let solved = tmp.path().join("solved");
    let mut args = common_args.to_vec();
    args.extend(["--init-states", goal.to_str().unwrap(), "--out", solved.to_str().unwrap()]);
    eval_ok(&args);
    let rec = &records(&solved)[0];
    assert_eq!(rec["success"], true, "{rec}");
    assert_eq!(rec["failure_kind"], serde_json::Value::Null);
    // done arrives on the first executed step, not at the horizon.
    assert_eq!(rec["steps"], 1, "{rec}");

    let unsolved = tmp.path().join("unsolved");
    let mut args = common_args.to_vec();
    args.extend(["--out", unsolved.to_str().unwrap()]);
    eval_ok(&args);
    let rec = &records(&unsolved)[0];
    assert_eq!(rec["success"], false, "{rec}");
    assert_eq!(rec["failure_kind"], "policy");
    assert_eq!(rec["steps"], 10);
}

#[test]
fn fresh_init_states_from_liberos_sampler_run_as_episodes_the_benchmark_never_had() {
    let tmp = tempfile::tempdir().unwrap();
    let fresh = tmp.path().join("fresh.npy");
    // The tool itself refuses a state equal to one of the benchmark's 50.
    let out = python_tool("make_init_states.py", &["--benchmark", "libero_object", "--task", "0", "--n", "2", "--seed", "1000", "--out", fresh.to_str().unwrap()]);
    assert!(String::from_utf8_lossy(&out.stdout).contains("2 init states"), "{out:?}");
    let run = tmp.path().join("run");
    eval_ok(&[
        "--suite", "libero-object", "--policy", "zero", "--tasks", "0", "--trials", "2", "--workers", "1", "--max-steps", "2",
        "--init-states", fresh.to_str().unwrap(), "--rerun", "off", "--out", run.to_str().unwrap(),
    ]);
    let recs = records(&run);
    assert_eq!(recs.iter().map(|r| r["init_state_index"].as_u64().unwrap()).collect::<Vec<_>>(), vec![0, 1]);
    // Two draws place the arm differently (the joints' initialization noise), so they are two episodes.
    assert_ne!(recs[0]["final_eef_pos"], recs[1]["final_eef_pos"]);

    // One file per task: `{task}` in the path. Task 1's episode of the templated run is the
    // episode of task 1's own file.
    let root = geopredict_envs::pyenv::project_root().join("tasks/init_states");
    for t in [0, 1] {
        std::fs::copy(root.join(format!("libero-object-{t}-fresh-1000.npy")), tmp.path().join(format!("fresh-{t}.npy"))).unwrap();
    }
    let template = tmp.path().join("fresh-{task}.npy");
    let base = ["--suite", "libero-object", "--policy", "zero", "--trials", "1", "--workers", "1", "--max-steps", "2", "--rerun", "off"];
    let (both, own) = (tmp.path().join("both"), tmp.path().join("own"));
    eval_ok(&[&base[..], &["--tasks", "0,1", "--init-states", template.to_str().unwrap(), "--out", both.to_str().unwrap()]].concat());
    let task1 = tmp.path().join("fresh-1.npy");
    eval_ok(&[&base[..], &["--tasks", "1", "--init-states", task1.to_str().unwrap(), "--out", own.to_str().unwrap()]].concat());
    let by_task: Vec<_> = records(&both).into_iter().filter(|r| r["task_index"] == 1).collect();
    assert_eq!(by_task.len(), 1);
    assert_eq!(by_task[0]["final_eef_pos"], records(&own)[0]["final_eef_pos"], "task 1 did not run from its own file");
    // A task without its file is refused before anything runs, naming the file.
    let missing = tmp.path().join("missing");
    let out = common::eval(&[&base[..], &["--tasks", "0,2", "--init-states", template.to_str().unwrap(), "--out", missing.to_str().unwrap()]].concat());
    assert!(!out.status.success() && String::from_utf8_lossy(&out.stderr).contains("fresh-2.npy"), "{}", String::from_utf8_lossy(&out.stderr));
    assert!(!missing.exists());
}
