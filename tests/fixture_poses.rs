//! The `openpi` protocol reproduces openpi's own episode sequence (one env per task seeded once,
//! a hard reset per episode, so fixtures move from episode to episode) for any init state in any
//! order; `openpi-fresh` keeps every episode at the first episode's fixtures.

mod common;

use geopredict_envs::messages::{Observation, Rendering};
use geopredict_harness::protocol::plan::{plan_episodes, reset_request};
use geopredict_harness::protocol::{resolve_suites, Protocol};

const EPISODES: usize = 3;

/// What openpi's client sees first in episodes 0..EPISODES of a task (envs/python/tools/openpi_sequence.py).
struct Reference {
    agentview: Vec<Vec<u8>>,
    wrist: Vec<Vec<u8>>,
    states: Vec<serde_json::Value>,
}

fn openpi_sequence(benchmark: &str, task: usize) -> Reference {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().to_str().unwrap();
    common::python_tool("openpi_sequence.py", &["--benchmark", benchmark, "--task", &task.to_string(), "--episodes", &EPISODES.to_string(), "--out", out]);
    let read = |cam: &str| (0..EPISODES).map(|k| std::fs::read(dir.path().join(format!("{cam}_{k}.rgb"))).unwrap()).collect();
    let states: Vec<serde_json::Value> = serde_json::from_str(&std::fs::read_to_string(dir.path().join("state.json")).unwrap()).unwrap();
    Reference { agentview: read("agentview"), wrist: read("robot0_eye_in_hand"), states }
}

/// The worker's first observations for `inits` of one task under `protocol`, run in that order by one worker.
fn harness_observations(protocol: &str, suite: &str, task: usize, inits: &[usize]) -> Vec<Observation> {
    let protocol = Protocol::load(protocol).unwrap();
    let suites = resolve_suites(suite).unwrap();
    let plan = plan_episodes(&protocol, &suites, Some(&[task]), 0..EPISODES, None).unwrap();
    let resets: Vec<_> = inits.iter().map(|&k| reset_request(&protocol, &plan[k], None, Rendering::RGBD)).collect();
    common::reset_observations(&resets)
}

fn pixels_differing(a: &[u8], b: &[u8]) -> usize {
    assert_eq!(a.len(), b.len());
    a.chunks(3).zip(b.chunks(3)).filter(|(x, y)| x != y).count()
}

fn assert_same_as_openpi(obs: &Observation, reference: &Reference, k: usize, what: &str) {
    let agent = obs.camera("agentview").unwrap();
    let wrist = obs.camera("robot0_eye_in_hand").unwrap();
    assert_eq!(pixels_differing(&agent.rgb, &reference.agentview[k]), 0, "{what}: agentview of episode {k} differs from openpi's");
    assert_eq!(pixels_differing(&wrist.rgb, &reference.wrist[k]), 0, "{what}: wrist image of episode {k} differs from openpi's");
    let state = &reference.states[k];
    let f = |key: &str| -> Vec<f64> { state[key].as_array().unwrap().iter().map(|v| v.as_f64().unwrap()).collect() };
    assert_eq!(obs.eef_pos.to_vec(), f("eef_pos"), "{what}: eef pos of episode {k}");
    assert_eq!(obs.eef_quat_xyzw.to_vec(), f("eef_quat"), "{what}: eef quat of episode {k}");
    assert_eq!(obs.gripper_qpos.to_vec(), f("gripper_qpos"), "{what}: gripper of episode {k}");
}

/// One suite's check: init states in reverse order match openpi's sequence bit for bit, and
/// the fresh-env protocol (the harness's behaviour before fixture tables) does not past episode 0.
fn check(benchmark: &str, suite: &str, task: usize) {
    let reference = openpi_sequence(benchmark, task);
    let inits: Vec<usize> = (0..EPISODES).rev().collect();
    let exact = harness_observations("openpi", suite, task, &inits);
    for (obs, &k) in exact.iter().zip(&inits) {
        assert_same_as_openpi(obs, &reference, k, &format!("{benchmark} task {task}, protocol openpi"));
    }

    // Same init state, episode 0's fixtures: the fixtures alone make the difference.
    let fresh = harness_observations("openpi-fresh", suite, task, &[0, 1]);
    assert_same_as_openpi(&fresh[0], &reference, 0, &format!("{benchmark} task {task}, protocol openpi-fresh"));
    let off = pixels_differing(&fresh[1].camera("agentview").unwrap().rgb, &reference.agentview[1]);
    assert!(off > 100, "{benchmark} task {task}: openpi-fresh's init state 1 should keep episode 0's fixtures, but differs from openpi's episode 1 in only {off} pixels");
}

#[test]
fn openpi_protocol_matches_openpis_sequence_on_libero_spatial() {
    check("libero_spatial", "libero-spatial", 0);
}

#[test]
fn openpi_protocol_matches_openpis_sequence_on_libero_goal() {
    check("libero_goal", "libero-goal", 0);
}
