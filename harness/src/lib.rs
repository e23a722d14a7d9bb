//! geopredict-eval's orchestrator: CLI lowering ([`cli`]), protocols as data ([`protocol`]),
//! the observation → policy-input transform ([`transform`]), env worker processes
//! ([`workers`]), the episode loop ([`orchestrator`]), records and run folders
//! ([`records`]), success tables ([`summary`]), Rerun recordings ([`recording`]), the speed
//! benchmark ([`bench`]), the scripted expert's coverage ([`expert`]) and demonstration
//! datasets ([`dataset`], recorded by `record`, imported from LIBERO's HDF5 by [`import`]).
//! Training on those datasets is [`train`]. RoboCasa's task registry and install check are
//! [`robocasa`]. [`run::evaluate`] joins the rest for one evaluation.

pub mod bench;
pub mod cli;
pub mod dataset;
pub mod expert;
pub mod import;
pub mod merge;
pub mod openpi_ws;
pub mod orchestrator;
pub mod preflight;
pub mod protocol;
pub mod recording;
pub mod records;
pub mod replay;
pub mod report;
pub mod robocasa;
pub mod run;
pub mod shard;
pub mod spec;
pub mod stamp;
pub mod summary;
pub mod train;
pub mod transform;
pub mod workers;
