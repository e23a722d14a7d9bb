//! The env worker: a process that embeds CPython, owns one env on its main thread (a LIBERO
//! task's, or on the `robocasa` stack one RoboCasa trial's) and answers [`ToWorker`] requests
//! read from stdin with [`FromWorker`] frames on its stdout.
//!
//! Python (and MuJoCo's C code) may print to fd 1 at any time, so at start the protocol
//! stream is moved to a private duplicate of fd 1 and fd 1 is pointed at stderr.

use std::fs::File;
use std::io::{self, BufReader, BufWriter, Write};
use std::os::fd::FromRawFd;
use std::time::Instant;

use anyhow::{bail, Context, Result};
use pyo3::prelude::*;

use crate::bridge::load_bridge;
use crate::framing::{read_frame, write_frame};
use crate::libero::{identify_demo_file, LiberoEnv};
use crate::messages::{
    EnvSpec, EpisodeStarted, ExpertStep, FromWorker, Hello, KitchenSpec, KitchenStarted, Observation, Rendering, ReplayRequest, Replayed, ResetRequest,
    StepActions, StepRequest, Stepped, ToWorker, WORKER_PROTOCOL_VERSION,
};
use crate::pyenv::{PythonEnv, Stack};
use crate::robocasa::KitchenEnv;

/// Runs the worker until `Shutdown` or the end of stdin. Call on the process's main thread.
pub fn run(python: &PythonEnv) -> Result<()> {
    die_with_parent()?;
    let mut out = BufWriter::new(take_protocol_stdout()?);
    // Read once at interpreter start, so they must be set before pyo3 initialises Python.
    // SAFETY: no other thread exists yet in this process.
    unsafe {
        if std::env::var_os("MUJOCO_GL").is_none() {
            std::env::set_var("MUJOCO_GL", "egl");
        }
        std::env::set_var("PYTHONUNBUFFERED", "1");
    }
    let mut input = BufReader::new(io::stdin().lock());
    Python::attach(|py| -> Result<()> {
        let bridge = load_bridge(py, python)?;
        let packages = bridge.getattr("package_versions")?.call0()?.extract()?;
        write_frame(
            &mut out,
            &FromWorker::Hello(Hello { protocol_version: WORKER_PROTOCOL_VERSION, pid: std::process::id(), packages }),
        )?;
        let robocasa = python.stack == Stack::RoboCasa;
        let mut env: Option<LiberoEnv> = None;
        let mut kitchen: Option<KitchenEnv> = None;
        loop {
            let Some(msg) = read_frame::<_, ToWorker>(&mut input)? else { return Ok(()) };
            let reply = match msg {
                ToWorker::Shutdown => return Ok(()),
                ToWorker::StartKitchen(spec) if robocasa => start_kitchen(&bridge, &mut kitchen, &spec).map(FromWorker::KitchenStarted),
                ToWorker::Step(req) if robocasa => step(kitchen.as_ref(), &req).map(FromWorker::Stepped),
                _ if robocasa => Err(anyhow::anyhow!("this worker runs RoboCasa kitchens: only StartKitchen and Step requests")),
                ToWorker::Reset(req) => reset(&bridge, &mut env, &req).map(FromWorker::EpisodeStarted),
                ToWorker::Step(req) => step(env.as_ref(), &req).map(FromWorker::Stepped),
                ToWorker::IdentifyDemos { benchmark, file } => identify_demo_file(&bridge, &benchmark, &file)
                    .map(|(task_index, demos)| FromWorker::DemoFile { task_index, demos }),
                ToWorker::Replay(req) => replay(&bridge, &mut env, &req).map(FromWorker::Replayed),
                ToWorker::StartKitchen(_) => Err(anyhow::anyhow!("this worker runs the {} LIBERO stack, not RoboCasa", python.stack)),
            };
            let reply = reply.unwrap_or_else(|e| {
                // The env may be half-broken after an exception: rebuild it on the next reset.
                if let Some(old) = env.take() {
                    old.close();
                }
                if let Some(old) = kitchen.take() {
                    old.close();
                }
                FromWorker::Failed { message: format!("{e:#}") }
            });
            write_frame(&mut out, &reply)?;
        }
    })
}

