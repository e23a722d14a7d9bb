//! The episode plan: a run's suites × tasks × init states expanded into episodes, in the
//! order the tables list them, each with its seed, step limit and fixture poses; what a worker
//! is sent to start one, and the per-call noise seed that makes results independent of
//! worker count and order.

use std::path::{Path, PathBuf};

use anyhow::Result;
use geopredict_envs::messages::{EnvSpec, ExpertSpec, FixturePose, KitchenSpec, Rendering, ResetRequest};

use super::{Protocol, Suite};

/// One episode to run.
#[derive(Debug, Clone, PartialEq)]
pub struct EpisodePlan {
    pub suite: String,
    /// A perturbed suite's axis (`Suite::axis`), carried into the record.
    pub axis: Option<String>,
    pub env: EnvSpec,
    pub init_state_index: usize,
    pub seed: u64,
    pub max_steps: usize,
    /// Where the protocol's fixture table puts the fixtures for this init state (or empty).
    pub fixtures: Vec<FixturePose>,
    /// A RoboCasa trial (`init_state_index` is then the trial index): the worker builds this
    /// env instead of resetting a LIBERO task.
    pub kitchen: Option<KitchenTrial>,
}

/// One RoboCasa trial of a plan.
#[derive(Debug, Clone, PartialEq)]
pub struct KitchenTrial {
    /// The paper's (v0.2) task name, which records and tables use whatever version runs it.
    pub task: String,
    pub spec: KitchenSpec,
}

/// The `--init-states` file of task `task`: `{task}` in the path stands for the task index
/// (one file per task: fresh states are drawn per task), a path without it serves every task.
pub fn init_states_file_for(file: &Path, task: usize) -> PathBuf {
    PathBuf::from(file.to_string_lossy().replace("{task}", &task.to_string()))
}

/// Expands suites × tasks × init states into episodes, in the order the tables list them.
pub fn plan_episodes(
    protocol: &Protocol,
    suites: &[Suite],
    tasks: Option<&[usize]>,
    init_states: std::ops::Range<usize>,
    init_states_file: Option<&PathBuf>,
) -> Result<Vec<EpisodePlan>> {
    let mut plan = Vec::new();
    for suite in suites {
        let task_list: Vec<usize> = match tasks {
            Some(t) => t.to_vec(),
            None => (0..suite.tasks).collect(),
        };
        let max_steps = protocol.max_steps(&suite.limits_benchmark()?)?;
        let fixture_table = match suite.has_fixtures() {
            true => protocol.fixture_table(&suite.benchmark)?,
            false => None,
        };
        for &task_index in &task_list {
            let env = EnvSpec {
                benchmark: suite.benchmark.clone(),
                task_index,
                render_size: protocol.render_size,
                cameras: protocol.cameras.clone(),
                hard_reset: protocol.hard_reset,
                fast_render: protocol.fast_render,
                init_states_file: init_states_file.map(|f| init_states_file_for(f, task_index)),
                instruction_task: None,
                bddl_instruction: suite.bddl_instruction(),
            };
            for init_state_index in init_states.clone() {
                plan.push(EpisodePlan {
                    suite: suite.name.clone(),
                    axis: suite.axis.clone(),
                    env: env.clone(),
                    init_state_index,
                    seed: protocol.episode_seed(init_state_index),
                    max_steps,
                    fixtures: match &fixture_table {
                        Some(t) => t.poses(task_index, init_state_index)?,
                        None => Vec::new(),
                    },
                    kitchen: None,
                });
            }
        }
    }
    Ok(plan)
}

/// `--instruction-shift k`: each LIBERO episode of task t is prompted with task (t + k) mod n's
/// instruction, n its suite's task count, in t's own scene and judged by t's own goal.
pub fn shift_instructions(plan: &mut [EpisodePlan], suites: &[Suite], shift: usize) {
    for ep in plan.iter_mut().filter(|ep| ep.kitchen.is_none()) {
        let n = suites.iter().find(|s| s.benchmark == ep.env.benchmark).map_or(0, |s| s.tasks);
        ep.env.instruction_task = (shift % n.max(1) != 0).then(|| (ep.env.task_index + shift) % n);
    }
}

/// What a worker is sent to start `plan`'s episode under `protocol`.
pub fn reset_request(protocol: &Protocol, plan: &EpisodePlan, expert: Option<ExpertSpec>, rendering: Rendering) -> ResetRequest {
    ResetRequest {
        env: plan.env.clone(),
        init_state_index: plan.init_state_index,
        seed: plan.seed,
        reset_sim_data: protocol.reset_sim_data,
        wait_steps: protocol.wait_steps,
        wait_action: protocol.wait_action.clone(),
        expert,
        fixtures: plan.fixtures.clone(),
        rendering,
    }
}

