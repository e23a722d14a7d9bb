//! The simulator side of geopredict-eval. Every line of Python and all pyo3 code live here.
//!
//! - [`messages`]: what the orchestrator and an env worker say to each other
//!   ([`messages::ToWorker`], [`messages::FromWorker`], [`messages::Observation`]).
//! - [`framing`]: length-prefixed MessagePack frames over pipes.
//! - [`worker`]: the worker process's loop (one env on the main thread).
//! - [`bridge`]: the embedded interpreter: venv, bridge modules, observations read from Python.
//! - [`libero`]: the pyo3 bridge to `python/libero_bridge.py`.
//! - [`robocasa`]: the pyo3 bridge to `python/robocasa_bridge.py` (one RoboCasa trial).
//! - [`pyenv`]: the pinned Python stacks in project-local venvs, installed on first use.

pub mod bridge;
pub mod framing;
pub mod libero;
pub mod messages;
pub mod pyenv;
pub mod robocasa;
pub mod worker;
