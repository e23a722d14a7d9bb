//! Runs a plan of episodes across the worker pool: task → worker → observation → policy →
//! action chunk → worker → episode record.
//!
//! One thread, one loop: events from all workers arrive on one channel; whenever no event is
//! waiting, every worker that needs actions is served by a single batched policy call.

use std::collections::VecDeque;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use anyhow::{bail, Result};
use geopredict_envs::messages::{
    EnvSpec, ExpertSpec, FromWorker, KitchenEpisode, Observation, Rendering, StepActions, StepRequest, TaskInfo,
    ToWorker, WORKER_PROTOCOL_VERSION,
};
use geopredict_envs::pyenv::PythonEnv;
use geopredict_policy::{Policy, PolicyObservation, Predictions};
use indicatif::{ProgressBar, ProgressStyle};
use sha2::{Digest, Sha256};

use crate::dataset::DatasetWriter;
use crate::protocol::plan::{noise_seed, reset_request, EpisodePlan};
use crate::protocol::Protocol;
use crate::recording::{Capture, Recorder, RecorderMsg};
use crate::results::records::{EpisodeRecord, FailureKind, KitchenRecord, RunDir};
use crate::protocol::transform::{policy_keypoints, policy_observation};
use crate::workers::{Event, WorkerPool};

/// How a run meets worker faults. None of it changes a result: a retried episode starts from
/// scratch in a fresh process, so its record is as if it ran once.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FaultPolicy {
    /// From spawn to the worker's hello (Python and robosuite imports).
    pub hello_timeout: Duration,
    /// One reset: env build when the task changes (~10 s), init state, wait steps.
    pub reset_timeout: Duration,
    /// One step request (`replan_steps` sim steps and their observations).
    pub step_timeout: Duration,
    /// Reruns, each in a fresh worker, before an episode is recorded as infra.
    pub max_retries: u32,
    /// Replace a worker after this many episodes (0: never).
    pub recycle_after: usize,
}

impl Default for FaultPolicy {
    fn default() -> Self {
        let s = Duration::from_secs;
        FaultPolicy { hello_timeout: s(300), reset_timeout: s(600), step_timeout: s(120), max_retries: 2, recycle_after: 0 }
    }
}

impl FaultPolicy {
    /// One deadline for every request (`--worker-timeout`).
    pub fn with_timeout(self, t: Duration) -> Self {
        FaultPolicy { hello_timeout: t, reset_timeout: t, step_timeout: t, ..self }
    }
}

/// A worker that dies this many times in a row before its hello cannot start at all (a broken
/// venv, no EGL): the run stops rather than respawn it forever.
const MAX_START_FAILURES: u32 = 3;

/// The run stops (records kept, non-zero exit) when its first `INFRA_STOP_FIRST` finished
/// episodes all failed as infra, or when more than `INFRA_STOP_FRACTION` of at least
/// `INFRA_STOP_MIN` did: a table of infra failures measures the setup, not the policy.
const INFRA_STOP_FIRST: usize = 3;
const INFRA_STOP_FRACTION: f64 = 0.25;
const INFRA_STOP_MIN: usize = 20;

/// Why the run should stop, given the episodes it finished so far (None: go on).
pub fn infra_stop_reason(records: &[EpisodeRecord]) -> Option<String> {
    let infra = records.iter().filter(|r| r.failure_kind == Some(FailureKind::Infra)).count();
    let n = records.len();
    if n == INFRA_STOP_FIRST && infra == n {
        return Some(format!("the first {n} episodes all failed as infra"));
    }
    if n >= INFRA_STOP_MIN && infra as f64 > INFRA_STOP_FRACTION * n as f64 {
        return Some(format!("{infra} of {n} episodes failed as infra (more than {:.0} %)", INFRA_STOP_FRACTION * 100.0));
    }
    None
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
    /// What a RoboCasa trial's env reported when it started.
    kitchen: Option<KitchenEpisode>,
    /// How the recordings capture this attempt (live, deferred to a re-simulation, not at all).
    capture: Capture,
    /// Camera frames its worker rendered so far.
    frames_rendered: u64,
    /// MuJoCo's flattened state after the last step.
    final_state: Vec<f64>,
    /// `--instruction-shift`: whether the prompted task's goal has held after a step request.
    instruction_goal_reached: Option<bool>,
    /// A deferred episode's policy calls, to re-simulate it for its recording.
    trace: Vec<TracedCall>,
}

impl Running {
    /// Every step of this episode is observed and sent back: for its live recording or the dataset.
    fn observes_each_step(&self, dataset: bool) -> bool {
        observes_each_step(self.capture, dataset)
    }
}

fn observes_each_step(capture: Capture, dataset: bool) -> bool {
    dataset || capture == Capture::Live
}

/// One policy call of a deferred episode: what it was fed, what it returned and what ran.
struct TracedCall {
    /// sha256 of the policy's inputs (images, state, prompt, keypoints, history, cameras, seed).
    inputs: [u8; 32],
    noise_seed: u64,
    /// The chunk (empty for the expert) and what the policy predicted besides.
    chunk: Vec<Vec<f32>>,
    predictions: Option<Predictions>,
    /// The actions executed, as sent to the worker (the expert's: filled in from its reply).
    actions: Vec<Vec<f64>>,
    /// The expert's plan phase at each step (expert runs).
    phases: Vec<String>,
}

