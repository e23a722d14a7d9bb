//! Runs a plan of episodes across the worker pool: task → worker → observation → policy →
//! action chunk → worker → episode record.
//!
//! One thread, one loop: events from all workers arrive on one channel; whenever no event is
//! waiting, every worker that needs actions is served by a single batched policy call.

use std::collections::VecDeque;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use anyhow::{bail, Context, Result};
use geopredict_envs::messages::{
    EnvSpec, ExpertSpec, FromWorker, Observation, ResetRequest, StepActions, StepRequest, TaskInfo, ToWorker, WORKER_PROTOCOL_VERSION,
};
use geopredict_envs::pyenv::PythonEnv;
use geopredict_policy::Policy;
use indicatif::{ProgressBar, ProgressStyle};

use crate::dataset::DatasetWriter;
use crate::protocol::{Protocol, Suite};
use crate::recording::{episode_file_stem, Recorder, RecorderMsg};
use crate::records::{EpisodeRecord, FailureKind, RunDir};
use crate::transform::policy_observation;
use crate::workers::{Event, WorkerPool};

/// A worker failure is retried this many times before the episode is recorded as `infra`.
pub const MAX_INFRA_RETRIES: u32 = 2;

/// One episode to run.
#[derive(Debug, Clone, PartialEq)]
pub struct EpisodePlan {
    pub suite: String,
    pub env: EnvSpec,
    pub init_state_index: usize,
    pub seed: u64,
    pub max_steps: usize,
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
        let max_steps = protocol.max_steps(&suite.benchmark)?;
        for &task_index in &task_list {
            let env = EnvSpec {
                benchmark: suite.benchmark.clone(),
                task_index,
                render_size: protocol.render_size,
                cameras: protocol.cameras.clone(),
                hard_reset: protocol.hard_reset,
                fast_render: protocol.fast_render,
                init_states_file: init_states_file.cloned(),
            };
            for init_state_index in init_states.clone() {
                plan.push(EpisodePlan {
                    suite: suite.name.clone(),
                    env: env.clone(),
                    init_state_index,
                    seed: protocol.episode_seed(init_state_index),
                    max_steps,
                });
            }
        }
    }
    Ok(plan)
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

struct Running {
    plan: EpisodePlan,
    task: Option<TaskInfo>,
    started: Instant,
    started_at: f64,
    env_build_s: f64,
    steps: usize,
    replans: u64,
    infra_retries: u32,
    last_eef: [f64; 3],
    /// Recording id (unique per attempt) and the actions of the last step request, to log.
    rec_id: u64,
    sent: Vec<Vec<f32>>,
    /// Keypoints at this episode's earlier policy calls, oldest first (GeoPredict's history).
    keypoint_history: Vec<Vec<[f32; 3]>>,
}

/// Past policy calls whose keypoints are kept per episode: GeoPredict reads its
/// `history_len` (16 by default) of them; this bounds memory for any config.
const MAX_KEYPOINT_HISTORY: usize = 256;

enum Slot {
    Starting,
    Idle,
    Busy(Box<Running>),
    /// Has an observation and waits for the policy.
    NeedsActions(Box<Running>, Box<Observation>),
}

pub struct RunOutcome {
    pub new_records: Vec<EpisodeRecord>,
    pub interrupted: bool,
    pub packages: std::collections::BTreeMap<String, String>,
}

/// Who chooses the actions.
pub enum Actor<'a> {
    /// A policy fed through the protocol's observation transform, batched across workers.
    Policy(&'a mut dyn Policy),
    /// The privileged scripted expert that runs inside each worker (`envs/python/libero_expert.py`).
    Expert(ExpertSettings),
}

/// The expert's settings for a run; each episode's expert is seeded from its plan.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ExpertSettings {
    pub noise_std: f64,
    pub randomize: bool,
}

