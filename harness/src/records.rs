//! Episode records and the run's output folder: `episodes.jsonl` (one line per finished
//! episode, appended and flushed as each finishes) and `run.json` (what produced them).
//!
//! A folder belongs to one protocol and one policy: reopening it with the same settings
//! resumes (finished episodes are skipped), anything else is refused before a byte is written.

use std::collections::{BTreeMap, BTreeSet};
use std::fs::{self, File, OpenOptions};
use std::io::{BufRead, BufReader, Write};
use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use serde::{Deserialize, Serialize};

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum FailureKind {
    /// The episode ran to its end and the task was not achieved.
    Policy,
    /// The simulator or a worker failed (after retries); says nothing about the policy.
    Infra,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpisodeRecord {
    pub suite: String,
    pub benchmark: String,
    pub task_index: usize,
    pub task_name: String,
    pub instruction: String,
    pub init_state_index: usize,
    pub seed: u64,
    pub success: bool,
    /// Policy steps executed (wait steps not counted).
    pub steps: usize,
    pub max_steps: usize,
    /// Reset through the last step, seconds (env construction excluded).
    pub wall_s: f64,
    /// Seconds this episode's reset spent building the env (0 when the worker reused one).
    pub env_build_s: f64,
    /// Unix time the episode's reset was sent.
    pub started_at: f64,
    pub failure_kind: Option<FailureKind>,
    /// Worker failures retried before this record (counted even when the retry succeeded).
    pub infra_retries: u32,
    pub error: Option<String>,
    /// End-effector position at the end: a cheap fingerprint of the trajectory.
    pub final_eef_pos: [f64; 3],
    pub policy: String,
    pub protocol: String,
    pub protocol_hash: String,
}

impl EpisodeRecord {
    pub fn key(&self) -> (String, usize, usize) {
        (self.benchmark.clone(), self.task_index, self.init_state_index)
    }
}

/// What produced a run folder; written once when the folder is created.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RunInfo {
    pub harness_version: String,
    pub git_revision: String,
    pub protocol: String,
    pub protocol_hash: String,
    pub protocol_settings: serde_json::Value,
    pub policy: String,
    pub python_stack: String,
    /// Filled from the first worker's Hello.
    pub packages: BTreeMap<String, String>,
    pub created: String,
    pub command: Vec<String>,
}

pub const EPISODES_FILE: &str = "episodes.jsonl";
pub const RUN_FILE: &str = "run.json";

/// Reads every record of a folder's `episodes.jsonl` (empty if there is none).
pub fn read_records(dir: &Path) -> Result<Vec<EpisodeRecord>> {
    let path = dir.join(EPISODES_FILE);
    let Ok(file) = File::open(&path) else { return Ok(Vec::new()) };
    let mut out = Vec::new();
    for (i, line) in BufReader::new(file).lines().enumerate() {
        let line = line?;
        if line.trim().is_empty() {
            continue;
        }
        let rec: EpisodeRecord = serde_json::from_str(&line).with_context(|| {
            format!("{} line {} is corrupt; move the file away or choose another --out", path.display(), i + 1)
        })?;
        out.push(rec);
    }
    Ok(out)
}

pub fn read_run_info(dir: &Path) -> Result<Option<RunInfo>> {
    let path = dir.join(RUN_FILE);
    if !path.exists() {
        return Ok(None);
    }
    let text = fs::read_to_string(&path)?;
    let info = serde_json::from_str(&text)
        .with_context(|| format!("{} is corrupt; move it away or choose another --out", path.display()))?;
    Ok(Some(info))
}

/// An output folder opened for appending.
pub struct RunDir {
    pub dir: PathBuf,
    pub previous: Vec<EpisodeRecord>,
    episodes: File,
}

impl RunDir {
    /// Opens or creates `dir` for `info`'s protocol and policy. Refuses a folder holding
    /// results of another protocol or policy, or corrupt results.
    pub fn open(dir: &Path, info: &RunInfo) -> Result<Self> {
        let previous = read_records(dir)?;
        let existing = read_run_info(dir)?;
        if let Some(old) = &existing {
            check_same_run(dir, &old.protocol, &old.protocol_hash, &old.policy, info)?;
        }
        for r in &previous {
            check_same_run(dir, &r.protocol, &r.protocol_hash, &r.policy, info)?;
        }
        if existing.is_none() && !previous.is_empty() {
            bail!("{} has episodes but no {RUN_FILE}; choose another --out", dir.display());
        }
        fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
        if existing.is_none() {
            write_atomic(&dir.join(RUN_FILE), serde_json::to_string_pretty(info)?.as_bytes())?;
        }
        let episodes = OpenOptions::new().create(true).append(true).open(dir.join(EPISODES_FILE))?;
        Ok(Self { dir: dir.to_path_buf(), previous, episodes })
    }

    /// Episodes already recorded (resume skips them).
    pub fn done_keys(&self) -> BTreeSet<(String, usize, usize)> {
        self.previous.iter().map(EpisodeRecord::key).collect()
    }