/// A deferred episode that ended as one its recording keeps, re-simulated from its reset with
/// every frame observed: its worker runs the traced actions, the recorder gets what a live
/// recording would have had, and the record is written once the replay agrees with it.
struct Replay {
    ep: Box<Running>,
    record: EpisodeRecord,
    /// The next traced call to run.
    call: usize,
    steps: usize,
    keypoint_history: Vec<Vec<[f32; 3]>>,
    /// What differed from the episode, if anything.
    mismatch: Vec<String>,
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
    /// Re-simulates a finished episode for its recording.
    Replaying(Box<Replay>),
}

/// The orchestrator's view of one worker slot.
struct WorkerState {
    slot: Slot,
    /// The env the worker has built (it prefers episodes of that task).
    env: Option<EnvSpec>,
    /// When the request it is answering must be answered by, and what it was.
    deadline: Option<(Instant, &'static str, Duration)>,
    /// Deaths before hello in a row.
    start_failures: u32,
    /// Episodes this process finished (for `recycle_after`).
    episodes: usize,
}

impl WorkerState {
    fn expect(&mut self, what: &'static str, within: Duration) {
        self.deadline = Some((Instant::now() + within, what, within));
    }
}

/// What one `run` call keeps besides the workers.
struct Book<'r> {
    run_dir: &'r mut RunDir,
    bar: ProgressBar,
    out: RunOutcome,
    queue: VecDeque<(EpisodePlan, u32)>,
}

pub struct RunOutcome {
    pub new_records: Vec<EpisodeRecord>,
    pub interrupted: bool,
    pub packages: std::collections::BTreeMap<String, String>,
    /// Wall seconds spent in the policy's batched calls (the bench's inference share).
    pub policy_seconds: f64,
}

/// Who chooses the actions.
pub enum Actor<'a> {
    /// A policy fed through the protocol's observation transform, batched across workers.
    Policy(&'a mut dyn Policy),
    /// The privileged scripted expert that runs inside each worker (`envs/python/libero_expert.py`).
    Expert(ExpertSettings),
    /// DAgger (`record --expert-labels`): the policy acts and the expert labels every state the
    /// policy's actions lead to; at a seeded share of the policy calls the expert acts instead.
    Labelled(&'a mut dyn Policy, Labeller),
}

/// The expert that labels a policy's episodes, and the share of policy calls it takes over
/// (DAgger's beta: 0 is the policy alone, so the data shows where its own errors lead).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Labeller {
    pub expert: ExpertSettings,
    pub expert_share: f64,
}

/// Whether the expert, not the policy, acts at this policy call of a labelled episode: a
/// function of the episode and the call only, so a rerun makes the same choices.
pub fn expert_turn(plan: &EpisodePlan, replan_index: u64, share: f64) -> bool {
    // A stream apart from the policy's noise seed of the same call.
    let bits = noise_seed(plan, replan_index ^ 0xE4E7_0000_0000_0000) >> 11;
    (bits as f64) / ((1u64 << 53) as f64) < share
}

/// The expert's settings for a run; each episode's expert is seeded from its plan.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ExpertSettings {
    pub noise_std: f64,
    pub randomize: bool,
    /// Scales the expert's command gains (1: the default saturating expert).
    pub gain: f64,
    /// The cone descent onto the grasp point (`libero_expert.py`'s `cone`).
    pub cone: bool,
}

pub struct Orchestrator<'a> {
    pub protocol: &'a Protocol,
    pub protocol_hash: String,
    pub actor: Actor<'a>,
    /// The policy as records name it (`run::policy_id` makes it).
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
    pub faults: FaultPolicy,
    /// Render every step, read or not, as robosuite does by default (`--render-every-step`):
    /// the same results, slower; the bench's and the equality tests' baseline.
    pub render_every_step: bool,
}

