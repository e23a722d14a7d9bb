//! `preflight` through the binary: the settled first observations of a few init states match
//! the golden file committed for the pinned stack; a perturbed init state is named; a missing
//! golden file is one clear error before any worker starts.

mod common;

use common::{eval, python};

#[test]
fn preflight_passes_on_the_pinned_stack_and_names_a_perturbed_init_state() {
    let args = ["preflight", "--suite", "libero-object", "--tasks", "0", "--trials", "2", "--workers", "1"];
    let out = eval(&args);
    let stdout = String::from_utf8_lossy(&out.stdout).to_string();
    if out.status.success() {
        assert!(stdout.contains("all 2 settled first observations match"), "{stdout}");
    } else {
        // The Python stack is pinned, the system's OpenGL (Mesa) is not: on another renderer the
        // pixels may differ while the simulator state must not.
        let drift: Vec<&str> = stdout.lines().filter(|l| l.starts_with("drift:")).collect();
        assert!(!drift.is_empty() && drift.iter().all(|l| l.ends_with("pixels only differs from the golden")), "preflight on the pinned stack: {stdout}{}", String::from_utf8_lossy(&out.stderr));
        eprintln!("note: this machine renders other pixels than the golden's (another Mesa?); the simulator state matches");
    }

    // The benchmark's own init states of task 0, with init state 1's first object moved 2 cm
    // (flattened sim state: time, then the robot's 9 qpos, then the objects' free joints).
    let tmp = tempfile::tempdir().unwrap();
    let npy = tmp.path().join("perturbed.npy");
    let script = format!(
        "import numpy as np\nfrom libero.libero import benchmark\n\
         s = np.array(benchmark.get_benchmark_dict()['libero_object']().get_task_init_states(0))\n\
         s[1, 10] += 0.02\nnp.save({:?}, s)\n",
        npy.to_str().unwrap()
    );
    let made = std::process::Command::new(python().python()).args(["-c", &script]).output().unwrap();
    assert!(made.status.success(), "{}", String::from_utf8_lossy(&made.stderr));
    let mut perturbed = args.to_vec();
    perturbed.extend(["--init-states", npy.to_str().unwrap()]);
    let out = eval(&perturbed);
    assert_eq!(out.status.code(), Some(1));
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(stdout.contains("drift: libero_object task 0 init state 1: simulator state differs"), "{stdout}");
    assert!(!stdout.contains("init state 0: simulator state"), "init state 0's state is untouched: {stdout}");
    let err = String::from_utf8_lossy(&out.stderr);
    let last = err.trim_end().lines().last().unwrap_or("");
    assert!(last.starts_with("error: preflight: ") && last.contains(" of 2 settled first observations differ"), "{err}");

    // No golden file for the stack: one line saying how to make one, nothing started.
    let out = eval(&["preflight", "--suite", "libero-object", "--tasks", "0", "--trials", "1", "--golden", tmp.path().to_str().unwrap()]);
    assert_eq!(out.status.code(), Some(1));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("no golden file") && err.contains("--write-golden") && err.trim_end().lines().count() == 1, "{err}");
}
