//! The pyo3 bridge to one LIBERO task env (`python/libero_bridge.py`).
//!
//! Everything here must run on the thread that started Python and built the env: an EGL
//! context is current on one thread only, and stepping from another renders blank frames.

use anyhow::{bail, Context, Result};
use numpy::PyReadonlyArray2;
use pyo3::prelude::*;
use pyo3::types::PyModule;

use crate::bridge::{py_error, read_observation, vec_n};
use crate::messages::{EnvSpec, ExpertSpec, ExpertStep, FixturePose, Observation, Rendering, TaskInfo};

pub const BRIDGE_SOURCE: &str = include_str!("../python/libero_bridge.py");
pub const EXPERT_SOURCE: &str = include_str!("../python/libero_expert.py");

/// One built env and what it was built for.
pub struct LiberoEnv<'py> {
    env: Bound<'py, PyAny>,
    pub spec: EnvSpec,
    pub task: TaskInfo,
}

impl<'py> LiberoEnv<'py> {
    pub fn new(bridge: &Bound<'py, PyModule>, spec: &EnvSpec) -> Result<Self> {
        let py = bridge.py();
        let init_file = spec.init_states_file.as_ref().map(|p| p.to_string_lossy().into_owned());
        let env = bridge
            .getattr("LiberoTaskEnv")?
            .call1((
                spec.benchmark.as_str(),
                spec.task_index,
                spec.render_size,
                spec.cameras.clone(),
                spec.hard_reset,
                spec.fast_render,
                init_file,
                spec.instruction_task,
                spec.bddl_instruction,
            ))
            .map_err(|e| py_error(py, e))
            .with_context(|| format!("building the LIBERO env for {} task {}", spec.benchmark, spec.task_index))?;
        let task = TaskInfo {
            name: env.getattr("task_name")?.extract()?,
            instruction: env.getattr("instruction")?.extract()?,
            num_init_states: env.call_method0("num_init_states")?.extract()?,
        };
        Ok(Self { env, spec: spec.clone(), task })
    }

    /// Resets to init state `init_state_index`, with `fixtures` moved where they say first;
    /// the init state's frames render when `observed`.
    pub fn reset(&self, init_state_index: usize, seed: u64, reset_sim_data: bool, fixtures: &[FixturePose], observed: bool) -> Result<()> {
        let fixtures: Vec<(&str, Vec<f64>)> = fixtures.iter().map(|f| (f.body.as_str(), f.pose.to_vec())).collect();
        self.env
            .call_method1("reset", (init_state_index, seed, reset_sim_data, fixtures, observed))
            .map_err(|e| py_error(self.env.py(), e))?;
        Ok(())
    }

    /// Whether observed frames carry depth and whether unread ones render too, until changed.
    pub fn configure_rendering(&self, rendering: Rendering) -> Result<()> {
        self.env
            .call_method1("configure_rendering", (rendering.depth, rendering.every_step))
            .map_err(|e| py_error(self.env.py(), e))?;
        Ok(())
    }

    /// With another task's instruction (`EnvSpec::instruction_task`): whether that task's goal
    /// holds in this scene now (None: its own instruction, or the goal names an absent object).
    pub fn instruction_goal(&self) -> Result<Option<bool>> {
        let py = self.env.py();
        Ok(self.env.call_method0("instruction_goal").map_err(|e| py_error(py, e))?.extract()?)
    }

    /// Camera frames this env has rendered since it was built.
    pub fn frames_rendered(&self) -> Result<u64> {
        Ok(self.env.getattr("frames_rendered")?.extract()?)
    }

    /// One env step, its frames rendered when `observed`; returns `done`.
    pub fn step(&self, action: &[f64], observed: bool) -> Result<bool> {
        let py = self.env.py();
        let a = numpy::PyArray1::from_slice(py, action);
        let done = self.env.call_method1("step", (a, observed)).map_err(|e| py_error(py, e))?;
        Ok(done.extract()?)
    }

