//! Running evaluations: flags lowered to a validated [`RunSpec`] ([`spec`]), the episode loop
//! over the worker pool ([`orchestrator`]), the scripted expert's coverage ([`expert`]),
//! `--shard i/n` ([`shard`]), and here one evaluation end to end: policy, Python env, run
//! folder, episodes, tables.
//!
//! Imports the foundations (`protocol`, `results`), `workers`, `recording`, `dataset`,
//! `policies`, `robocasa` and `openpi_ws`'s client; nothing above it.

pub mod expert;
pub mod orchestrator;
pub mod shard;
pub mod spec;

use std::path::Path;
use std::sync::atomic::AtomicBool;
use std::sync::Arc;

use anyhow::{bail, Context, Result};
use geopredict_envs::pyenv;
use geopredict_policy::Policy;

use crate::run::spec::RunSpec;
use crate::openpi_ws::client::RemotePolicy;
use crate::dataset::{DatasetInfo, DatasetWriter};
use crate::protocol::plan::{plan_episodes, EpisodePlan};
use crate::run::orchestrator::{Actor, Orchestrator};
use crate::recording::{Recorder, RecordingConfig};
use crate::policies::{checkpoint_hash, load_policy, trained_on};
use crate::results::records::{RunDir, RunInfo};
use crate::results::stamp::files_hash;
use crate::results::summary::{write_summary, Summary};

pub struct Evaluation {
    pub summary: Summary,
    pub interrupted: bool,
    pub new_episodes: usize,
    /// When every episode this run finished failed as infra (a run too short for the stop
    /// threshold): the last one's error.
    pub all_infra: Option<String>,
    /// `record`: the dataset as it stands after this run.
    pub dataset: Option<DatasetInfo>,
    /// Wall seconds this run spent in policy calls.
    pub policy_seconds: f64,
}

/// The run's policy, and for a remote one the checkpoint hash its server announces
/// ([`RemotePolicy::metadata_hash`]), which stands in for the checkpoint content hash.
pub fn make_policy(spec: &RunSpec) -> Result<(Box<dyn Policy>, Option<String>)> {
    if let Some(server) = &spec.server {
        let remote = RemotePolicy::connect(server.clone())?;
        let hash = remote.metadata_hash();
        return Ok((Box::new(remote), Some(hash)));
    }
    let policy = load_policy(&spec.policy, spec.checkpoint.as_deref(), spec.tokenizer.as_deref(), spec.no_normalize, spec.predicted_depth, spec.noise_scale)?;
    if let Some(keys) = policy.image_keys() {
        let fed: Vec<&String> = spec.protocol.policy_cameras.values().collect();
        if !fed.iter().any(|k| keys.contains(k)) {
            bail!(
                "the checkpoint reads cameras {} but protocol {} feeds {}: every image would be masked; use a protocol whose policy_cameras name the checkpoint's cameras",
                keys.join(", "),
                spec.protocol.name,
                fed.iter().map(|k| k.as_str()).collect::<Vec<_>>().join(", ")
            );
        }
    }
    Ok((policy, None))
}

/// What records and run folders call the policy: its name, plus the checkpoint folder, so
/// that a folder is never resumed with other weights, plus a sampler noise scale other than
/// pi0's (`@noise_scale=S`), so that runs of the two samplers never mix.
pub fn policy_id(spec: &RunSpec, name: &str) -> String {
    let id = match &spec.checkpoint {
        Some(dir) => format!("{name}:{}", std::fs::canonicalize(dir).unwrap_or_else(|_| dir.clone()).display()),
        None => name.to_string(),
    };
    if spec.noise_scale == 1.0 {
        id
    } else {
        format!("{id}@noise_scale={}", spec.noise_scale)
    }
}