pub struct Orchestrator<'a> {
    pub protocol: &'a Protocol,
    pub protocol_hash: String,
    pub actor: Actor<'a>,
    /// The policy as records name it (see [`crate::run::policy_id`]).
    pub policy_id: String,
    pub python: &'a PythonEnv,
    pub workers: usize,
    pub interrupted: Arc<AtomicBool>,
    pub show_progress: bool,
    /// Per-episode recordings, when asked for.
    pub recorder: Option<&'a Recorder>,
    /// `geopredict-eval record`: every step of every episode, successful ones kept.
    pub dataset: Option<&'a mut DatasetWriter>,
    pub next_rec_id: std::cell::Cell<u64>,
}

impl Orchestrator<'_> {
    /// Runs every planned episode not already in `run_dir`, appending records as they finish.
    pub fn run(&mut self, plan: Vec<EpisodePlan>, run_dir: &mut RunDir) -> Result<RunOutcome> {
        let done = run_dir.done_keys();
        let total = plan.len();
        let mut queue: VecDeque<(EpisodePlan, u32)> = plan
            .into_iter()
            .filter(|p| !done.contains(&(p.env.benchmark.clone(), p.env.task_index, p.init_state_index)))
            .map(|p| (p, 0))
            .collect();
        let previous_successes = run_dir.previous.iter().filter(|r| r.success).count();
        let bar = self.progress_bar(total, total - queue.len(), previous_successes);
        let mut out = RunOutcome { new_records: Vec::new(), interrupted: false, packages: Default::default() };
        if queue.is_empty() {
            bar.finish_and_clear();
            return Ok(out);
        }
        let n_workers = self.workers.min(queue.len()).max(1);
        let mut pool = WorkerPool::spawn(n_workers, self.python, &run_dir.dir.join("workers"))?;
        let mut slots: Vec<Slot> = (0..n_workers).map(|_| Slot::Starting).collect();
        let mut last_env: Vec<Option<EnvSpec>> = vec![None; n_workers];
        let result = (|| -> Result<()> {
            loop {
                if self.interrupted.load(Ordering::SeqCst) {
                    out.interrupted = true;
                    return Ok(());
                }
                for id in 0..n_workers {
                    if matches!(slots[id], Slot::Idle) {
                        if let Some((plan, retries)) = take_next(&mut queue, last_env[id].as_ref()) {
                            last_env[id] = Some(plan.env.clone());
                            slots[id] = Slot::Busy(Box::new(self.start(&mut pool, id, plan, retries)?));
                        }
                    }
                }
                if queue.is_empty() && slots.iter().all(|s| matches!(s, Slot::Idle)) {
                    return Ok(());
                }
                let event = match pool.try_recv() {
                    Some(e) => Some(e),
                    None if slots.iter().any(|s| matches!(s, Slot::NeedsActions(..))) => {
                        self.serve_policy(&mut pool, &mut slots)?;
                        continue;
                    }
                    None => pool.recv_timeout(Duration::from_millis(200)),
                };
                let Some(event) = event else { continue };
                match event {
                    Event::Message { worker, generation, msg } if generation == pool.generation(worker) => {
                        let slot = std::mem::replace(&mut slots[worker], Slot::Idle);
                        slots[worker] = match (slot, msg) {
                            (Slot::Starting, FromWorker::Hello(h)) => {
                                if h.protocol_version != WORKER_PROTOCOL_VERSION {
                                    bail!("worker speaks protocol {} but this orchestrator {}; rebuild", h.protocol_version, WORKER_PROTOCOL_VERSION);
                                }
                                if out.packages.is_empty() {
                                    out.packages = h.packages;
                                }
                                Slot::Idle
                            }
                            (Slot::Busy(mut ep), FromWorker::EpisodeStarted(s)) => {
                                ep.env_build_s = s.env_build_s.unwrap_or(0.0);
                                ep.last_eef = s.obs.eef_pos;
                                if let Some(r) = self.recorder {
                                    r.send(RecorderMsg::Start {
                                        id: ep.rec_id,
                                        stem: episode_file_stem(&ep.plan.suite, ep.plan.env.task_index, ep.plan.init_state_index),
                                        description: describe_episode(&ep.plan, &s.task),
                                    });
                                    r.send(RecorderMsg::Step { id: ep.rec_id, sim_step: 0, obs: Box::new(s.obs.clone()), executed: None, phase: None });
                                }
                                if let Some(d) = self.dataset.as_deref_mut() {
                                    d.start(ep.rec_id, &ep.plan, &s.task, &s.obs);
                                }
                                ep.task = Some(s.task);
                                Slot::NeedsActions(ep, Box::new(s.obs))
                            }
                            (Slot::Busy(mut ep), FromWorker::Stepped(s)) => {
                                if !s.expert.is_empty() {
                                    ep.sent = s.expert.iter().map(|e| e.executed.map(|v| v as f32).to_vec()).collect();
                                }
                                // The observations after steps 1..n-1 of the request, then after step n.
                                for (i, obs) in s.intermediate.iter().chain([&s.obs]).enumerate() {
                                    let executed = ep.sent.get(i).cloned();
                                    if let Some(d) = self.dataset.as_deref_mut() {
                                        let action = seven(executed.as_deref().unwrap_or_default());
                                        let label = s.expert.get(i).map(|e| e.label.map(|v| v as f32)).unwrap_or(action);
                                        d.step(ep.rec_id, action, label, obs);
                                    }
                                    if let Some(r) = self.recorder {
                                        let sim_step = (ep.steps + i + 1) as i64;
                                        let phase = s.expert.get(i).map(|e| e.phase.clone());
                                        r.send(RecorderMsg::Step { id: ep.rec_id, sim_step, obs: Box::new(obs.clone()), executed, phase });
                                    }
                                }
                                ep.steps += s.steps_run as usize;
                                ep.last_eef = s.obs.eef_pos;
                                if s.done || ep.steps >= ep.plan.max_steps {
                                    let rec = self.record(&ep, s.done, None);
                                    self.finish(run_dir, &bar, &mut out, rec, ep.rec_id)?;
                                    Slot::Idle
                                } else {
                                    Slot::NeedsActions(ep, Box::new(s.obs))
                                }
                            }
                            (Slot::Busy(ep), FromWorker::Failed { message }) => {
                                self.infra_failure(run_dir, &bar, &mut out, &mut queue, *ep, &message)?;
                                Slot::Idle
                            }
                            (_, msg) => bail!("worker {worker} sent an unexpected {}", message_name(&msg)),
                        };
                    }
                    Event::Message { .. } => {} // from a replaced process
                    Event::Lost { worker, generation, reason } if generation == pool.generation(worker) => {
                        let message = format!("{reason} (log: {})", pool.log_path(worker).display());
                        match std::mem::replace(&mut slots[worker], Slot::Starting) {
                            Slot::Busy(ep) | Slot::NeedsActions(ep, _) => {
                                self.infra_failure(run_dir, &bar, &mut out, &mut queue, *ep, &message)?
                            }
                            Slot::Starting => bail!("env worker {worker} failed to start: {message}"),
                            Slot::Idle => {}
                        }
                        last_env[worker] = None;
                        pool.replace(worker)?;
                    }
                    Event::Lost { .. } => {}
                }
            }
        })();
        pool.shutdown();
        bar.finish_and_clear();
        result.map(|()| out)
    }

    fn start(&self, pool: &mut WorkerPool, id: usize, plan: EpisodePlan, infra_retries: u32) -> Result<Running> {
        let req = ResetRequest {
            env: plan.env.clone(),
            init_state_index: plan.init_state_index,
            seed: plan.seed,
            reset_sim_data: self.protocol.reset_sim_data,
            wait_steps: self.protocol.wait_steps,
            wait_action: self.protocol.wait_action.clone(),
            expert: match &self.actor {
                Actor::Expert(e) => Some(ExpertSpec { seed: noise_seed(&plan, u64::MAX), noise_std: e.noise_std, randomize: e.randomize }),
                Actor::Policy(_) => None,
            },
        };
        pool.send(id, &ToWorker::Reset(req))?;
        let rec_id = self.next_rec_id.get();
        self.next_rec_id.set(rec_id + 1);
        Ok(Running {
            plan,
            task: None,
            started: Instant::now(),
            started_at: SystemTime::now().duration_since(UNIX_EPOCH).map(|d| d.as_secs_f64()).unwrap_or(0.0),
            env_build_s: 0.0,
            steps: 0,
            replans: 0,
            infra_retries,
            last_eef: [0.0; 3],
            rec_id,
            sent: Vec::new(),
            keypoint_history: Vec::new(),
        })
    }

    /// One batched policy call for every worker waiting for actions (or, with the expert,
    /// a request to let each one's expert act).
    fn serve_policy(&mut self, pool: &mut WorkerPool, slots: &mut [Slot]) -> Result<()> {
        let waiting: Vec<usize> = (0..slots.len()).filter(|&i| matches!(slots[i], Slot::NeedsActions(..))).collect();
        let observe_each_step = self.recorder.is_some() || self.dataset.is_some();
        let policy = match &mut self.actor {
            Actor::Policy(p) => &mut **p,
            Actor::Expert(_) => {
                for i in waiting {
                    let Slot::NeedsActions(mut ep, obs) = std::mem::replace(&mut slots[i], Slot::Idle) else { unreachable!() };
                    let steps = self.protocol.replan_steps.min(ep.plan.max_steps - ep.steps) as u32;
                    pool.send(i, &ToWorker::Step(StepRequest { actions: StepActions::Expert { steps }, observe_each_step }))?;
                    if let Some(r) = self.recorder {
                        let prompt = ep.task.as_ref().map(|t| t.instruction.as_str()).unwrap_or("");
                        let input = policy_observation(self.protocol, &obs, prompt, 0, &[]);
                        let (id, replan, sim_step) = (ep.rec_id, ep.replans as i64, ep.steps as i64);
                        r.send(RecorderMsg::Replan { id, replan, sim_step, chunk: Vec::new(), inputs: input.images, predictions: None });
                    }
                    ep.replans += 1;
                    slots[i] = Slot::Busy(ep);
                }
                return Ok(());
            }
        };
        let batch: Vec<_> = waiting
            .iter()
            .map(|&i| {
                let Slot::NeedsActions(ep, obs) = &slots[i] else { unreachable!() };
                let prompt = ep.task.as_ref().map(|t| t.instruction.as_str()).unwrap_or("");
                policy_observation(self.protocol, obs, prompt, noise_seed(&ep.plan, ep.replans), &ep.keypoint_history)
            })
            .collect();
        let outputs = policy.infer(&batch).context("policy inference failed")?;
        if outputs.len() != batch.len() {
            bail!("policy returned {} outputs for {} observations", outputs.len(), batch.len());
        }
        for (k, (&i, output)) in waiting.iter().zip(outputs).enumerate() {
            let Slot::NeedsActions(mut ep, _) = std::mem::replace(&mut slots[i], Slot::Idle) else { unreachable!() };
            let n = self.protocol.replan_steps.min(ep.plan.max_steps - ep.steps).min(output.actions.len());
            if n == 0 || output.actions.iter().take(n).any(|a| a.len() != 7) {
                bail!("policy {} returned a chunk that is not [horizon >= 1][7]", policy.name());
            }
            let actions = output.actions[..n].iter().map(|a| a.iter().map(|&x| x as f64).collect()).collect();
            pool.send(i, &ToWorker::Step(StepRequest { actions: StepActions::Given(actions), observe_each_step }))?;
            ep.sent = output.actions[..n].to_vec();
            if let Some(r) = self.recorder {
                r.send(RecorderMsg::Replan {
                    id: ep.rec_id,
                    replan: ep.replans as i64,
                    sim_step: ep.steps as i64,
                    chunk: output.actions.clone(),
                    inputs: batch[k].images.clone(),
                    predictions: output.predictions.map(Box::new),
                });
            }
            ep.replans += 1;
            ep.keypoint_history.push(batch[k].keypoints.clone());
            if ep.keypoint_history.len() > MAX_KEYPOINT_HISTORY {
                ep.keypoint_history.remove(0);
            }
            slots[i] = Slot::Busy(ep);
        }
        Ok(())
    }

    fn record(&self, ep: &Running, success: bool, error: Option<String>) -> EpisodeRecord {
        let task = ep.task.clone().unwrap_or(TaskInfo { name: String::new(), instruction: String::new(), num_init_states: 0 });
        EpisodeRecord {
            suite: ep.plan.suite.clone(),
            benchmark: ep.plan.env.benchmark.clone(),
            task_index: ep.plan.env.task_index,
            task_name: task.name,
            instruction: task.instruction,
            init_state_index: ep.plan.init_state_index,
            seed: ep.plan.seed,
            success,
            steps: ep.steps,
            max_steps: ep.plan.max_steps,
            wall_s: (ep.started.elapsed().as_secs_f64() - ep.env_build_s).max(0.0),
            env_build_s: ep.env_build_s,
            started_at: ep.started_at,
            failure_kind: match (success, &error) {
                (true, _) => None,
                (false, Some(_)) => Some(FailureKind::Infra),
                (false, None) => Some(FailureKind::Policy),
            },
            infra_retries: ep.infra_retries,
            error,
            final_eef_pos: ep.last_eef,
            policy: self.policy_id.clone(),
            protocol: self.protocol.name.clone(),
            protocol_hash: self.protocol_hash.clone(),
        }
    }

    fn infra_failure(
        &mut self,
        run_dir: &mut RunDir,
        bar: &ProgressBar,
        out: &mut RunOutcome,
        queue: &mut VecDeque<(EpisodePlan, u32)>,
        ep: Running,
        message: &str,
    ) -> Result<()> {
        let line = format!(
            "worker failure on {} task {} init state {}: {}",
            ep.plan.env.benchmark,
            ep.plan.env.task_index,
            ep.plan.init_state_index,
            message.lines().last().unwrap_or(message)
        );
        // A hidden bar (stderr not a terminal: logs, CI) would swallow println.
        if bar.is_hidden() {
            eprintln!("{line}");
        } else {
            bar.println(line);
        }
        if ep.infra_retries < MAX_INFRA_RETRIES {
            if let Some(r) = self.recorder {
                r.send(RecorderMsg::Discard { id: ep.rec_id });
            }
            if let Some(d) = self.dataset.as_deref_mut() {
                d.discard(ep.rec_id);
            }
            // The retry starts the episode from scratch, so the record is as if it ran once.
            queue.push_front((ep.plan, ep.infra_retries + 1));
            return Ok(());
        }
        let rec = self.record(&ep, false, Some(message.to_string()));
        self.finish(run_dir, bar, out, rec, ep.rec_id)
    }

    fn finish(&mut self, run_dir: &mut RunDir, bar: &ProgressBar, out: &mut RunOutcome, rec: EpisodeRecord, rec_id: u64) -> Result<()> {
        // The episode's data is on disk before its record: a resume never skips a missing file.
        if let Some(d) = self.dataset.as_deref_mut() {
            if rec.success {
                d.keep(rec_id)?;
            } else {
                d.discard(rec_id);
            }
        }
        if let Some(r) = self.recorder {
            let outcome = match (&rec.failure_kind, &rec.error) {
                (None, _) => format!("success after {} steps", rec.steps),
                (Some(FailureKind::Policy), _) => format!("failure (policy): not done after {} steps", rec.steps),
                (Some(FailureKind::Infra), e) => format!("failure (infra): {}", e.as_deref().unwrap_or("")),
            };
            r.send(RecorderMsg::Finish { id: rec_id, outcome, success: rec.success });
        }
        run_dir.append(&rec)?;
        out.new_records.push(rec);
        let successes = run_dir.previous.iter().chain(&out.new_records).filter(|r| r.success).count();
        bar.set_message(format!("{successes} successes"));
        bar.inc(1);
        Ok(())
    }

    fn progress_bar(&self, total: usize, done: usize, successes: usize) -> ProgressBar {
        let bar = if self.show_progress { ProgressBar::new(total as u64) } else { ProgressBar::hidden() };
        bar.set_style(
            ProgressStyle::with_template("{bar:30} {pos}/{len} episodes, {msg}, {elapsed} elapsed, ETA {eta}")
                .expect("valid template"),
        );
        bar.set_position(done as u64);
        bar.set_message(format!("{successes} successes"));
        bar
    }
}

