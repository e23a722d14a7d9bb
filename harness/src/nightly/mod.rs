//! Scale-out and nightly tables, which read and write run folders: `merge` joins shard
//! folders into one run, `report` writes the paired tables (Wilson, exact McNemar, Holm, the
//! paper's numbers, history), and `preflight` checks settled observations against golden
//! fingerprints before a long run.

pub mod merge;
pub mod preflight;
pub mod report;
