//! Rendering only what is read (docs/architecture.md, "Rendering only what is read"): the
//! same episodes with skipped renders and with every frame rendered (`--render-every-step`)
//! give the same records, final MuJoCo states and policy inputs, and a failure that
//! `--rerun failures` keeps is re-simulated into a recording equal to a live one.

mod common;

use std::sync::{Arc, Mutex};

use clap::Parser;
use common::{eval_ok, records, rerun_cli, without_timing};
use geopredict_harness::cli::Cli;
use geopredict_policy::{Policy, PolicyObservation, PolicyOutput};
use serde_json::Value;

/// A real policy whose every input is kept, to compare what two runs fed it.
struct Capturing {
    inner: Box<dyn Policy>,
    seen: Arc<Mutex<Vec<PolicyObservation>>>,
}

impl Policy for Capturing {
    fn name(&self) -> &str {
        self.inner.name()
    }
    fn infer(&mut self, batch: &[PolicyObservation]) -> anyhow::Result<Vec<PolicyOutput>> {
        self.seen.lock().unwrap().extend(batch.iter().cloned());
        self.inner.infer(batch)
    }
    fn image_keys(&self) -> Option<&[String]> {
        self.inner.image_keys()
    }
}

/// Runs `args` in-process with the spec's policy wrapped; returns every input it was fed, in
/// call order per episode (one worker: calls arrive in episode order).
fn run_capturing(args: &[&str]) -> Vec<PolicyObservation> {
    let cli = Cli::try_parse_from([&["geopredict-eval"], args].concat()).unwrap();
    let spec = cli.run.lower().unwrap();
    let (inner, hash) = geopredict_harness::run::make_policy(&spec).unwrap();
    let seen = Arc::new(Mutex::new(Vec::new()));
    let policy: Box<dyn Policy> = Box::new(Capturing { inner, seen: seen.clone() });
    std::env::set_var("GEOPREDICT_WORKER_EXE", common::bin());
    let plan = geopredict_harness::run::plan(&spec).unwrap();
    let interrupted = Arc::new(std::sync::atomic::AtomicBool::new(false));
    let ev = geopredict_harness::run::evaluate_plan_with(&spec, plan, Some((policy, hash)), interrupted, false).unwrap();
    assert_eq!(ev.all_infra, None);
    let seen = seen.lock().unwrap().clone();
    seen
}

/// A record without timing or the render count, which is what the two modes differ in.
fn outcome(r: &Value) -> Value {
    let mut r = without_timing(r);
    r.as_object_mut().unwrap().remove("frames_rendered").expect("records count rendered frames");
    r
}

fn frames(r: &Value) -> u64 {
    r["frames_rendered"].as_u64().unwrap_or_else(|| panic!("no frames_rendered in {r}"))
}

#[test]
fn skipped_renders_give_the_records_final_states_and_policy_inputs_of_rendering_every_step() {
    let tmp = tempfile::tempdir().unwrap();
    let ckpt = geopredict_envs::pyenv::project_root().join("checkpoints/geopredict-small-libero-object");
    let ckpt = ckpt.to_str().unwrap();
    // The one-seed GeoPredict at pi0's N(0, 1) sampler: a noisy policy that moves the arm and
    // reads its keypoint history, on two held-out init states.
    let args = |out: &str, every: bool| {
        let mut a = vec!["--suite", "libero-object", "--tasks", "0", "--first-trial", "40", "--trials", "2", "--workers", "1"];
        a.extend(["--policy", "geopredict", "--checkpoint", ckpt, "--max-steps", "30", "--rerun", "off", "--out", out]);
        a.extend(every.then_some("--render-every-step"));
        a.into_iter().map(str::to_string).collect::<Vec<_>>()
    };
    let (fast_dir, every_dir) = (tmp.path().join("fast"), tmp.path().join("every"));
    let fast_args = args(fast_dir.to_str().unwrap(), false);
    let every_args = args(every_dir.to_str().unwrap(), true);
    let fast_inputs = run_capturing(&fast_args.iter().map(String::as_str).collect::<Vec<_>>());
    let every_inputs = run_capturing(&every_args.iter().map(String::as_str).collect::<Vec<_>>());

    // 30 steps are 6 calls per episode; every input byte-equal, images included.
    assert_eq!(fast_inputs.len(), 12);
    assert_eq!(every_inputs.len(), 12);
    for (k, (a, b)) in fast_inputs.iter().zip(&every_inputs).enumerate() {
        assert!(a.images.len() == 2 && a.images.iter().all(|i| i.rgb.len() == 224 * 224 * 3), "call {k}: two 224 px inputs");
        assert!(a == b, "call {k}: the policy's inputs differ between skipped renders and every frame rendered");
    }
    assert_ne!(fast_inputs[1].keypoints, fast_inputs[5].keypoints, "the arm moved: a test of more than a still scene");

    let (fast, every) = (records(&fast_dir), records(&every_dir));
    assert_eq!(fast.len(), 2);
    for (a, b) in fast.iter().zip(&every) {
        assert_eq!(outcome(a), outcome(b), "identical records, final MuJoCo state included");
        assert!(a["final_state_sha256"].as_str().is_some_and(|h| h.len() == 64), "{a}");
        // The settled reset state and the last step of each of the 6 requests, two cameras.
        assert_eq!(frames(a), 2 * (1 + 6), "{a}");
        // Every step of it: the reset's and the init state's forced samples, 10 wait steps, 30 steps.
        assert_eq!(frames(b), 2 * (2 + 10 + 30), "{b}");
    }
}

