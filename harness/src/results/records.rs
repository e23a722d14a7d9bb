//! Episode records and the run's output folder: `episodes.jsonl` (one line per finished
//! episode, appended and flushed as each finishes) and `run.json` (what produced them).
//!
//! A folder belongs to one protocol and one policy: reopening it with the same settings
//! resumes (finished episodes are skipped), anything else is refused before a byte is written.

use std::collections::{BTreeMap, BTreeSet};
use std::fs::{self, File, OpenOptions};
use std::io::Write;
use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use serde::{Deserialize, Serialize};

// What run.json records about how a folder was made. The features that make these (shard,
// merge, robocasa) import them from here: a run folder's identity is a foundation type.

/// `(benchmark, task index, init state index)`: what identifies an episode across runs.
pub type EpisodeKey = (String, usize, usize);

/// What a shard's run.json records: enough for `merge` to tell a complete set of shards of
/// one plan from a partial or mixed one.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct ShardInfo {
    pub index: usize,
    pub count: usize,
    /// Episodes in the whole plan, over all shards.
    pub plan_episodes: usize,
    /// sha256 (12 hex) of the whole plan's episode keys in order.
    pub plan_sha: String,
    /// This shard's episodes, in plan order.
    pub keys: Vec<EpisodeKey>,
}

/// One input folder of a merge, as the merged run.json lists it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MergedSource {
    pub dir: String,
    /// `i/n` when the folder is a shard.
    pub shard: Option<String>,
    pub git_revision: String,
    pub created: String,
    pub episodes: usize,
    /// Planned episodes of this folder without a record (a partial merge only).
    #[serde(default)]
    pub missing: usize,
}

/// What results say about the RoboCasa that ran (`run.json`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RoboCasaStamp {
    pub version: String,
    /// `1.0`: RoboCasa365's tasks stood for the paper's v0.2 tasks (`tasks/robocasa.toml`).
    pub task_names: String,
    pub package_dir: PathBuf,
}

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
    /// A perturbed suite's axis (LIBERO-PRO's benchmark suffix: `swap`, `lan`, `with_mug`, ...).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub axis: Option<String>,
    pub benchmark: String,
    pub task_index: usize,
    pub task_name: String,
    /// What the policy was prompted with: the task's own instruction, or with
    /// `--instruction-shift` another task's (`instruction_task`).
    pub instruction: String,
    /// `--instruction-shift`: the task whose instruction `instruction` is (absent: its own).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub instruction_task: Option<usize>,
    /// With `instruction_task`: whether that task's goal held after some policy call (the
    /// policy did what the words asked in another task's scene); absent when the goal names
    /// an object this scene lacks.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub instruction_goal_reached: Option<bool>,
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
    /// A RoboCasa trial: which kitchen, objects and version it ran (absent for LIBERO).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub kitchen: Option<KitchenRecord>,
    /// Camera frames the episode's worker rendered (one per camera per rendered step, by the
    /// worker's own count; a re-simulation for its recording not included). Absent for
    /// RoboCasa, whose envs render every step.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub frames_rendered: Option<u64>,
    /// sha256 of MuJoCo's flattened state (time, qpos, qvel as little-endian f64) at the end:
    /// two runs of an episode that agree here took the same trajectory, bit for bit.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub final_state_sha256: Option<String>,
    /// The episode's recording was re-simulated from its actions and did not reproduce it
    /// (steps, outcome, final state or policy inputs): what differed. Absent when it did.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub recording_mismatch: Option<String>,
}

/// What a RoboCasa episode ran in: the version and task class, the scene the trial fixed and
/// the object instances the env drew.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct KitchenRecord {
    pub robocasa_version: String,
    /// The installed task class (v0.2's name, or the v1.0 task standing for `task_name`).
    pub env_name: String,
    pub robot: String,
    pub layout_id: Option<u32>,
    pub style_id: Option<u32>,
    pub fixture_id: Option<String>,
    /// Empty when the env never started (an infra failure).
    pub objects: Vec<geopredict_envs::messages::KitchenObject>,
    pub controller: Option<String>,
}

