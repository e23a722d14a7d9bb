//! One evaluation from a validated [`RunSpec`]: policy, Python env, run folder, episodes,
//! tables.

use std::path::Path;
use std::sync::atomic::AtomicBool;
use std::sync::Arc;

use anyhow::{bail, Context, Result};
use geopredict_envs::pyenv;
use geopredict_policy::{Pi0Policy, Policy, ZeroPolicy};

use crate::spec::RunSpec;
use crate::openpi_ws::client::RemotePolicy;
use crate::dataset::{DatasetInfo, DatasetWriter};
use crate::orchestrator::{plan_episodes, Actor, EpisodePlan, Orchestrator};
use crate::recording::{Recorder, RecordingConfig};
use crate::records::{read_records, RunDir, RunInfo};
use crate::summary::{summarize, Summary};

/// Chunk length the zero policy returns (pi0's action horizon).
const ZERO_POLICY_HORIZON: usize = 50;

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

/// Refuses a `--noise-scale` that is negative or not finite (runs and `serve` alike).
pub fn check_noise_scale(scale: f32) -> Result<()> {
    if !(scale.is_finite() && scale >= 0.0) {
        bail!("--noise-scale must be a finite number >= 0 (1 is pi0's sampler, 0 deterministic); got {scale}");
    }
    Ok(())
}