pub fn run_info(spec: &RunSpec, policy_name: &str) -> Result<RunInfo> {
    Ok(RunInfo {
        harness_version: env!("CARGO_PKG_VERSION").to_string(),
        git_revision: crate::results::stamp::git_revision(),
        protocol: spec.protocol.name.clone(),
        protocol_hash: spec.protocol.hash(),
        protocol_settings: serde_json::to_value(&spec.protocol).expect("protocol serialises"),
        policy: policy_name.to_string(),
        python_stack: spec.stack.name().to_string(),
        packages: Default::default(),
        checkpoint_hash: checkpoint_hash(spec.checkpoint.as_deref(), spec.tokenizer.as_deref())?,
        checkpoint_layout: match &spec.checkpoint {
            Some(dir) if spec.server.is_none() => Some(geopredict_policy::io::layout::detect(dir)?.name().to_string()),
            _ => None,
        },
        checkpoint_dir: spec.checkpoint.as_ref().map(|p| p.display().to_string()),
        trained_on: spec.checkpoint.as_deref().and_then(trained_on),
        init_states_hash: spec.init_states.as_ref().map(|p| files_hash(&init_states_files(spec, p))).transpose()?,
        created: crate::results::stamp::utc_iso(crate::results::stamp::unix_now()),
        command: std::env::args().collect(),
        shard: None,
        merged_from: Vec::new(),
        missing_shards: Vec::new(),
        robocasa: spec.robocasa.as_ref().map(|r| r.stamp()),
        instruction_shift: (spec.instruction_shift != 0).then_some(spec.instruction_shift),
    })
}

/// Every file an `--init-states` path stands for in this run (one per task with `{task}`).
fn init_states_files(spec: &RunSpec, path: &Path) -> Vec<std::path::PathBuf> {
    let mut files: Vec<std::path::PathBuf> = spec
        .suites
        .iter()
        .flat_map(|s| spec.tasks.clone().unwrap_or_else(|| (0..s.tasks).collect()))
        .map(|t| crate::protocol::plan::init_states_file_for(path, t))
        .collect();
    files.sort();
    files.dedup();
    files
}

/// The run's episodes, before sharding: LIBERO's suites × tasks × init states, or RoboCasa's
/// tasks × trials.
pub fn plan(spec: &RunSpec) -> Result<Vec<EpisodePlan>> {
    let trials = spec.first_trial..spec.first_trial + spec.trials;
    match &spec.robocasa {
        Some(r) => r.plan(&spec.protocol, trials),
        None => {
            let mut plan = plan_episodes(&spec.protocol, &spec.suites, spec.tasks.as_deref(), trials, spec.init_states.as_ref())?;
            crate::protocol::plan::shift_instructions(&mut plan, &spec.suites, spec.instruction_shift);
            Ok(plan)
        }
    }
}

pub fn evaluate(spec: &RunSpec, interrupted: Arc<AtomicBool>, show_progress: bool) -> Result<Evaluation> {
    evaluate_plan(spec, plan(spec)?, interrupted, show_progress)
}

/// [`evaluate`] of a given plan (what [`plan`] makes of `spec`, or a part of it).
pub fn evaluate_plan(spec: &RunSpec, plan: Vec<EpisodePlan>, interrupted: Arc<AtomicBool>, show_progress: bool) -> Result<Evaluation> {
    evaluate_plan_with(spec, plan, None, interrupted, show_progress)
}

