//! LIBERO-PRO's perturbed LIBERO-object suites through the real workers (docs/robustness.md):
//! one episode of each runnable axis, and the refusal of one that cannot run.

mod common;

use common::{eval, eval_ok, records};

#[test]
fn one_episode_of_each_runnable_libero_object_axis_runs_and_its_record_names_suite_and_axis() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("pro");
    eval_ok(&[
        "--suite", "libero-object-pro", "--tasks", "0", "--trials", "1", "--policy", "zero",
        "--max-steps", "3", "--rerun", "off", "--out", out.to_str().unwrap(),
    ]);
    let recs = records(&out);
    let mut got: Vec<(String, String, String)> = recs
        .iter()
        .map(|r| (r["suite"].as_str().unwrap().into(), r["benchmark"].as_str().unwrap().into(), r["axis"].as_str().unwrap().into()))
        .collect();
    got.sort();
    let want: Vec<(String, String, String)> = ["lan", "object", "swap", "task", "with_mug", "with_yellow_book"]
        .iter()
        .map(|a| (format!("libero-object-{}", a.replace('_', "-")), format!("libero_object_{a}"), a.to_string()))
        .collect();
    assert_eq!(got, want);
    for r in &recs {
        assert!(r["failure_kind"].is_null() || r["failure_kind"] == "policy", "a real episode, not an infra failure: {r}");
        assert_eq!(r["steps"], 3, "{r}");
        assert_eq!(r["max_steps"], 3, "{r}");
    }
    // The axes change what they say they change: the language axis rewords the instruction,
    // the task axis prompts another object's pick-and-place in the same scene.
    let instruction = |axis: &str| recs.iter().find(|r| r["axis"] == axis).unwrap()["instruction"].as_str().unwrap().to_lowercase();
    assert!(instruction("lan").contains("alphabet soup") && !instruction("lan").starts_with("pick up the alphabet soup"), "{}", instruction("lan"));
    assert!(!instruction("task").contains("alphabet soup"), "{}", instruction("task"));
    let table = std::fs::read_to_string(out.join("summary.md")).unwrap();
    assert!(table.contains("libero-object-swap") && table.contains("libero-object-with-mug"), "{table}");
}

#[test]
fn a_suite_the_installed_package_cannot_build_is_refused_in_one_line_before_anything_starts() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("never");
    let o = eval(&["--suite", "libero-object-with-red-box", "--policy", "zero", "--out", out.to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(1), "{o:?}");
    let err = String::from_utf8(o.stderr).unwrap();
    assert_eq!(err.trim_end().lines().count(), 1, "{err}");
    assert!(err.contains("red_box.xml") && err.contains("docs/robustness.md"), "{err}");
    assert!(!out.exists(), "nothing was written");
}