impl Orchestrator<'_> {
    /// Runs every planned episode not already in `run_dir`, appending records as they finish.
    /// Worker faults (crash, hang past its deadline, Python exception, broken pipe, death
    /// before hello) rerun the episode in a fresh worker; see [`FaultPolicy`].
    pub fn run(&mut self, plan: Vec<EpisodePlan>, run_dir: &mut RunDir) -> Result<RunOutcome> {
        let done = run_dir.done_keys();
        let total = plan.len();
        let queue: VecDeque<(EpisodePlan, u32)> = plan
            .into_iter()
            .filter(|p| !done.contains(&(p.env.benchmark.clone(), p.env.task_index, p.init_state_index)))
            .map(|p| (p, 0))
            .collect();
        let previous_successes = run_dir.previous.iter().filter(|r| r.success).count();
        let bar = self.progress_bar(total, total - queue.len(), previous_successes);
        let out = RunOutcome { new_records: Vec::new(), interrupted: false, packages: Default::default(), policy_seconds: 0.0 };
        let mut book = Book { run_dir, bar, out, queue };
        if book.queue.is_empty() {
            book.bar.finish_and_clear();
            return Ok(book.out);
        }
        let n_workers = self.workers.min(book.queue.len()).max(1);
        let mut pool = WorkerPool::spawn(n_workers, self.python, &book.run_dir.dir.join("workers"))?;
        let mut workers: Vec<WorkerState> = (0..n_workers)
            .map(|_| WorkerState { slot: Slot::Starting, env: None, deadline: None, start_failures: 0, episodes: 0 })
            .collect();
        for w in &mut workers {
            w.expect("start-up", self.faults.hello_timeout);
        }
        let result = self.run_loop(&mut pool, &mut workers, &mut book);
        pool.shutdown();
        book.bar.finish_and_clear();
        result.map(|()| book.out)
    }

    fn run_loop(&mut self, pool: &mut WorkerPool, workers: &mut [WorkerState], book: &mut Book) -> Result<()> {
        loop {
            if self.interrupted.load(Ordering::SeqCst) {
                book.out.interrupted = true;
                return Ok(());
            }
            for id in 0..workers.len() {
                let w = &mut workers[id];
                if !matches!(w.slot, Slot::Idle) || book.queue.is_empty() {
                    continue;
                }
                if self.faults.recycle_after > 0 && w.episodes >= self.faults.recycle_after {
                    pool.replace(id)?;
                    *w = WorkerState { slot: Slot::Starting, env: None, deadline: None, start_failures: 0, episodes: 0 };
                    w.expect("start-up", self.faults.hello_timeout);
                    continue;
                }
                if let Some((plan, retries)) = take_next(&mut book.queue, w.env.as_ref()) {
                    w.env = Some(plan.env.clone());
                    w.slot = Slot::Busy(Box::new(self.start(pool, id, plan, retries)));
                    w.expect("reset", self.faults.reset_timeout);
                }
            }
            if book.queue.is_empty() && workers.iter().all(|w| matches!(w.slot, Slot::Idle)) {
                return Ok(());
            }
            let event = match pool.try_recv() {
                Some(e) => Some(e),
                None if workers.iter().any(|w| matches!(w.slot, Slot::NeedsActions(..))) => {
                    self.serve_policy(pool, workers, book)?;
                    continue;
                }
                None => pool.recv_timeout(Duration::from_millis(200)),
            };
            match event {
                Some(Event::Message { worker, generation, msg }) if generation == pool.generation(worker) => {
                    self.on_message(pool, workers, book, worker, msg)?
                }
                Some(Event::Lost { worker, generation, reason }) if generation == pool.generation(worker) => {
                    self.lose_worker(pool, &mut workers[worker], worker, book, &reason)?
                }
                // From a process already replaced, or nothing within the wait.
                Some(_) | None => {}
            }
            // The watchdog: a worker past its deadline is hung (an EGL stall, a step that never
            // returns, SIGSTOP); only a kill frees its episode.
            let now = Instant::now();
            for id in 0..workers.len() {
                if let Some((at, what, within)) = workers[id].deadline {
                    if now > at {
                        let reason = format!("no reply to {what} within {} s: killed as hung", within.as_secs());
                        self.lose_worker(pool, &mut workers[id], id, book, &reason)?;
                    }
                }
            }
        }
    }

    fn on_message(&mut self, pool: &mut WorkerPool, workers: &mut [WorkerState], book: &mut Book, worker: usize, msg: FromWorker) -> Result<()> {
        let w = &mut workers[worker];
        w.deadline = None;
        let slot = std::mem::replace(&mut w.slot, Slot::Idle);
        w.slot = match (slot, msg) {
            (Slot::Starting, FromWorker::Hello(h)) => {
                if h.protocol_version != WORKER_PROTOCOL_VERSION {
                    bail!("worker speaks protocol {} but this orchestrator {}; rebuild", h.protocol_version, WORKER_PROTOCOL_VERSION);
                }
                if let Some(old) = &book.run_dir.existing {
                    // Before this worker gets an episode: a folder never mixes stacks.
                    crate::results::records::check_same_packages(&book.run_dir.dir, &old.packages, &h.packages)?;
                }
                if book.out.packages.is_empty() {
                    book.out.packages = h.packages;
                }
                w.start_failures = 0;
                Slot::Idle
            }
            (Slot::Busy(ep), FromWorker::EpisodeStarted(s)) if ep.plan.kitchen.is_none() => {
                self.started(ep, s.task, s.obs, s.env_build_s.unwrap_or(0.0), s.frames_rendered)
            }
            (Slot::Busy(mut ep), FromWorker::KitchenStarted(s)) if ep.plan.kitchen.is_some() => {
                let name = ep.plan.kitchen.as_ref().map(|k| k.task.clone()).unwrap_or_default();
                let task = TaskInfo { name, instruction: s.episode.lang.clone(), num_init_states: 0 };
                ep.kitchen = Some(s.episode);
                self.started(ep, task, s.obs, s.env_build_s, 0)
            }
            (Slot::Busy(mut ep), FromWorker::Stepped(s)) => {
                if !s.expert.is_empty() {
                    ep.sent = s.expert.iter().map(|e| e.executed.map(|v| v as f32).to_vec()).collect();
                    if let Some(call) = ep.trace.last_mut().filter(|_| ep.capture == Capture::Deferred) {
                        call.actions = s.expert.iter().map(|e| e.executed.to_vec()).collect();
                        call.phases = s.expert.iter().map(|e| e.phase.clone()).collect();
                    }
                }
                ep.frames_rendered += s.frames_rendered;
                if let Some(held) = s.instruction_goal {
                    ep.instruction_goal_reached = Some(ep.instruction_goal_reached == Some(true) || held);
                }
                // The observations after steps 1..n-1 of the request, then after step n.
                for (i, obs) in s.intermediate.iter().chain([&s.obs]).enumerate() {
                    let executed = ep.sent.get(i).cloned();
                    if let Some(d) = self.dataset.as_deref_mut() {
                        let action = seven(executed.as_deref().unwrap_or_default());
                        let label = s.expert.get(i).map(|e| e.label.map(|v| v as f32)).unwrap_or(action);
                        d.step(ep.rec_id, action, label, obs);
                    }
                    if let Some(r) = self.recorder.filter(|_| ep.capture == Capture::Live) {
                        let sim_step = (ep.steps + i + 1) as i64;
                        let phase = s.expert.get(i).map(|e| e.phase.clone());
                        r.send(RecorderMsg::Step { id: ep.rec_id, sim_step, obs: Box::new(obs.clone()), executed, phase });
                    }
                }
                ep.steps += s.steps_run as usize;
                ep.last_eef = s.obs.eef_pos;
                ep.final_state = s.obs.sim_state.clone();
                if s.done || ep.steps >= ep.plan.max_steps {
                    let rec = self.record(&ep, s.done, None);
                    w.episodes += 1;
                    let p = &ep.plan;
                    let replay = ep.capture == Capture::Deferred
                        && self.recorder.is_some_and(|r| r.keeps_finished(&p.suite, p.env.task_index, p.init_state_index, rec.success));
                    if replay {
                        self.start_replay(pool, w, worker, ep, rec)
                    } else {
                        self.finish(book, rec, ep.rec_id)?;
                        Slot::Idle
                    }
                } else {
                    Slot::NeedsActions(ep, Box::new(s.obs))
                }
            }
            (Slot::Replaying(r), FromWorker::EpisodeStarted(s)) => self.replay_started(pool, w, worker, r, &s.obs),
            (Slot::Replaying(r), FromWorker::Stepped(s)) => self.replay_stepped(pool, w, worker, book, r, s)?,
            (slot @ (Slot::Busy(_) | Slot::Replaying(_)), FromWorker::Failed { message }) => {
                // A Python exception may leave the interpreter or MuJoCo half-broken: the rerun
                // gets a fresh process.
                w.slot = slot;
                self.lose_worker(pool, w, worker, book, &message)?;
                return Ok(());
            }
            (_, msg) => bail!("worker {worker} sent an unexpected {}", message_name(&msg)),
        };
        Ok(())
    }

    /// An episode's env is ready: its first observation goes to recordings and the dataset,
    /// and the episode waits for its first actions.
    fn started(&mut self, mut ep: Box<Running>, task: TaskInfo, obs: Observation, env_build_s: f64, frames_rendered: u64) -> Slot {
        ep.env_build_s = env_build_s;
        ep.last_eef = obs.eef_pos;
        ep.final_state = obs.sim_state.clone();
        ep.frames_rendered += frames_rendered;
        if let Some(r) = self.recorder.filter(|_| ep.capture == Capture::Live) {
            start_recording(r, &ep, &task, &obs);
        }
        if let Some(d) = self.dataset.as_deref_mut() {
            d.start(ep.rec_id, &ep.plan, &task, &obs);
        }
        ep.task = Some(task);
        Slot::NeedsActions(ep, Box::new(obs))
    }

    /// Worker `id` crashed, hung, raised or broke its pipe: its episode (if any) is retried or
    /// recorded as infra, and a fresh process takes the slot.
    fn lose_worker(&mut self, pool: &mut WorkerPool, w: &mut WorkerState, id: usize, book: &mut Book, reason: &str) -> Result<()> {
        let message = format!("{reason} (log: {})", pool.log_path(id).display());
        match std::mem::replace(&mut w.slot, Slot::Starting) {
            Slot::Busy(ep) | Slot::NeedsActions(ep, _) => self.infra_failure(book, *ep, &message)?,
            Slot::Replaying(r) => {
                // The episode itself finished: its record stands, without the recording.
                if let Some(rec) = self.recorder {
                    rec.send(RecorderMsg::Discard { id: r.ep.rec_id });
                }
                let mut record = r.record;
                record.recording_mismatch = Some(format!("the re-simulation for its recording failed: {}", message.lines().last().unwrap_or(&message)));
                report(&book.bar, format!("no recording of {} task {} init state {}: its re-simulation failed", r.ep.plan.env.benchmark, r.ep.plan.env.task_index, r.ep.plan.init_state_index));
                self.finish(book, record, r.ep.rec_id)?;
            }
            Slot::Starting => {
                w.start_failures += 1;
                if w.start_failures >= MAX_START_FAILURES {
                    bail!("env worker {id} failed to start {} times in a row, last: {message}", w.start_failures);
                }
                report(&book.bar, format!("env worker {id} failed to start, starting another: {message}"));
            }
            Slot::Idle => {}
        }
        pool.replace(id)?;
        w.env = None;
        w.episodes = 0;
        w.expect("start-up", self.faults.hello_timeout);
        Ok(())
    }

    fn start(&self, pool: &mut WorkerPool, id: usize, plan: EpisodePlan, infra_retries: u32) -> Running {
        let spec = |e: &ExpertSettings, labelling| ExpertSpec { seed: noise_seed(&plan, u64::MAX), noise_std: e.noise_std, randomize: e.randomize, gain: e.gain, cone: e.cone, labelling };
        let expert = match &self.actor {
            Actor::Expert(e) => Some(spec(e, false)),
            Actor::Labelled(_, Labeller { expert: e, .. }) => Some(spec(e, true)),
            Actor::Policy(_) => None,
        };
        // A LIBERO worker renders only what is read and re-simulates exactly, so an episode
        // whose recording depends on its outcome runs fast and is replayed if kept.
        let deferrable = plan.kitchen.is_none() && self.dataset.is_none() && !self.render_every_step;
        let capture = match self.recorder {
            Some(r) => r.capture(&plan.suite, plan.env.task_index, plan.init_state_index, deferrable),
            None => Capture::None,
        };
        let observe_each_step = observes_each_step(capture, self.dataset.is_some());
        let rendering = Rendering { depth: observe_each_step, every_step: self.render_every_step };
        match &plan.kitchen {
            Some(k) => pool.send(id, &ToWorker::StartKitchen(k.spec.clone())),
            None => pool.send(id, &ToWorker::Reset(reset_request(self.protocol, &plan, expert, rendering))),
        }
        let rec_id = self.next_rec_id.get();
        self.next_rec_id.set(rec_id + 1);
        Running {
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
            kitchen: None,
            capture,
            frames_rendered: 0,
            final_state: Vec::new(),
            instruction_goal_reached: None,
            trace: Vec::new(),
        }
    }

    /// One batched policy call for every worker waiting for actions (or, with the expert,
    /// a request to let each one's expert act).
    fn serve_policy(&mut self, pool: &mut WorkerPool, workers: &mut [WorkerState], book: &mut Book) -> Result<()> {
        let mut waiting: Vec<usize> = (0..workers.len()).filter(|&i| matches!(workers[i].slot, Slot::NeedsActions(..))).collect();
        let step_timeout = self.faults.step_timeout;
        let (dataset, every_step) = (self.dataset.is_some(), self.render_every_step);
        let (policy, labelled) = match &mut self.actor {
            Actor::Policy(p) => (&mut **p, None),
            Actor::Labelled(p, l) => (&mut **p, Some(l.expert_share)),
            Actor::Expert(_) => {
                for i in waiting {
                    expert_call(self.protocol, self.recorder, pool, &mut workers[i], i, (dataset, every_step), step_timeout);
                }
                return Ok(());
            }
        };
        if let Some(share) = labelled.filter(|&s| s > 0.0) {
            // The expert's turns: it acts for this call.
            let (protocol, recorder) = (self.protocol, self.recorder);
            waiting.retain(|&i| {
                let Slot::NeedsActions(ep, _) = &workers[i].slot else { unreachable!() };
                if !expert_turn(&ep.plan, ep.replans, share) {
                    return true;
                }
                expert_call(protocol, recorder, pool, &mut workers[i], i, (dataset, every_step), step_timeout);
                false
            });
            if waiting.is_empty() {
                return Ok(());
            }
        }
        let batch: Vec<_> = waiting
            .iter()
            .map(|&i| {
                let Slot::NeedsActions(ep, obs) = &workers[i].slot else { unreachable!() };
                let prompt = ep.task.as_ref().map(|t| t.instruction.as_str()).unwrap_or("");
                policy_observation(self.protocol, obs, prompt, noise_seed(&ep.plan, ep.replans), &ep.keypoint_history)
            })
            .collect();
        let t = Instant::now();
        let inferred = policy.infer(&batch);
        book.out.policy_seconds += t.elapsed().as_secs_f64();
        let outputs = match inferred {
            Ok(o) => o,
            Err(e) => {
                // The workers are fine and wait for actions: the episodes restart on them.
                let message = format!("policy inference failed: {e:#}");
                for &i in &waiting {
                    let Slot::NeedsActions(ep, _) = std::mem::replace(&mut workers[i].slot, Slot::Idle) else { unreachable!() };
                    self.infra_failure(book, *ep, &message)?;
                }
                return Ok(());
            }
        };
        if outputs.len() != batch.len() {
            bail!("policy returned {} outputs for {} observations", outputs.len(), batch.len());
        }
        for (k, (&i, output)) in waiting.iter().zip(outputs).enumerate() {
            let Slot::NeedsActions(mut ep, _) = std::mem::replace(&mut workers[i].slot, Slot::Idle) else { unreachable!() };
            let n = self.protocol.replan_steps.min(ep.plan.max_steps - ep.steps).min(output.actions.len());
            if n == 0 || output.actions.iter().take(n).any(|a| a.len() != 7) {
                bail!("policy {} returned a chunk that is not [horizon >= 1][7]", policy.name());
            }
            let actions: Vec<Vec<f64>> = output.actions[..n].iter().map(|a| a.iter().map(|&x| x as f64).collect()).collect();
            if ep.capture == Capture::Deferred {
                let (inputs, noise_seed, chunk, predictions) = (inputs_digest(&batch[k]), batch[k].noise_seed, output.actions.clone(), output.predictions.clone());
                ep.trace.push(TracedCall { inputs, noise_seed, chunk, predictions, actions: actions.clone(), phases: Vec::new() });
            }
            let observe_each_step = ep.observes_each_step(dataset);
            let rendering = Rendering { depth: observe_each_step, every_step };
            let actions = if labelled.is_some() { StepActions::Labelled(actions) } else { StepActions::Given(actions) };
            pool.send(i, &ToWorker::Step(StepRequest { actions, observe_each_step, rendering }));
            workers[i].expect("a step request", step_timeout);
            ep.sent = output.actions[..n].to_vec();
            if let Some(r) = self.recorder.filter(|_| ep.capture == Capture::Live) {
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
            push_history(&mut ep.keypoint_history, batch[k].keypoints.clone());
            workers[i].slot = Slot::Busy(ep);
        }
        Ok(())
    }

    /// A deferred episode ended as one its recording keeps: its worker starts it again, every
    /// frame observed with depth, and its record waits for the replay.
    fn start_replay(&self, pool: &mut WorkerPool, w: &mut WorkerState, id: usize, ep: Box<Running>, record: EpisodeRecord) -> Slot {
        pool.send(id, &ToWorker::Reset(reset_request(self.protocol, &ep.plan, None, Rendering::RGBD)));
        w.expect("a recording's reset", self.faults.reset_timeout);
        Slot::Replaying(Box::new(Replay { ep, record, call: 0, steps: 0, keypoint_history: Vec::new(), mismatch: Vec::new() }))
    }

    fn replay_started(&self, pool: &mut WorkerPool, w: &mut WorkerState, id: usize, r: Box<Replay>, obs: &Observation) -> Slot {
        if let Some(rec) = self.recorder {
            start_recording(rec, &r.ep, r.ep.task.as_ref().expect("a finished episode has its task"), obs);
        }
        self.replay_call(pool, w, id, r, obs)
    }

    /// Replays the next traced call from `obs`: the policy's inputs made again (and checked
    /// against the episode's), the call's chunk and predictions to the recording, its actions
    /// to the worker.
    fn replay_call(&self, pool: &mut WorkerPool, w: &mut WorkerState, id: usize, mut r: Box<Replay>, obs: &Observation) -> Slot {
        let k = r.call;
        let call = &r.ep.trace[k];
        let prompt = r.ep.task.as_ref().map(|t| t.instruction.as_str()).unwrap_or("");
        let input = policy_observation(self.protocol, obs, prompt, call.noise_seed, &r.keypoint_history);
        let same_inputs = inputs_digest(&input) == call.inputs;
        if let Some(rec) = self.recorder {
            rec.send(RecorderMsg::Replan {
                id: r.ep.rec_id,
                replan: k as i64,
                sim_step: r.steps as i64,
                chunk: call.chunk.clone(),
                inputs: input.images,
                predictions: call.predictions.clone().map(Box::new),
            });
        }
        let request = StepRequest { actions: StepActions::Given(call.actions.clone()), observe_each_step: true, rendering: Rendering::RGBD };
        if !same_inputs && r.mismatch.is_empty() {
            r.mismatch.push(format!("the policy's inputs at call {k} (step {}) differ from the episode's", r.steps));
        }
        push_history(&mut r.keypoint_history, input.keypoints);
        pool.send(id, &ToWorker::Step(request));
        w.expect("a recording's step request", self.faults.step_timeout);
        Slot::Replaying(r)
    }

    /// A replayed call's steps go to the recording; after the last one the replay is checked
    /// against the episode (steps, outcome, final MuJoCo state) and the record is written.
    fn replay_stepped(&mut self, pool: &mut WorkerPool, w: &mut WorkerState, id: usize, book: &mut Book, mut r: Box<Replay>, s: geopredict_envs::messages::Stepped) -> Result<Slot> {
        let call = &r.ep.trace[r.call];
        if let Some(rec) = self.recorder {
            for (i, obs) in s.intermediate.iter().chain([&s.obs]).enumerate() {
                let executed = call.actions.get(i).map(|a| a.iter().map(|&v| v as f32).collect());
                let phase = call.phases.get(i).cloned();
                rec.send(RecorderMsg::Step { id: r.ep.rec_id, sim_step: (r.steps + i + 1) as i64, obs: Box::new(obs.clone()), executed, phase });
            }
        }
        r.steps += s.steps_run as usize;
        r.call += 1;
        if !s.done && r.call < r.ep.trace.len() {
            return Ok(self.replay_call(pool, w, id, r, &s.obs));
        }
        let Replay { ep, mut record, steps, mut mismatch, .. } = *r;
        if steps != record.steps || s.done != record.success {
            mismatch.push(format!("it ran {steps} steps (done: {}) where the episode ran {} (success: {})", s.done, record.steps, record.success));
        }
        if s.obs.sim_state != ep.final_state {
            mismatch.push("its final MuJoCo state differs from the episode's".into());
        }
        if !mismatch.is_empty() {
            let why = format!("the recording's re-simulation did not reproduce the episode: {}", mismatch.join("; "));
            report(&book.bar, format!("{} task {} init state {}: {why}", ep.plan.env.benchmark, ep.plan.env.task_index, ep.plan.init_state_index));
            record.recording_mismatch = Some(why);
        }
        self.finish(book, record, ep.rec_id)?;
        Ok(Slot::Idle)
    }

    fn record(&self, ep: &Running, success: bool, error: Option<String>) -> EpisodeRecord {
        let task = ep.task.clone().unwrap_or(TaskInfo { name: String::new(), instruction: String::new(), num_init_states: 0 });
        EpisodeRecord {
            suite: ep.plan.suite.clone(),
            axis: ep.plan.axis.clone(),
            benchmark: ep.plan.env.benchmark.clone(),
            task_index: ep.plan.env.task_index,
            task_name: task.name,
            instruction: task.instruction,
            instruction_task: ep.plan.env.instruction_task,
            instruction_goal_reached: ep.instruction_goal_reached,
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
            kitchen: ep.plan.kitchen.as_ref().map(|k| KitchenRecord::new(&k.spec, ep.kitchen.as_ref())),
            frames_rendered: ep.plan.kitchen.is_none().then_some(ep.frames_rendered),
            final_state_sha256: (!ep.final_state.is_empty()).then(|| state_sha256(&ep.final_state)),
            recording_mismatch: None,
        }
    }

    fn infra_failure(&mut self, book: &mut Book, ep: Running, message: &str) -> Result<()> {
        report(
            &book.bar,
            format!(
                "worker failure on {} task {} init state {}: {}",
                ep.plan.env.benchmark,
                ep.plan.env.task_index,
                ep.plan.init_state_index,
                message.lines().last().unwrap_or(message)
            ),
        );
        if ep.infra_retries < self.faults.max_retries {
            if let Some(r) = self.recorder {
                r.send(RecorderMsg::Discard { id: ep.rec_id });
            }
            if let Some(d) = self.dataset.as_deref_mut() {
                d.discard(ep.rec_id);
            }
            // The retry starts the episode from scratch, so the record is as if it ran once.
            book.queue.push_front((ep.plan, ep.infra_retries + 1));
            return Ok(());
        }
        let rec = self.record(&ep, false, Some(message.to_string()));
        self.finish(book, rec, ep.rec_id)?;
        if let Some(why) = infra_stop_reason(&book.out.new_records) {
            bail!(
                "stopping: {why}, last: {}; the {} records so far are kept in {} (worker logs in workers/); fix the setup and rerun the same command to resume",
                message.lines().last().unwrap_or(message),
                book.out.new_records.len(),
                book.run_dir.dir.display()
            );
        }
        Ok(())
    }

    fn finish(&mut self, book: &mut Book, rec: EpisodeRecord, rec_id: u64) -> Result<()> {
        // The episode's data is on disk before its record: a resume never skips a missing file.
        // A labelled episode is worth keeping when it fails: its labels say how to recover.
        let keep = rec.success || (matches!(self.actor, Actor::Labelled(..)) && rec.failure_kind == Some(FailureKind::Policy));
        if let Some(d) = self.dataset.as_deref_mut() {
            if keep {
                d.keep(rec_id, rec.success)?;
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
        book.run_dir.append(&rec)?;
        book.out.new_records.push(rec);
        let successes = book.run_dir.previous.iter().chain(&book.out.new_records).filter(|r| r.success).count();
        book.bar.set_message(format!("{successes} successes"));
        book.bar.inc(1);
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

/// A line on stderr above the progress bar (a hidden bar, when stderr is not a terminal,
/// would swallow `println`).
fn report(bar: &ProgressBar, line: String) {
    if bar.is_hidden() {
        eprintln!("{line}");
    } else {
        bar.println(line);
    }
}

/// Lets worker `i`'s expert act for one call of its waiting episode: the step request, the
/// call logged to the recording (its inputs, no chunk), and the call's keypoints in the
/// history, as they would be had the policy acted (a labelled run's policy reads them).
/// `(dataset, every_step)`: a dataset is being written; every frame renders.
fn expert_call(
    protocol: &Protocol,
    recorder: Option<&Recorder>,
    pool: &mut WorkerPool,
    w: &mut WorkerState,
    i: usize,
    (dataset, every_step): (bool, bool),
    step_timeout: Duration,
) {
    let Slot::NeedsActions(mut ep, obs) = std::mem::replace(&mut w.slot, Slot::Idle) else { unreachable!("expert call for a worker that waits for nothing") };
    let steps = protocol.replan_steps.min(ep.plan.max_steps - ep.steps) as u32;
    let observe_each_step = ep.observes_each_step(dataset);
    let rendering = Rendering { depth: observe_each_step, every_step };
    pool.send(i, &ToWorker::Step(StepRequest { actions: StepActions::Expert { steps }, observe_each_step, rendering }));
    w.expect("a step request", step_timeout);
    if recorder.is_some() && ep.capture != Capture::None {
        let prompt = ep.task.as_ref().map(|t| t.instruction.as_str()).unwrap_or("");
        let input = policy_observation(protocol, &obs, prompt, 0, &ep.keypoint_history);
        if ep.capture == Capture::Deferred {
            // The actions and phases come with the worker's reply.
            let call = TracedCall { inputs: inputs_digest(&input), noise_seed: 0, chunk: Vec::new(), predictions: None, actions: Vec::new(), phases: Vec::new() };
            ep.trace.push(call);
        } else if let Some(r) = recorder {
            let (id, replan, sim_step) = (ep.rec_id, ep.replans as i64, ep.steps as i64);
            r.send(RecorderMsg::Replan { id, replan, sim_step, chunk: Vec::new(), inputs: input.images, predictions: None });
        }
    }
    push_history(&mut ep.keypoint_history, policy_keypoints(&obs));
    ep.replans += 1;
    w.slot = Slot::Busy(ep);
}

/// sha256 of everything a policy is fed at one call: two calls that agree here saw the same
/// pixels, state, prompt, keypoints, history, cameras and noise seed.
fn inputs_digest(o: &PolicyObservation) -> [u8; 32] {
    let mut h = Sha256::new();
    for img in &o.images {
        h.update(img.key.as_bytes());
        h.update([img.height as u64, img.width as u64].map(u64::to_le_bytes).concat());
        h.update(&img.rgb);
    }
    h.update(o.prompt.as_bytes());
    let floats = o.state.iter().chain(o.keypoints.iter().chain(o.keypoint_history.iter().flatten()).flatten());
    for c in &o.cameras {
        h.update(c.name.as_bytes());
        let geometry = c.intrinsics.iter().flatten().chain(c.cam_to_world.iter().flatten());
        h.update(geometry.flat_map(|v| v.to_le_bytes()).collect::<Vec<u8>>());
    }
    h.update(floats.flat_map(|v| v.to_le_bytes()).collect::<Vec<u8>>());
    h.update(o.noise_seed.to_le_bytes());
    h.finalize().into()
}

/// Hex sha256 of a flattened MuJoCo state's little-endian bytes.
fn state_sha256(state: &[f64]) -> String {
    let bytes: Vec<u8> = state.iter().flat_map(|v| v.to_le_bytes()).collect();
    Sha256::digest(&bytes).iter().map(|b| format!("{b:02x}")).collect()
}

/// Opens an episode's recording with its task card and first observation (sim step 0).
fn start_recording(r: &Recorder, ep: &Running, task: &TaskInfo, obs: &Observation) {
    r.send(RecorderMsg::Start {
        id: ep.rec_id,
        suite: ep.plan.suite.clone(),
        task_index: ep.plan.env.task_index,
        init_state_index: ep.plan.init_state_index,
        description: describe_episode(&ep.plan, task, ep.kitchen.as_ref()),
    });
    r.send(RecorderMsg::Step { id: ep.rec_id, sim_step: 0, obs: Box::new(obs.clone()), executed: None, phase: None });
}

/// Appends one policy call's keypoints to an episode's history, keeping the newest.
fn push_history(history: &mut Vec<Vec<[f32; 3]>>, keypoints: Vec<[f32; 3]>) {
    history.push(keypoints);
    if history.len() > MAX_KEYPOINT_HISTORY {
        history.remove(0);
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
fn describe_episode(plan: &EpisodePlan, task: &TaskInfo, kitchen: Option<&KitchenEpisode>) -> String {
    match (&plan.kitchen, kitchen) {
        (Some(k), Some(e)) => {
            let objects: Vec<String> = e.objects.iter().map(|o| format!("{} ({}: {})", o.name, o.category, o.instance)).collect();
            format!(
                "# {}\n\nRoboCasa {} `{}` (`{}`), trial {}, seed {}, layout {:?} style {:?}, objects {}, at most {} policy steps",
                task.instruction,
                k.spec.robocasa_version,
                task.name,
                k.spec.env_name,
                plan.init_state_index,
                plan.seed,
                e.layout_id,
                e.style_id,
                objects.join(", "),
                plan.max_steps
            )
        }
        _ => format!(
            "# {}\n\n{} task {}: `{}`, init state {}, seed {}, at most {} policy steps",
            task.instruction, plan.suite, plan.env.task_index, task.name, plan.init_state_index, plan.seed, plan.max_steps
        ),
    }
}

fn message_name(msg: &FromWorker) -> &'static str {
    match msg {
        FromWorker::Hello(_) => "Hello",
        FromWorker::EpisodeStarted(_) => "EpisodeStarted",
        FromWorker::Stepped(_) => "Stepped",
        FromWorker::DemoFile { .. } => "DemoFile",
        FromWorker::Replayed(_) => "Replayed",
        FromWorker::KitchenStarted(_) => "KitchenStarted",
        FromWorker::Failed { .. } => "Failed",
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::protocol::plan::plan_episodes;
    use crate::protocol::resolve_suites;




    #[test]
    fn the_experts_turns_are_seeded_per_call_and_take_their_share() {
        let p = Protocol::load("openpi").unwrap();
        let plan = plan_episodes(&p, &resolve_suites("libero-object").unwrap(), Some(&[0]), 0..2, None).unwrap();
        let turns = |ep: &EpisodePlan, share: f64| (0..2000u64).map(|k| expert_turn(ep, k, share)).collect::<Vec<_>>();
        assert!(turns(&plan[0], 0.0).iter().all(|t| !t), "share 0: the policy alone");
        assert!(turns(&plan[0], 1.0).iter().all(|&t| t), "share 1: the expert alone");
        let half = turns(&plan[0], 0.5);
        let n = half.iter().filter(|&&t| t).count();
        assert!((900..1100).contains(&n), "{n} of 2000 calls at share 0.5");
        assert_eq!(half, turns(&plan[0].clone(), 0.5), "a rerun makes the same choices");
        assert_ne!(half, turns(&plan[1], 0.5), "another episode makes others");
        // A larger share keeps every turn of a smaller one (one uniform draw per call).
        let more = turns(&plan[0], 0.7);
        assert!(half.iter().zip(&more).all(|(&a, &b)| !a || b));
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