    /// Builds this episode's scripted expert from the current state (call after the wait steps).
    pub fn start_expert(&self, spec: &ExpertSpec) -> Result<()> {
        let py = self.env.py();
        if let Some(reason) = self.env.call_method0("expert_plan_error").map_err(|e| py_error(py, e))?.extract::<Option<String>>()? {
            bail!("the scripted expert has no plan for {} task {}: {reason}", self.spec.benchmark, self.spec.task_index);
        }
        self.env
            .call_method1("start_expert", (spec.seed, spec.noise_std, spec.randomize, spec.gain, spec.cone, spec.labelling))
            .map_err(|e| py_error(py, e))?;
        Ok(())
    }

    /// One env step chosen by the expert; returns `done` and what the expert did.
    pub fn expert_step(&self, observed: bool) -> Result<(bool, ExpertStep)> {
        let py = self.env.py();
        let r = self.env.call_method1("expert_step", (observed,)).map_err(|e| py_error(py, e))?;
        let (done, label, executed, phase): (bool, Bound<'_, PyAny>, Bound<'_, PyAny>, String) = r.extract()?;
        Ok((done, ExpertStep { label: vec_n(&label)?, executed: vec_n(&executed)?, phase }))
    }

    /// Executes `action` while the expert labels the state it was taken in (DAgger).
    pub fn expert_label_step(&self, action: &[f64], observed: bool) -> Result<(bool, ExpertStep)> {
        let py = self.env.py();
        let a = numpy::PyArray1::from_slice(py, action);
        let r = self.env.call_method1("expert_label_step", (a, observed)).map_err(|e| py_error(py, e))?;
        let (done, label, executed, phase): (bool, Bound<'_, PyAny>, Bound<'_, PyAny>, String) = r.extract()?;
        Ok((done, ExpertStep { label: vec_n(&label)?, executed: vec_n(&executed)?, phase }))
    }

    /// One demo of a LIBERO HDF5 file: its name, recorded states and actions.
    pub fn load_demo(&self, file: &std::path::Path, demo_index: usize) -> Result<(String, Vec<Vec<f64>>, Vec<[f64; 7]>)> {
        let py = self.env.py();
        let r = self
            .env
            .call_method1("load_demo", (file.to_string_lossy().as_ref(), demo_index))
            .map_err(|e| py_error(py, e))?;
        let (name, states, actions): (String, PyReadonlyArray2<f64>, PyReadonlyArray2<f64>) = r.extract()?;
        let states = states.as_array().rows().into_iter().map(|r| r.to_vec()).collect();
        let actions = actions.as_array().rows().into_iter().map(|r| std::array::from_fn(|i| r[i])).collect();
        Ok((name, states, actions))
    }

    /// Sets a recorded flattened MuJoCo state (LIBERO's `set_init_state`).
    pub fn set_state(&self, state: &[f64]) -> Result<()> {
        let py = self.env.py();
        let a = numpy::PyArray1::from_slice(py, state);
        self.env.call_method1("set_state", (a,)).map_err(|e| py_error(py, e))?;
        Ok(())
    }

    pub fn check_success(&self) -> Result<bool> {
        Ok(self.env.call_method0("check_success").map_err(|e| py_error(self.env.py(), e))?.extract()?)
    }

    pub fn close(self) {
        // Best effort: a failing close only leaks a GL context in a process that moves on.
        let _ = self.env.getattr("env").and_then(|e| e.call_method0("close"));
    }

    /// Reads the current observation; arrays are borrowed from numpy, flipped upright here.
    pub fn observe(&self) -> Result<Observation> {
        let d = self.env.call_method0("observe").map_err(|e| py_error(self.env.py(), e))?;
        read_observation(&d)
    }
}

/// The task index and demo names of a LIBERO demonstration file (no env is built).
pub fn identify_demo_file(bridge: &Bound<'_, PyModule>, benchmark: &str, file: &std::path::Path) -> Result<(usize, Vec<String>)> {
    let py = bridge.py();
    let r = bridge
        .getattr("identify_demo_file")?
        .call1((benchmark, file.to_string_lossy().as_ref()))
        .map_err(|e| py_error(py, e))?;
    Ok(r.extract()?)
}