impl KitchenRecord {
    /// From the trial's spec and, once the env started, what it reported.
    pub fn new(spec: &geopredict_envs::messages::KitchenSpec, started: Option<&geopredict_envs::messages::KitchenEpisode>) -> KitchenRecord {
        let (layout_id, style_id) = match (&spec.scene, started) {
            (_, Some(e)) => (e.layout_id, e.style_id),
            (geopredict_envs::messages::KitchenScene::Kitchen { layout_id, style_id }, None) => (Some(*layout_id), Some(*style_id)),
            (geopredict_envs::messages::KitchenScene::PlainLift { .. }, None) => (None, None),
        };
        KitchenRecord {
            robocasa_version: spec.robocasa_version.clone(),
            env_name: spec.env_name.clone(),
            robot: spec.robot.clone(),
            layout_id,
            style_id,
            fixture_id: spec.fixture_id.clone(),
            objects: started.map(|e| e.objects.clone()).unwrap_or_default(),
            controller: started.map(|e| e.controller.clone()),
        }
    }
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
    /// sha256 (12 hex) over the checkpoint's files and the tokenizer: a path is no identity.
    #[serde(default)]
    pub checkpoint_hash: Option<String>,
    /// The published layout the checkpoint folder was recognised as (`geopredict`, `lerobot`,
    /// `lerobot-0.3`, `openpi-pytorch`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub checkpoint_layout: Option<String>,
    /// The checkpoint folder as the run was given it (or the default policy's): a name for
    /// people; `checkpoint_hash` is its identity.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub checkpoint_dir: Option<String>,
    /// What the checkpoint was trained on, from its train.json (suites, tasks, init states,
    /// episodes), so a table of tasks outside its data says so.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub trained_on: Option<String>,
    /// sha256 (12 hex) of the `--init-states` file.
    #[serde(default)]
    pub init_states_hash: Option<String>,
    pub created: String,
    pub command: Vec<String>,
    /// `--shard i/n`: which part of which plan this folder holds.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub shard: Option<ShardInfo>,
    /// A `merge` output: the folders it was made from.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub merged_from: Vec<MergedSource>,
    /// A partial merge: the plan's shards it did not have, as `i/n`.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub missing_shards: Vec<String>,
    /// `--suite robocasa`: the RoboCasa that ran and whose task names.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub robocasa: Option<RoboCasaStamp>,
    /// `--instruction-shift k`: task t was prompted with task (t + k) mod n's instruction.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub instruction_shift: Option<usize>,
}

pub const EPISODES_FILE: &str = "episodes.jsonl";
pub const RUN_FILE: &str = "run.json";

pub const TORN_FILE: &str = "episodes.jsonl.torn";
pub const LOCK_FILE: &str = ".lock";

/// A folder's `episodes.jsonl` as read: one record per episode key (the first), and where a
/// torn last line starts (what a kill -9 or a power cut mid-append leaves).
struct ReadRecords {
    records: Vec<EpisodeRecord>,
    duplicates: usize,
    torn: Option<(u64, String)>,
}

fn read_all(dir: &Path) -> Result<ReadRecords> {
    let path = dir.join(EPISODES_FILE);
    let mut out = ReadRecords { records: Vec::new(), duplicates: 0, torn: None };
    let Ok(bytes) = fs::read(&path) else { return Ok(out) };
    let text = String::from_utf8_lossy(&bytes);
    let mut seen = BTreeSet::new();
    let mut offset = 0u64;
    let lines: Vec<&str> = text.split_inclusive('\n').collect();
    let last = lines.iter().rposition(|l| !l.trim().is_empty());
    for (i, line) in lines.iter().enumerate() {
        let start = offset;
        offset += line.len() as u64;
        if line.trim().is_empty() {
            continue;
        }
        match serde_json::from_str::<EpisodeRecord>(line) {
            Ok(rec) if seen.insert(rec.key()) => out.records.push(rec),
            Ok(_) => out.duplicates += 1,
            Err(_) if Some(i) == last => out.torn = Some((start, line.to_string())),
            Err(_) => bail!("{} line {} is corrupt; move the file away or choose another --out", path.display(), i + 1),
        }
    }
    Ok(out)
}

/// Every episode's record in a folder's `episodes.jsonl` (empty if there is none): the first
/// per episode key, a torn last line skipped with a warning (the next run sets it aside).
pub fn read_records(dir: &Path) -> Result<Vec<EpisodeRecord>> {
    let read = read_all(dir)?;
    warn_read(dir, &read);
    Ok(read.records)
}

