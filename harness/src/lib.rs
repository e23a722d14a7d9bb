//! geopredict-eval's library: the rooms below, each with one job. Imports point down the list's
//! layers: features (`bench`, `nightly`, `train`, `openpi_ws`'s server) → `run` → the parts
//! it joins (`dataset`, `recording`, `robocasa`, `policies`, `workers`, `openpi_ws`'s client)
//! → foundations (`protocol`, `results`). Nothing imports [`cli`], which only parses flags
//! into the rooms' own types and dispatches. `tests/rooms.rs` checks these rules.
//!
//! [`run::evaluate`] joins the rest for one evaluation.

// Foundations: what a run is, and what it leaves behind.
pub mod protocol;
pub mod results;

// The parts a run is made of.
pub mod dataset;
pub mod openpi_ws;
pub mod policies;
pub mod recording;
pub mod robocasa;
pub mod workers;

// Evaluations, and the features built on them.
pub mod bench;
pub mod nightly;
pub mod run;
pub mod train;

pub mod cli;