    /// Appends one record and flushes it to disk.
    pub fn append(&mut self, rec: &EpisodeRecord) -> Result<()> {
        let mut line = serde_json::to_string(rec)?;
        line.push('\n');
        self.episodes.write_all(line.as_bytes())?;
        self.episodes.sync_data()?;
        Ok(())
    }

    /// Adds the worker-reported package versions to run.json (first run in the folder only).
    pub fn set_packages(&self, packages: &BTreeMap<String, String>) -> Result<()> {
        let mut info = read_run_info(&self.dir)?.context("run.json vanished")?;
        if info.packages.is_empty() {
            info.packages = packages.clone();
            write_atomic(&self.dir.join(RUN_FILE), serde_json::to_string_pretty(&info)?.as_bytes())?;
        }
        Ok(())
    }
}

fn check_same_run(dir: &Path, protocol: &str, hash: &str, policy: &str, info: &RunInfo) -> Result<()> {
    if hash != info.protocol_hash {
        bail!(
            "{} holds results of protocol {protocol} ({hash}), not {} ({}); choose another --out",
            dir.display(),
            info.protocol,
            info.protocol_hash
        );
    }
    if policy != info.policy {
        bail!("{} holds results of policy {policy}, not {}; choose another --out", dir.display(), info.policy);
    }
    Ok(())
}

/// Writes via a temporary file and a rename, so readers never see half a file.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    let tmp = path.with_extension("tmp");
    fs::write(&tmp, bytes).with_context(|| format!("writing {}", tmp.display()))?;
    fs::rename(&tmp, path).with_context(|| format!("renaming {} to {}", tmp.display(), path.display()))?;
    Ok(())
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    pub(crate) fn record(task: usize, init: usize, success: bool) -> EpisodeRecord {
        EpisodeRecord {
            suite: "libero-object".into(),
            benchmark: "libero_object".into(),
            task_index: task,
            task_name: format!("task{task}"),
            instruction: "pick".into(),
            init_state_index: init,
            seed: 7,
            success,
            steps: 10,
            max_steps: 280,
            wall_s: 1.0,
            env_build_s: 0.0,
            started_at: 0.0,
            failure_kind: if success { None } else { Some(FailureKind::Policy) },
            infra_retries: 0,
            error: None,
            final_eef_pos: [0.0; 3],
            policy: "zero".into(),
            protocol: "openpi".into(),
            protocol_hash: "abc".into(),
        }
    }

    fn info(hash: &str, policy: &str) -> RunInfo {
        RunInfo {
            harness_version: "0".into(),
            git_revision: "x".into(),
            protocol: "openpi".into(),
            protocol_hash: hash.into(),
            protocol_settings: serde_json::Value::Null,
            policy: policy.into(),
            python_stack: "reference".into(),
            packages: BTreeMap::new(),
            created: "now".into(),
            command: vec![],
        }
    }

    #[test]
    fn records_append_and_resume() {
        let dir = tempfile::tempdir().unwrap();
        let mut run = RunDir::open(dir.path(), &info("abc", "zero")).unwrap();
        run.append(&record(0, 0, true)).unwrap();
        run.append(&record(0, 1, false)).unwrap();
        let again = RunDir::open(dir.path(), &info("abc", "zero")).unwrap();
        assert_eq!(again.previous.len(), 2);
        assert!(again.done_keys().contains(&("libero_object".into(), 0, 1)));
    }

    #[test]
    fn another_protocol_or_policy_is_refused_and_nothing_changes() {
        let dir = tempfile::tempdir().unwrap();
        let mut run = RunDir::open(dir.path(), &info("abc", "zero")).unwrap();
        run.append(&record(0, 0, true)).unwrap();
        let before = fs::read(dir.path().join(EPISODES_FILE)).unwrap();
        let err = RunDir::open(dir.path(), &info("def", "zero")).err().unwrap().to_string();
        assert!(err.contains("protocol openpi (abc)") && err.contains("another --out"), "{err}");
        let err = RunDir::open(dir.path(), &info("abc", "pi0")).err().unwrap().to_string();
        assert!(err.contains("policy zero"), "{err}");
        assert_eq!(fs::read(dir.path().join(EPISODES_FILE)).unwrap(), before);
    }

    #[test]
    fn corrupt_results_name_the_line() {
        let dir = tempfile::tempdir().unwrap();
        RunDir::open(dir.path(), &info("abc", "zero")).unwrap().append(&record(0, 0, true)).unwrap();
        let path = dir.path().join(EPISODES_FILE);
        let mut text = fs::read_to_string(&path).unwrap();
        text.push_str("{\"suite\": tru\n");
        fs::write(&path, &text).unwrap();
        let err = format!("{:#}", RunDir::open(dir.path(), &info("abc", "zero")).err().unwrap());
        assert!(err.contains("line 2 is corrupt"), "{err}");
        assert_eq!(fs::read_to_string(&path).unwrap(), text);
    }
}