/// Builds and resets a RoboCasa trial's env, closing the previous trial's first.
fn start_kitchen<'py>(
    bridge: &Bound<'py, pyo3::types::PyModule>,
    kitchen: &mut Option<KitchenEnv<'py>>,
    spec: &KitchenSpec,
) -> Result<KitchenStarted> {
    if let Some(old) = kitchen.take() {
        old.close();
    }
    let t = Instant::now();
    let (env, episode) = KitchenEnv::start(bridge, spec)?;
    let env_build_s = t.elapsed().as_secs_f64();
    let obs = env.observe()?;
    *kitchen = Some(env);
    Ok(KitchenStarted { episode, env_build_s, obs })
}

/// The env for `spec`, built unless the worker already has it; with the build time.
fn env_for<'a, 'py>(
    bridge: &Bound<'py, pyo3::types::PyModule>,
    env: &'a mut Option<LiberoEnv<'py>>,
    spec: &EnvSpec,
) -> Result<(&'a LiberoEnv<'py>, Option<f64>)> {
    let mut built = None;
    if env.as_ref().map(|e| &e.spec) != Some(spec) {
        if let Some(old) = env.take() {
            old.close();
        }
        let t = Instant::now();
        *env = Some(LiberoEnv::new(bridge, spec)?);
        built = Some(t.elapsed().as_secs_f64());
    }
    Ok((env.as_ref().expect("env was just built"), built))
}

fn reset<'py>(
    bridge: &Bound<'py, pyo3::types::PyModule>,
    env: &mut Option<LiberoEnv<'py>>,
    req: &ResetRequest,
) -> Result<EpisodeStarted> {
    let (e, env_build_s) = env_for(bridge, env, &req.env)?;
    let frames_before = e.frames_rendered()?;
    e.configure_rendering(req.rendering)?;
    // Only the settled state is read: the init state renders when no wait step follows it,
    // else the last wait step does.
    e.reset(req.init_state_index, req.seed, req.reset_sim_data, &req.fixtures, req.wait_steps == 0)?;
    for i in 0..req.wait_steps {
        // openpi ignores `done` while objects settle; so do we.
        e.step(&req.wait_action, i + 1 == req.wait_steps)?;
    }
    // The expert reads object poses after they settled, as a human demonstrator would.
    if let Some(spec) = &req.expert {
        e.start_expert(spec)?;
    }
    let obs = e.observe()?;
    Ok(EpisodeStarted { task: e.task.clone(), env_build_s, obs, frames_rendered: e.frames_rendered()? - frames_before })
}

fn replay<'py>(bridge: &Bound<'py, pyo3::types::PyModule>, env: &mut Option<LiberoEnv<'py>>, req: &ReplayRequest) -> Result<Replayed> {
    let (e, _) = env_for(bridge, env, &req.env)?;
    // Datasets keep every frame with its depth.
    e.configure_rendering(Rendering::RGBD)?;
    let (demo, states, actions) = e.load_demo(&req.file, req.demo_index)?;
    let mut observations = Vec::with_capacity(states.len());
    for state in &states {
        e.set_state(state)?;
        observations.push(e.observe()?);
    }
    Ok(Replayed { task: e.task.clone(), demo, observations, actions })
}

/// What a step request needs of an env. `observed`: the step's observation is read, so its
/// frames render (a RoboCasa kitchen renders every step, as robosuite does).
trait StepEnv {
    fn configure_rendering(&self, rendering: Rendering) -> Result<()>;
    fn frames_rendered(&self) -> Result<u64>;
    fn step(&self, action: &[f64], observed: bool) -> Result<bool>;
    fn observe(&self) -> Result<Observation>;
    fn expert_step(&self, observed: bool) -> Result<(bool, ExpertStep)>;
    fn expert_label_step(&self, action: &[f64], observed: bool) -> Result<(bool, ExpertStep)>;
    /// The prompted task's goal when it is another task's (LIBERO's `--instruction-shift`).
    fn instruction_goal(&self) -> Result<Option<bool>> {
        Ok(None)
    }
}

