//! The pyo3 bridge to one RoboCasa trial (`python/robocasa_bridge.py`), run by a worker on the
//! `robocasa` stack: the env is built for the trial ([`KitchenSpec`]) and reset once; each step
//! takes the policy's 7-D arm command, which the bridge turns into the robot's full action with
//! base and torso held; `done` is the task's `_check_success()`.

use anyhow::{Context, Result};
use pyo3::prelude::*;
use pyo3::types::PyModule;

use crate::bridge::{py_error, read_observation};
use crate::messages::{KitchenEpisode, KitchenObject, KitchenSpec, Observation};

pub const BRIDGE_SOURCE: &str = include_str!("../python/robocasa_bridge.py");

pub struct KitchenEnv<'py> {
    env: Bound<'py, PyAny>,
}

impl<'py> KitchenEnv<'py> {
    /// Builds the trial's env and resets it; returns what the episode runs in.
    pub fn start(bridge: &Bound<'py, PyModule>, spec: &KitchenSpec) -> Result<(Self, KitchenEpisode)> {
        let py = bridge.py();
        let what = || format!("building the RoboCasa {} env {} (seed {})", spec.robocasa_version, spec.env_name, spec.seed);
        let env = bridge
            .getattr("RoboCasaTaskEnv")?
            .call1((serde_json::to_string(spec)?,))
            .map_err(|e| py_error(py, e))
            .with_context(what)?;
        let env = Self { env };
        let meta = env.env.call_method0("reset").map_err(|e| py_error(py, e)).with_context(what)?;
        let mut objects = Vec::new();
        for obj in meta.get_item("objects")?.try_iter()? {
            let obj = obj?;
            objects.push(KitchenObject {
                name: obj.get_item("name")?.extract()?,
                category: obj.get_item("category")?.extract()?,
                instance: obj.get_item("instance")?.extract()?,
            });
        }
        let episode = KitchenEpisode {
            lang: meta.get_item("lang")?.extract()?,
            layout_id: meta.get_item("layout_id")?.extract()?,
            style_id: meta.get_item("style_id")?.extract()?,
            objects,
            controller: meta.get_item("controller")?.extract()?,
            action_dim: meta.get_item("action_dim")?.extract()?,
        };
        Ok((env, episode))
    }

    /// One env step from a 7-D arm command (OSC_POSE delta, gripper); returns the task's success.
    pub fn step(&self, arm_command: &[f64]) -> Result<bool> {
        let py = self.env.py();
        let a = numpy::PyArray1::from_slice(py, arm_command);
        Ok(self.env.call_method1("step", (a,)).map_err(|e| py_error(py, e))?.extract()?)
    }

    pub fn observe(&self) -> Result<Observation> {
        let d = self.env.call_method0("observe").map_err(|e| py_error(self.env.py(), e))?;
        read_observation(&d)
    }

    pub fn close(self) {
        // Best effort, as for LIBERO: a failing close only leaks a GL context.
        let _ = self.env.call_method0("close");
    }
}