/// A 7-D action from a slice (zeros where it is shorter).
fn seven(a: &[f32]) -> [f32; 7] {
    let mut out = [0.0; 7];
    for (o, v) in out.iter_mut().zip(a) {
        *o = *v;
    }
    out
}

/// Next episode for a worker: the first one on the task its env is built for, else the first.
fn take_next(queue: &mut VecDeque<(EpisodePlan, u32)>, env: Option<&EnvSpec>) -> Option<(EpisodePlan, u32)> {
    let pos = env.and_then(|e| queue.iter().position(|(p, _)| &p.env == e)).unwrap_or(0);
    queue.remove(pos)
}

/// The task card of a recording.
fn describe_episode(plan: &EpisodePlan, task: &TaskInfo) -> String {
    format!(
        "# {}\n\n{} task {}: `{}`, init state {}, seed {}, at most {} policy steps",
        task.instruction, plan.suite, plan.env.task_index, task.name, plan.init_state_index, plan.seed, plan.max_steps
    )
}

fn message_name(msg: &FromWorker) -> &'static str {
    match msg {
        FromWorker::Hello(_) => "Hello",
        FromWorker::EpisodeStarted(_) => "EpisodeStarted",
        FromWorker::Stepped(_) => "Stepped",
        FromWorker::DemoFile { .. } => "DemoFile",
        FromWorker::Replayed(_) => "Replayed",
        FromWorker::Failed { .. } => "Failed",
    }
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
    fn noise_seed_depends_on_episode_and_replan_only() {
        let p = Protocol::load("openpi").unwrap();
        let plan = plan_episodes(&p, &resolve_suites("libero-goal").unwrap(), Some(&[0]), 0..2, None).unwrap();
        assert_eq!(noise_seed(&plan[0], 3), noise_seed(&plan[0].clone(), 3));
        assert_ne!(noise_seed(&plan[0], 3), noise_seed(&plan[0], 4));
        assert_ne!(noise_seed(&plan[0], 0), noise_seed(&plan[1], 0));
    }

    #[test]
    fn workers_keep_their_task_when_they_can() {
        let p = Protocol::load("openpi").unwrap();
        let plan = plan_episodes(&p, &resolve_suites("libero-goal").unwrap(), Some(&[0, 1]), 0..2, None).unwrap();
        let mut q: VecDeque<(EpisodePlan, u32)> = plan.iter().cloned().map(|e| (e, 0)).collect();
        let task1 = plan[2].env.clone();
        let (next, _) = take_next(&mut q, Some(&task1)).unwrap();
        assert_eq!((next.env.task_index, next.init_state_index), (1, 0));
        let (next, _) = take_next(&mut q, None).unwrap();
        assert_eq!((next.env.task_index, next.init_state_index), (0, 0));
    }
}