/// Whether two recordings hold the same data, by the pinned rerun CLI: each is compacted
/// (`rrd optimize`: the chunking of a recording depends on how fast it was logged), then
/// `rrd compare --unordered` (the `log_time` timeline aside).
fn same_recording(a: &std::path::Path, b: &std::path::Path) -> (bool, String) {
    let optimized = |p: &std::path::Path| {
        let out = p.with_extension("optimized.rrd");
        let run = std::process::Command::new(rerun_cli()).args(["rrd", "optimize"]).arg(p).arg("-o").arg(&out).output().unwrap();
        assert!(run.status.success(), "rrd optimize {}: {}", p.display(), String::from_utf8_lossy(&run.stderr));
        out
    };
    let (a, b) = (optimized(a), optimized(b));
    let out = std::process::Command::new(rerun_cli()).args(["rrd", "compare", "--unordered"]).arg(&a).arg(&b).output().unwrap();
    let text: String = format!("{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr)).chars().take(3000).collect();
    (out.status.success(), text)
}

#[test]
fn a_kept_failure_is_re_simulated_into_the_recording_of_rendering_every_step_and_a_success_renders_only_what_is_read() {
    let tmp = tempfile::tempdir().unwrap();
    // The zero policy fails: `--rerun failures` keeps the recordings of init states 0 and 1.
    let run = |name: &str, extra: &[&str]| {
        let out = tmp.path().join(name);
        let mut a = vec!["--suite", "libero-object", "--policy", "zero", "--tasks", "0", "--trials", "2", "--workers", "1", "--max-steps", "12"];
        a.extend(["--rerun", "failures", "--out", out.to_str().unwrap()]);
        a.extend(extra);
        eval_ok(&a);
        out
    };
    let fast = run("fast", &[]);
    let every = run("every", &["--render-every-step"]);
    for (f, e) in records(&fast).iter().zip(&records(&every)) {
        assert_eq!(outcome(f), outcome(e));
        assert_eq!(f["success"], false);
        assert!(f.get("recording_mismatch").is_none(), "the re-simulation reproduced the episode: {f}");
        // The episode itself rendered only its policy's frames (the replay is not counted).
        assert_eq!(frames(f), 2 * (1 + 3), "{f}");
    }
    let rrd = |dir: &std::path::Path, init: usize| dir.join(format!("recordings/libero-object_task00_init{init:02}.rrd"));
    for init in [0, 1] {
        let (same, diff) = same_recording(&rrd(&fast, init), &rrd(&every, init));
        assert!(same, "init state {init}: the re-simulated recording differs from the one recorded live:\n{diff}");
    }
    // The comparison tells episodes apart.
    assert!(!same_recording(&rrd(&fast, 0), &rrd(&every, 1)).0, "init states 0 and 1 compared equal");

    // The scripted expert succeeds: nothing is kept, and it rendered only the settled reset
    // state and the last step of each of its full 5-step requests.
    let out = tmp.path().join("expert");
    eval_ok(&["--suite", "libero-object", "--tasks", "0", "--trials", "1", "--workers", "1", "--policy", "expert", "--out", out.to_str().unwrap()]);
    let r = &records(&out)[0];
    assert_eq!(r["success"], true, "{r}");
    let steps = r["steps"].as_u64().unwrap();
    assert!(steps > 50, "{r}");
    // A request that ends at `done` before its last step sends no frames back, so none render.
    assert_eq!(frames(r), 2 * (1 + steps / 5), "{r}");
    assert_eq!(std::fs::read_dir(out.join("recordings")).unwrap().count(), 0, "a success leaves no recording");
}