fn warn_read(dir: &Path, read: &ReadRecords) {
    if read.duplicates > 0 {
        eprintln!("warning: {} holds {} duplicate records of episodes; the first of each is used", dir.join(EPISODES_FILE).display(), read.duplicates);
    }
    if read.torn.is_some() {
        eprintln!("warning: {} ends in a torn line (a run killed mid-write); its episode is not counted", dir.join(EPISODES_FILE).display());
    }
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

/// An output folder opened for appending, locked against a second writer while it lives.
pub struct RunDir {
    pub dir: PathBuf,
    pub previous: Vec<EpisodeRecord>,
    /// run.json as the folder had it (None: this run created the folder).
    pub existing: Option<RunInfo>,
    episodes: File,
    _lock: File,
}

impl RunDir {
    /// Opens or creates `dir` for `info`. Refuses, before writing anything, a folder holding
    /// results of another protocol, policy, checkpoint content, init-states file or Python
    /// stack, corrupt results, or one another run is writing.
    pub fn open(dir: &Path, info: &RunInfo) -> Result<Self> {
        let read = read_all(dir)?;
        let existing = read_run_info(dir)?;
        if let Some(old) = &existing {
            check_same_run(dir, &old.protocol, &old.protocol_hash, &old.policy, info)?;
            check_same_inputs(dir, old, info)?;
        }
        for r in &read.records {
            check_same_run(dir, &r.protocol, &r.protocol_hash, &r.policy, info)?;
        }
        if existing.is_none() && (!read.records.is_empty() || read.torn.is_some()) {
            bail!(
                "{} has an {EPISODES_FILE} but no {RUN_FILE}: not a whole geopredict-eval run folder (corrupt, or made by something else); choose another --out",
                dir.display()
            );
        }
        fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
        let lock = lock_folder(dir)?;
        if existing.is_none() {
            write_atomic(&dir.join(RUN_FILE), serde_json::to_string_pretty(info)?.as_bytes())?;
        }
        if read.duplicates > 0 {
            warn_read(dir, &ReadRecords { records: Vec::new(), duplicates: read.duplicates, torn: None });
        }
        if let Some((at, line)) = &read.torn {
            set_aside_torn(dir, *at, line)?;
        }
        let episodes = OpenOptions::new().create(true).append(true).open(dir.join(EPISODES_FILE))?;
        Ok(Self { dir: dir.to_path_buf(), previous: read.records, existing, episodes, _lock: lock })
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

/// Takes `dir/.lock` (an advisory lock the OS drops when the process dies, however it dies).
fn lock_folder(dir: &Path) -> Result<File> {
    let path = dir.join(LOCK_FILE);
    let mut file = OpenOptions::new().read(true).write(true).create(true).truncate(false).open(&path)
        .with_context(|| format!("cannot open {}", path.display()))?;
    // A moment's grace: a child spawned by another thread between fork and exec holds a copy
    // of the descriptor (and so the lock) for that long.
    let mut attempt = file.try_lock();
    for _ in 0..20 {
        if !matches!(attempt, Err(fs::TryLockError::WouldBlock)) {
            break;
        }
        std::thread::sleep(std::time::Duration::from_millis(50));
        attempt = file.try_lock();
    }
    match attempt {
        Ok(()) => {}
        Err(fs::TryLockError::WouldBlock) => {
            let holder = fs::read_to_string(&path).unwrap_or_default();
            bail!(
                "another geopredict-eval run (pid {}) is writing to {}; wait for it to finish or choose another --out",
                holder.trim(),
                dir.display()
            );
        }
        Err(fs::TryLockError::Error(e)) => return Err(e).with_context(|| format!("cannot lock {}", path.display())),
    }
    file.set_len(0)?;
    file.write_all(std::process::id().to_string().as_bytes())?;
    Ok(file)
}

/// Refuses a folder a live run is writing (its `.lock` is held), for readers that need a
/// finished folder (`merge`); reads the lock without taking over the folder.
pub fn check_not_being_written(dir: &Path) -> Result<()> {
    let path = dir.join(LOCK_FILE);
    let Ok(file) = File::open(&path) else { return Ok(()) };
    match file.try_lock_shared() {
        Err(fs::TryLockError::WouldBlock) => {
            let holder = fs::read_to_string(&path).unwrap_or_default();
            bail!("a geopredict-eval run (pid {}) is still writing to {}; wait for it to finish", holder.trim(), dir.display())
        }
        _ => Ok(()),
    }
}

/// Moves a torn last line of episodes.jsonl to episodes.jsonl.torn and cuts it off: the
/// episode it began to record runs again.
fn set_aside_torn(dir: &Path, at: u64, line: &str) -> Result<()> {
    let torn = dir.join(TORN_FILE);
    let mut aside = OpenOptions::new().create(true).append(true).open(&torn)?;
    aside.write_all(line.as_bytes())?;
    if !line.ends_with('\n') {
        aside.write_all(b"\n")?;
    }
    aside.sync_data()?;
    let episodes = OpenOptions::new().write(true).open(dir.join(EPISODES_FILE))?;
    episodes.set_len(at)?;
    episodes.sync_data()?;
    eprintln!(
        "warning: {} ended in a torn line (a run killed mid-write); moved to {}, and its episode runs again",
        dir.join(EPISODES_FILE).display(),
        torn.display()
    );
    Ok(())
}

/// What else must match for two runs' episodes to share a table.
fn check_same_inputs(dir: &Path, old: &RunInfo, new: &RunInfo) -> Result<()> {
    let differs = |what: &str, a: &Option<String>, b: &Option<String>| -> Result<()> {
        if a != b {
            let show = |v: &Option<String>| v.clone().unwrap_or_else(|| "none".into());
            bail!("{} holds results made with {what} {}, this run has {}; choose another --out", dir.display(), show(a), show(b));
        }
        Ok(())
    };
    if old.python_stack != new.python_stack {
        bail!("{} holds results of the {} Python stack, not {}; choose another --out", dir.display(), old.python_stack, new.python_stack);
    }
    differs("checkpoint content (sha256)", &old.checkpoint_hash, &new.checkpoint_hash)?;
    differs("init-states file (sha256)", &old.init_states_hash, &new.init_states_hash)?;
    let prompts = |s: Option<usize>| Some(s.map_or("each task's own".to_string(), |k| format!("--instruction-shift {k}")));
    differs("instructions", &prompts(old.instruction_shift), &prompts(new.instruction_shift))?;
    if old.shard != new.shard {
        let show = |s: &Option<ShardInfo>| match s {
            Some(s) => format!("shard {}/{} of plan {}", s.index, s.count, s.plan_sha),
            None => "a whole plan (no --shard)".into(),
        };
        bail!("{} holds {}, this run is {}; choose another --out", dir.display(), show(&old.shard), show(&new.shard));
    }
    Ok(())
}

/// Refuses a worker whose package versions differ from those the folder's episodes ran with.
pub fn check_same_packages(dir: &Path, old: &BTreeMap<String, String>, new: &BTreeMap<String, String>) -> Result<()> {
    if old.is_empty() || old == new {
        return Ok(());
    }
    let diff: Vec<String> = old
        .keys()
        .chain(new.keys())
        .collect::<BTreeSet<_>>()
        .into_iter()
        .filter(|k| old.get(*k) != new.get(*k))
        .map(|k| format!("{k} {} vs {}", old.get(k).map_or("none", String::as_str), new.get(k).map_or("none", String::as_str)))
        .collect();
    bail!("{} holds results of other package versions ({}); choose another --out", dir.display(), diff.join(", "))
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
            axis: None,
            benchmark: "libero_object".into(),
            task_index: task,
            task_name: format!("task{task}"),
            instruction: "pick".into(),
            instruction_task: None,
            instruction_goal_reached: None,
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
            kitchen: None,
            frames_rendered: None,
            final_state_sha256: None,
            recording_mismatch: None,
        }
    }

    pub(crate) fn info(hash: &str, policy: &str) -> RunInfo {
        RunInfo {
            harness_version: "0".into(),
            git_revision: "x".into(),
            protocol: "openpi".into(),
            protocol_hash: hash.into(),
            protocol_settings: serde_json::Value::Null,
            policy: policy.into(),
            python_stack: "reference".into(),
            packages: BTreeMap::new(),
            checkpoint_hash: None,
            checkpoint_layout: None,
            checkpoint_dir: None,
            trained_on: None,
            init_states_hash: None,
            created: "now".into(),
            command: vec![],
            shard: None,
            merged_from: vec![],
            missing_shards: vec![],
            robocasa: None,
            instruction_shift: None,
        }
    }

    #[test]
    fn records_append_and_resume() {
        let dir = tempfile::tempdir().unwrap();
        let mut run = RunDir::open(dir.path(), &info("abc", "zero")).unwrap();
        run.append(&record(0, 0, true)).unwrap();
        run.append(&record(0, 1, false)).unwrap();
        drop(run); // the run ends, and with it its lock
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
    fn corruption_before_the_last_line_is_refused_and_names_the_line() {
        let dir = tempfile::tempdir().unwrap();
        let mut run = RunDir::open(dir.path(), &info("abc", "zero")).unwrap();
        run.append(&record(0, 0, true)).unwrap();
        drop(run);
        let path = dir.path().join(EPISODES_FILE);
        let mut text = fs::read_to_string(&path).unwrap();
        text.push_str("{\"suite\": tru\n");
        text.push_str(&serde_json::to_string(&record(0, 2, true)).unwrap());
        text.push('\n');
        fs::write(&path, &text).unwrap();
        let err = format!("{:#}", RunDir::open(dir.path(), &info("abc", "zero")).err().unwrap());
        assert!(err.contains("line 2 is corrupt"), "{err}");
        assert_eq!(fs::read_to_string(&path).unwrap(), text);
        assert!(!dir.path().join(TORN_FILE).exists());
    }

    #[test]
    fn a_torn_last_line_is_set_aside_and_its_episode_runs_again() {
        let dir = tempfile::tempdir().unwrap();
        let mut run = RunDir::open(dir.path(), &info("abc", "zero")).unwrap();
        run.append(&record(0, 0, true)).unwrap();
        drop(run);
        let path = dir.path().join(EPISODES_FILE);
        let whole = fs::read_to_string(&path).unwrap();
        let half = &serde_json::to_string(&record(0, 1, true)).unwrap()[..40];
        fs::write(&path, format!("{whole}{half}")).unwrap();
        // Readers skip it; opening the folder moves it aside and cuts it off.
        assert_eq!(read_records(dir.path()).unwrap().len(), 1);
        let mut run = RunDir::open(dir.path(), &info("abc", "zero")).unwrap();
        assert_eq!(run.previous.len(), 1);
        assert!(!run.done_keys().contains(&("libero_object".into(), 0, 1)));
        assert_eq!(fs::read_to_string(&path).unwrap(), whole);
        assert_eq!(fs::read_to_string(dir.path().join(TORN_FILE)).unwrap(), format!("{half}\n"));
        run.append(&record(0, 1, false)).unwrap();
        assert_eq!(read_records(dir.path()).unwrap().len(), 2);
    }

    #[test]
    fn a_second_writer_is_refused_while_the_first_holds_the_folder() {
        let dir = tempfile::tempdir().unwrap();
        let first = RunDir::open(dir.path(), &info("abc", "zero")).unwrap();
        let err = RunDir::open(dir.path(), &info("abc", "zero")).err().unwrap().to_string();
        assert!(err.contains("another geopredict-eval run") && err.contains(&std::process::id().to_string()), "{err}");
        drop(first);
        RunDir::open(dir.path(), &info("abc", "zero")).unwrap();
    }

    #[test]
    fn duplicate_records_count_once() {
        let dir = tempfile::tempdir().unwrap();
        let mut run = RunDir::open(dir.path(), &info("abc", "zero")).unwrap();
        run.append(&record(0, 0, true)).unwrap();
        run.append(&record(0, 0, false)).unwrap();
        let recs = read_records(dir.path()).unwrap();
        assert_eq!(recs.len(), 1);
        assert!(recs[0].success, "the first record of the episode is kept");
    }

    #[test]
    fn another_checkpoint_content_init_states_stack_or_packages_are_refused() {
        let dir = tempfile::tempdir().unwrap();
        let mut a = info("abc", "zero");
        a.checkpoint_hash = Some("111111111111".into());
        a.init_states_hash = Some("222222222222".into());
        RunDir::open(dir.path(), &a).unwrap().append(&record(0, 0, true)).unwrap();
        let before = fs::read(dir.path().join(EPISODES_FILE)).unwrap();
        let mut b = a.clone();
        b.checkpoint_hash = Some("333333333333".into());
        let err = RunDir::open(dir.path(), &b).err().unwrap().to_string();
        assert!(err.contains("checkpoint content") && err.contains("111111111111") && err.contains("333333333333"), "{err}");
        let mut b = a.clone();
        b.init_states_hash = None;
        assert!(RunDir::open(dir.path(), &b).err().unwrap().to_string().contains("init-states file"));
        let mut b = a.clone();
        b.python_stack = "current".into();
        assert!(RunDir::open(dir.path(), &b).err().unwrap().to_string().contains("Python stack"));
        assert_eq!(fs::read(dir.path().join(EPISODES_FILE)).unwrap(), before);
        let old = BTreeMap::from([("mujoco".to_string(), "2.3.7".to_string())]);
        let new = BTreeMap::from([("mujoco".to_string(), "3.3.0".to_string())]);
        let err = check_same_packages(dir.path(), &old, &new).unwrap_err().to_string();
        assert!(err.contains("mujoco 2.3.7 vs 3.3.0"), "{err}");
        check_same_packages(dir.path(), &old, &old).unwrap();
        check_same_packages(dir.path(), &BTreeMap::new(), &new).unwrap();
    }
}