impl StepEnv for LiberoEnv<'_> {
    fn configure_rendering(&self, rendering: Rendering) -> Result<()> {
        LiberoEnv::configure_rendering(self, rendering)
    }
    fn instruction_goal(&self) -> Result<Option<bool>> {
        LiberoEnv::instruction_goal(self)
    }
    fn frames_rendered(&self) -> Result<u64> {
        LiberoEnv::frames_rendered(self)
    }
    fn step(&self, action: &[f64], observed: bool) -> Result<bool> {
        LiberoEnv::step(self, action, observed)
    }
    fn observe(&self) -> Result<Observation> {
        LiberoEnv::observe(self)
    }
    fn expert_step(&self, observed: bool) -> Result<(bool, ExpertStep)> {
        LiberoEnv::expert_step(self, observed)
    }
    fn expert_label_step(&self, action: &[f64], observed: bool) -> Result<(bool, ExpertStep)> {
        LiberoEnv::expert_label_step(self, action, observed)
    }
}

impl StepEnv for KitchenEnv<'_> {
    fn configure_rendering(&self, _rendering: Rendering) -> Result<()> {
        Ok(())
    }
    fn frames_rendered(&self) -> Result<u64> {
        Ok(0)
    }
    fn step(&self, action: &[f64], _observed: bool) -> Result<bool> {
        KitchenEnv::step(self, action)
    }
    fn observe(&self) -> Result<Observation> {
        KitchenEnv::observe(self)
    }
    fn expert_step(&self, _observed: bool) -> Result<(bool, ExpertStep)> {
        bail!("the scripted expert drives LIBERO tasks only (tasks/expert.toml); RoboCasa has none")
    }
    fn expert_label_step(&self, _action: &[f64], observed: bool) -> Result<(bool, ExpertStep)> {
        self.expert_step(observed)
    }
}

fn step(env: Option<&impl StepEnv>, req: &StepRequest) -> Result<Stepped> {
    let Some(e) = env else { bail!("step before any successful reset") };
    e.configure_rendering(req.rendering)?;
    let frames_before = e.frames_rendered()?;
    let mut steps_run = 0;
    let mut done = false;
    let mut intermediate = Vec::new();
    let mut expert = Vec::new();
    let n = match &req.actions {
        StepActions::Given(actions) | StepActions::Labelled(actions) => actions.len(),
        StepActions::Expert { steps } => *steps as usize,
    };
    for i in 0..n {
        // The last step's observation is sent back; the others' only with observe_each_step.
        let observed = req.observe_each_step || i + 1 == n;
        done = match &req.actions {
            StepActions::Given(actions) => e.step(&actions[i], observed)?,
            StepActions::Expert { .. } => {
                let (done, step) = e.expert_step(observed)?;
                expert.push(step);
                done
            }
            StepActions::Labelled(actions) => {
                let (done, step) = e.expert_label_step(&actions[i], observed)?;
                expert.push(step);
                done
            }
        };
        steps_run += 1;
        if done {
            break;
        }
        if req.observe_each_step && i + 1 < n {
            intermediate.push(e.observe()?);
        }
    }
    let obs = e.observe()?;
    let instruction_goal = e.instruction_goal()?;
    Ok(Stepped { steps_run, done, obs, intermediate, expert, frames_rendered: e.frames_rendered()? - frames_before, instruction_goal })
}

/// The kernel kills this worker when the orchestrator dies, even by SIGKILL (a closed stdin
/// would only be seen at the next read, after a step that may never end): no orphaned envs.
fn die_with_parent() -> Result<()> {
    // SAFETY: prctl/getppid have no memory effects.
    unsafe {
        if libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGKILL) != 0 {
            return Err(io::Error::last_os_error()).context("prctl(PR_SET_PDEATHSIG)");
        }
        // The parent may have died before the prctl: then we were re-parented already.
        if libc::getppid() == 1 {
            bail!("the orchestrator exited before this worker started");
        }
    }
    Ok(())
}

/// Duplicates fd 1 for the protocol and points fd 1 at stderr.
fn take_protocol_stdout() -> Result<impl Write> {
    io::stdout().flush()?;
    // SAFETY: plain fd syscalls on fds this process owns; the duplicate is owned by the File.
    unsafe {
        let fd = libc::dup(1);
        if fd < 0 {
            return Err(io::Error::last_os_error()).context("dup(stdout)");
        }
        if libc::dup2(2, 1) < 0 {
            return Err(io::Error::last_os_error()).context("dup2(stderr, stdout)");
        }
        Ok(File::from_raw_fd(fd))
    }
}