/// An in-process policy: `zero`, `zero-predicting`, or a `pi0` / `geopredict` checkpoint.
pub fn load_policy(
    name: &str,
    checkpoint: Option<&Path>,
    tokenizer: Option<&Path>,
    no_normalize: bool,
    predicted_depth: bool,
    noise_scale: f32,
) -> Result<Box<dyn Policy>> {
    match name {
        "zero" => Ok(Box::new(ZeroPolicy::new(ZERO_POLICY_HORIZON))),
        "zero-predicting" => Ok(Box::new(ZeroPolicy::predicting(ZERO_POLICY_HORIZON))),
        name @ ("pi0" | "geopredict") => {
            let dir = checkpoint.with_context(|| format!("--policy {name} needs --checkpoint DIR"))?;
            let mut policy = Pi0Policy::load_with_tokenizer(dir, tokenizer).with_context(|| format!("loading the {name} checkpoint {}", dir.display()))?;
            if policy.tokenizer.is_none() {
                bail!(
                    "{} has no tokenizer.model or paligemma_tokenizer.model; pass --tokenizer FILE (PaliGemma's SentencePiece model)",
                    dir.display()
                );
            }
            match (name, policy.model.geo.is_some()) {
                ("geopredict", false) => bail!(
                    "{}/config.json has no `geopredict` section: it is a pi0 checkpoint; use --policy pi0, or make a GeoPredict one with `geopredict-eval policy init-geopredict`",
                    dir.display()
                ),
                ("pi0", true) => bail!("{} is a GeoPredict checkpoint (config.json has a `geopredict` section); use --policy geopredict", dir.display()),
                _ => {}
            }
            match (policy.norm_stats.is_some(), no_normalize) {
                (false, false) => bail!(
                    "{} ({} layout) has no norm stats: the policy's actions would come out unnormalised; add the stats it was trained with (norm_stats.json in openpi's format; lerobot's normalizer files; openpi's assets/<id>/norm_stats.json), or pass --no-normalize for test weights",
                    dir.display(),
                    policy.layout.name()
                ),
                (true, true) => bail!("{} has norm stats: drop --no-normalize", dir.display()),
                _ => {}
            }
            policy.predict_depth = predicted_depth;
            policy.noise_scale = noise_scale;
            Ok(Box::new(policy))
        }
        other => bail!("unknown policy {other}; valid: zero, zero-predicting, pi0, geopredict"),
    }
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

/// sha256 (12 hex) over files, in order, each as its name, length and bytes.
pub fn files_hash(files: &[std::path::PathBuf]) -> Result<String> {
    use sha2::{Digest, Sha256};
    use std::io::Read;
    let mut h = Sha256::new();
    let mut buf = vec![0u8; 1 << 20];
    for path in files {
        let mut f = std::fs::File::open(path).with_context(|| format!("cannot read {}", path.display()))?;
        h.update(path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default().as_bytes());
        h.update(f.metadata()?.len().to_le_bytes());
        loop {
            let n = f.read(&mut buf)?;
            if n == 0 {
                break;
            }
            h.update(&buf[..n]);
        }
    }
    Ok(h.finalize().iter().take(6).map(|b| format!("{b:02x}")).collect())
}

/// The checkpoint's identity: its config, weights, norm stats and tokenizer (`--tokenizer`
/// too), whatever path they sit at. Training state and notes are not part of it.
pub fn checkpoint_hash(checkpoint: Option<&Path>, tokenizer: Option<&Path>) -> Result<Option<String>> {
    let Some(dir) = checkpoint else { return Ok(None) };
    let ckpt = geopredict_policy::layout::open(dir)?;
    let mut files: Vec<std::path::PathBuf> = ckpt.weight_files.iter().chain(&ckpt.identity_files).cloned().collect();
    files.extend(geopredict_policy::tokenizer::TOKENIZER_FILES.iter().map(|n| dir.join(n)).filter(|p| p.exists()));
    files.sort();
    files.dedup();
    files.extend(tokenizer.map(Path::to_path_buf));
    Ok(Some(files_hash(&files)?))
}

/// What a checkpoint `geopredict-eval train` wrote was trained on, from its train.json:
/// "libero-object task 0 (120 episodes, init states 0-39)". `None` for a checkpoint
/// without one (imported, or a golden test set).
pub fn trained_on(checkpoint: &Path) -> Option<String> {
    let text = std::fs::read_to_string(checkpoint.join("train.json")).ok()?;
    let record: serde_json::Value = serde_json::from_str(&text).ok()?;
    let episodes = record.get("episodes")?.as_array()?;
    // Episode keys end in `<suite>_task<TT>_init<II>` (recorded) or `_demo<NN>` (imported).
    let mut tasks: std::collections::BTreeMap<String, std::collections::BTreeSet<usize>> = Default::default();
    for key in episodes.iter().filter_map(|e| e.as_str()) {
        let name = key.rsplit('/').next().unwrap_or(key);
        let (suite, rest) = name.rsplit_once("_task")?;
        let task: usize = rest.split('_').next()?.parse().ok()?;
        tasks.entry(suite.to_string()).or_default().insert(task);
    }
    let parts: Vec<String> = tasks
        .iter()
        .map(|(suite, t)| {
            format!("{suite} task{} {}", if t.len() > 1 { "s" } else { "" }, spans(t))
        })
        .collect();
    let init = record.get("init_states").and_then(|v| v.as_str()).unwrap_or("?");
    Some(format!("{} ({} episodes, init states {init})", parts.join("; "), episodes.len()))
}

/// Sorted indices as runs, the way `--tasks` takes them: {0, 1, 2, 5} -> "0-2, 5".
fn spans(indices: &std::collections::BTreeSet<usize>) -> String {
    let mut runs: Vec<(usize, usize)> = Vec::new();
    for &i in indices {
        match runs.last_mut() {
            Some((_, end)) if *end + 1 == i => *end = i,
            _ => runs.push((i, i)),
        }
    }
    let runs: Vec<String> = runs.iter().map(|&(a, b)| if a == b { a.to_string() } else { format!("{a}-{b}") }).collect();
    runs.join(", ")
}

pub fn run_info(spec: &RunSpec, policy_name: &str) -> Result<RunInfo> {
    Ok(RunInfo {
        harness_version: env!("CARGO_PKG_VERSION").to_string(),
        git_revision: crate::stamp::git_revision(),
        protocol: spec.protocol.name.clone(),
        protocol_hash: spec.protocol.hash(),
        protocol_settings: serde_json::to_value(&spec.protocol).expect("protocol serialises"),
        policy: policy_name.to_string(),
        python_stack: spec.stack.name().to_string(),
        packages: Default::default(),
        checkpoint_hash: checkpoint_hash(spec.checkpoint.as_deref(), spec.tokenizer.as_deref())?,
        checkpoint_layout: match &spec.checkpoint {
            Some(dir) if spec.server.is_none() => Some(geopredict_policy::layout::detect(dir)?.name().to_string()),
            _ => None,
        },
        checkpoint_dir: spec.checkpoint.as_ref().map(|p| p.display().to_string()),
        trained_on: spec.checkpoint.as_deref().and_then(trained_on),
        init_states_hash: spec.init_states.as_ref().map(|p| files_hash(&init_states_files(spec, p))).transpose()?,
        created: crate::stamp::utc_iso(crate::stamp::unix_now()),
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
        .map(|t| crate::orchestrator::init_states_file_for(path, t))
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
            crate::orchestrator::shift_instructions(&mut plan, &spec.suites, spec.instruction_shift);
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
            let (part, info) = crate::shard::select(plan, s, spec.protocol.wait_steps as usize)?;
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
            Some(l) => format!("{}+labels:{}:share={}", policy_id(spec, p.name()), crate::expert::policy_id(&l.expert), l.expert_share),
            None => policy_id(spec, p.name()),
        },
        (None, Some(e)) => crate::expert::policy_id(e),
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
    let infra = |r: &&crate::records::EpisodeRecord| r.failure_kind == Some(crate::records::FailureKind::Infra);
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

/// Rebuilds the tables of a run folder from its records.
pub fn write_summary(dir: &std::path::Path) -> Result<Summary> {
    let info = crate::records::read_run_info(dir)?
        .with_context(|| format!("{} has no run.json: not a geopredict-eval run folder", dir.display()))?;
    let records = read_records(dir)?;
    let summary = summarize(&info, &records);
    summary.write(dir)?;
    Ok(summary)
}

#[cfg(test)]
mod tests {
    #[test]
    fn trained_on_names_task_runs_as_tasks_takes_them() {
        let set = |v: &[usize]| v.iter().copied().collect();
        assert_eq!(super::spans(&set(&[0, 1, 2, 3, 4, 5, 6, 7, 8, 9])), "0-9");
        assert_eq!(super::spans(&set(&[0, 1, 2, 5, 7, 8])), "0-2, 5, 7-8");
        assert_eq!(super::spans(&set(&[4])), "4");
    }
}
