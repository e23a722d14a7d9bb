//! What a run leaves behind: per-episode records and run folders ([`records`]: episodes.jsonl,
//! run.json, shard and merge identities), success tables ([`summary`]: CSV, JSON, Markdown,
//! Wilson intervals), and what every result is stamped with ([`stamp`]: git revision, UTC
//! time, file content hashes).
//!
//! A foundation room: it imports nothing else of the crate.

pub mod records;
pub mod stamp;
pub mod summary;
