//! geopredict-eval's orchestrator: CLI lowering ([`cli`]), protocols as data ([`protocol`]),
//! the observation → policy-input transform ([`transform`]), env worker processes
//! ([`workers`]), the episode loop ([`orchestrator`]), records and run folders
//! ([`records`]), success tables ([`summary`]), Rerun recordings ([`recording`]) and the speed
//! benchmark ([`bench`]).
//! [`run::evaluate`] joins them for one evaluation.

pub mod bench;
pub mod cli;
pub mod orchestrator;
pub mod protocol;
pub mod recording;
pub mod records;
pub mod run;
pub mod stamp;
pub mod summary;
pub mod transform;
pub mod workers;