/// [`evaluate_plan`] with a policy the caller made (for a program that embeds the harness:
/// its own [`Policy`], or one of [`make_policy`]'s wrapped), with the checkpoint hash a
/// served policy announced; `None` makes the spec's own.
pub fn evaluate_plan_with(
    spec: &RunSpec,
    mut plan: Vec<EpisodePlan>,
    policy: Option<(Box<dyn Policy>, Option<String>)>,
    interrupted: Arc<AtomicBool>,
    show_progress: bool,
) -> Result<Evaluation> {
    let shard = match spec.shard {
        Some(s) => {
            let (part, info) = crate::run::shard::select(plan, s, spec.protocol.wait_steps as usize)?;
            plan = part;
            Some(info)
        }
        None => None,
    };
    let (mut policy, served_hash) = match (spec.expert, policy) {
        (Some(_), _) => (None, None),
        (None, Some((p, hash))) => (Some(p), hash),
        (None, None) => {
            let (p, hash) = make_policy(spec)?;
            (Some(p), hash)
        }
    };
    let id = match (&policy, &spec.expert) {
        (Some(p), _) => match &spec.labeller {
            // Another labeller (or share) makes another dataset: a folder never mixes them.
            Some(l) => format!("{}+labels:{}:share={}", policy_id(spec, p.name()), crate::run::expert::policy_id(&l.expert), l.expert_share),
            None => policy_id(spec, p.name()),
        },
        (None, Some(e)) => crate::run::expert::policy_id(e),
        (None, None) => unreachable!("no policy and no expert"),
    };
    let mut info = run_info(spec, &id)?;
    info.shard = shard;
    if served_hash.is_some() {
        info.checkpoint_hash = served_hash;
    }
    if spec.record {
        crate::dataset::refuse_non_dataset(&spec.out)?;
    }
    // Refuse a folder of another protocol before installing or spawning anything.
    let mut run_dir = RunDir::open(&spec.out, &info)?;
    let mut dataset = if spec.record {
        let d = DatasetWriter::open(&run_dir.dir, spec.protocol.state)?;
        d.write_index(spec.protocol.render_size, &spec.protocol.cameras, &info.policy, &info.protocol_hash)?;
        Some(d)
    } else {
        None
    };
    let python = match &spec.robocasa {
        Some(r) => r.install.python_env()?,
        None => pyenv::ensure(spec.stack).context("preparing the Python environment")?,
    };
    let recording = RecordingConfig {
        rerun: spec.rerun,
        video: spec.video,
        python: python.python(),
        connect: spec.rerun_connect.clone(),
        rerun_max: spec.rerun_max,
        video_max: spec.video_max,
        cameras: spec.protocol.cameras.clone(),
        policy_inputs: spec.protocol.cameras.iter().filter_map(|c| spec.protocol.policy_cameras.get(c).cloned()).collect(),
        // zero-predicting always sends its stand-in depth.
        predicted_depth: spec.predicted_depth || spec.policy == "zero-predicting",
    };
    let recorder = if recording.any() { Some(Recorder::spawn(recording, &run_dir.dir)?) } else { None };
    let actor = match (policy.as_mut(), spec.expert) {
        (Some(p), _) => match spec.labeller {
            Some(l) => Actor::Labelled(p.as_mut(), l),
            None => Actor::Policy(p.as_mut()),
        },
        (None, Some(e)) => Actor::Expert(e),
        (None, None) => unreachable!("no policy and no expert"),
    };
    let mut orch = Orchestrator {
        protocol: &spec.protocol,
        protocol_hash: info.protocol_hash.clone(),
        actor,
        policy_id: info.policy.clone(),
        python: &python,
        workers: spec.workers,
        interrupted,
        show_progress,
        recorder: recorder.as_ref(),
        dataset: dataset.as_mut(),
        next_rec_id: Default::default(),
        faults: spec.faults,
        render_every_step: spec.render_every_step,
    };
    let outcome = orch.run(plan, &mut run_dir);
    if let Some(r) = recorder {
        r.close().context("writing the Rerun recordings")?;
    }
    let outcome = outcome?;
    if !outcome.packages.is_empty() {
        run_dir.set_packages(&outcome.packages)?;
    }
    let summary = write_summary(&run_dir.dir)?;
    let dataset = match &dataset {
        Some(d) => Some(d.write_index(spec.protocol.render_size, &spec.protocol.cameras, &info.policy, &info.protocol_hash)?),
        None => None,
    };
    let infra = |r: &&crate::results::records::EpisodeRecord| r.failure_kind == Some(crate::results::records::FailureKind::Infra);
    let all_infra = match outcome.new_records.last() {
        Some(last) if outcome.new_records.iter().all(|r| infra(&r)) => Some(last.error.clone().unwrap_or_default()),
        _ => None,
    };
    Ok(Evaluation {
        summary,
        interrupted: outcome.interrupted,
        new_episodes: outcome.new_records.len(),
        all_infra,
        dataset,
        policy_seconds: outcome.policy_seconds,
    })
}