/// Noise seed of one policy request: a function of the episode and the replan index only, so
/// results do not depend on worker count, batching or order. (SplitMix64 mixing.)
pub fn noise_seed(plan: &EpisodePlan, replan_index: u64) -> u64 {
    let mut x = 0x9E37_79B9_7F4A_7C15u64;
    for v in [plan.env.task_index as u64, plan.init_state_index as u64, plan.seed, replan_index] {
        x ^= v.wrapping_add(0x9E37_79B9_7F4A_7C15).wrapping_add(x << 6).wrapping_add(x >> 2);
        x = (x ^ (x >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        x = (x ^ (x >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        x ^= x >> 31;
    }
    for b in plan.env.benchmark.bytes() {
        x = (x ^ b as u64).wrapping_mul(0x100_0000_01B3);
    }
    x
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::protocol::resolve_suites;

    #[test]
    fn plan_is_suites_then_tasks_then_init_states_in_order() {
        let p = Protocol::load("openpi").unwrap();
        let plan = plan_episodes(&p, &resolve_suites("libero").unwrap(), Some(&[3, 1]), 0..2, None).unwrap();
        assert_eq!(plan.len(), 4 * 2 * 2);
        let firsts: Vec<(usize, usize)> = plan[..4].iter().map(|e| (e.env.task_index, e.init_state_index)).collect();
        assert_eq!(firsts, [(3, 0), (3, 1), (1, 0), (1, 1)]);
        assert_eq!(plan[0].max_steps, 220);
        assert_eq!(plan.last().unwrap().env.benchmark, "libero_10");
        assert_eq!(plan.last().unwrap().max_steps, 520);
    }

    #[test]
    fn each_episode_carries_its_init_states_fixtures_to_the_worker() {
        let openpi = Protocol::load("openpi").unwrap();
        let table = openpi.fixture_table("libero_goal").unwrap().unwrap();
        let plan = plan_episodes(&openpi, &resolve_suites("libero-goal").unwrap(), Some(&[2]), 3..5, None).unwrap();
        for e in &plan {
            assert_eq!(e.fixtures, table.poses(2, e.init_state_index).unwrap());
            assert_eq!(reset_request(&openpi, e, None, Rendering::RGB).fixtures, e.fixtures);
        }
        assert_ne!(plan[0].fixtures, plan[1].fixtures, "libero_goal's fixtures move between episodes");
        let fresh = plan_episodes(&Protocol::load("openpi-fresh").unwrap(), &resolve_suites("libero-goal").unwrap(), Some(&[2]), 3..5, None).unwrap();
        assert!(fresh.iter().all(|e| e.fixtures.is_empty()));
        // Init states past openpi's 50 have no table entry: refused when the run is planned.
        let err = plan_episodes(&openpi, &resolve_suites("libero-goal").unwrap(), Some(&[2]), 49..51, None).unwrap_err().to_string();
        assert!(err.contains("init state 50 of libero_goal task 2 has no openpi fixture placement"), "{err}");
    }

    #[test]
    fn noise_seed_depends_on_episode_and_replan_only() {
        let p = Protocol::load("openpi").unwrap();
        let plan = plan_episodes(&p, &resolve_suites("libero-goal").unwrap(), Some(&[0]), 0..2, None).unwrap();
        assert_eq!(noise_seed(&plan[0], 3), noise_seed(&plan[0].clone(), 3));
        assert_ne!(noise_seed(&plan[0], 3), noise_seed(&plan[0], 4));
        assert_ne!(noise_seed(&plan[0], 0), noise_seed(&plan[1], 0));
    }

    #[test]
    fn a_perturbed_suite_runs_under_its_originals_step_limits_without_a_fixture_table() {
        for name in ["openpi", "lerobot", "libero-official"] {
            let p = Protocol::load(name).unwrap();
            let plan = plan_episodes(&p, &resolve_suites("libero-object-task").unwrap(), Some(&[3]), 0..2, None).unwrap();
            assert_eq!(plan[0].max_steps, p.max_steps("libero_object").unwrap(), "{name}");
            assert_eq!((plan[0].env.benchmark.as_str(), plan[0].suite.as_str(), plan[0].axis.as_deref()), ("libero_object_task", "libero-object-task", Some("task")));
            assert!(plan.iter().all(|e| e.fixtures.is_empty()));
        }
        // The originals keep their own tables; no perturbed suite borrows one.
        let openpi = Protocol::load("openpi").unwrap();
        assert!(openpi.fixture_table("libero_object_task").is_err());
        let original = plan_episodes(&openpi, &resolve_suites("libero-goal").unwrap(), Some(&[2]), 3..4, None).unwrap();
        assert!(!original[0].fixtures.is_empty() && original[0].axis.is_none());
    }

}
