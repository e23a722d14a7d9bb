//! `geopredict-eval preflight --suite S`: does this machine's stack reproduce the pinned
//! one? Every init state is reset under the protocol (wait steps included) and its settled
//! first observation hashed: the simulator state (rounded to 10 µm / 10 µrad, so float noise
//! below that cannot flip it) and the cameras' pixels. The hashes are compared with a golden
//! file committed for the pinned stack (`tasks/preflight/<stack>/<protocol>/<benchmark>.json`),
//! naming every task and init state that drifted (mujoco >= 3.4 moves libero_spatial task 5's
//! objects; another Mesa can change pixels). The nightly recipe runs it before the suites.

use std::collections::{BTreeMap, VecDeque};
use std::path::{Path, PathBuf};
use std::time::Duration;

use anyhow::{bail, Context, Result};
use geopredict_envs::messages::{FromWorker, Observation, ToWorker, WORKER_PROTOCOL_VERSION};
use geopredict_envs::pyenv::{self, Stack};
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use crate::protocol::plan::{plan_episodes, reset_request, EpisodePlan};
use crate::protocol::{resolve_suites, Protocol};
use crate::results::records::write_atomic;
use crate::workers::{Event, WorkerPool};

/// Sim state values are rounded to this before hashing (metres, radians, their rates).
pub const STATE_QUANTUM: f64 = 1e-5;

#[derive(Debug, clap::Args)]
pub struct PreflightArgs {
    /// Suite: libero-spatial, libero-object, libero-goal, libero-long, or libero (all four).
    #[arg(long)]
    pub suite: String,
    /// Task indices (as for an evaluation).
    #[arg(long, default_value = "all")]
    pub tasks: String,
    /// Init states per task from --first-trial (default: all of them).
    #[arg(long)]
    pub trials: Option<usize>,
    #[arg(long, default_value_t = 0)]
    pub first_trial: usize,
    #[arg(long, default_value = "openpi")]
    pub protocol: String,
    #[arg(long, default_value = "reference")]
    pub stack: Stack,
    /// Init states from a .npy file instead of the benchmark's own.
    #[arg(long)]
    pub init_states: Option<PathBuf>,
    #[arg(long, default_value_t = 2)]
    pub workers: usize,
    /// Folder of the golden files (default: tasks/preflight/<stack>/<protocol>).
    #[arg(long)]
    pub golden: Option<PathBuf>,
    /// Write (or update) the golden files from this machine instead of comparing.
    #[arg(long)]
    pub write_golden: bool,
}

/// One init state's settled first observation, hashed.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Fingerprint {
    pub state: String,
    pub pixels: String,
}

/// `tasks/preflight/<stack>/<protocol>/<benchmark>.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct GoldenFile {
    pub benchmark: String,
    pub protocol: String,
    pub protocol_hash: String,
    pub stack: String,
    pub packages: BTreeMap<String, String>,
    pub state_quantum: f64,
    /// `"task/init"` -> fingerprint.
    pub init_states: BTreeMap<String, Fingerprint>,
}

pub fn fingerprint(obs: &Observation) -> Fingerprint {
    let short = |h: Sha256| h.finalize().iter().take(8).map(|b| format!("{b:02x}")).collect::<String>();
    let mut s = Sha256::new();
    for v in &obs.sim_state {
        s.update(((v / STATE_QUANTUM).round() as i64).to_le_bytes());
    }
    let mut p = Sha256::new();
    for c in &obs.cameras {
        p.update(c.name.as_bytes());
        p.update(&c.rgb);
    }
    Fingerprint { state: short(s), pixels: short(p) }
}

fn entry_key(task: usize, init: usize) -> String {
    format!("{task}/{init}")
}

/// Resets every planned init state on a pool of workers; fingerprints by (benchmark, key),
/// and the workers' package versions.
fn settle_all(plan: Vec<EpisodePlan>, protocol: &Protocol, stack: Stack, workers: usize, log_dir: &Path) -> Result<(BTreeMap<(String, String), Fingerprint>, BTreeMap<String, String>)> {
    let python = pyenv::ensure(stack).context("preparing the Python environment")?;
    let workers = workers.clamp(1, plan.len().max(1));
    let mut pool = WorkerPool::spawn(workers, &python, log_dir)?;
    let result = (|| {
        // Whole tasks per worker queue, so each worker builds each of its envs once.
        let mut queues: Vec<VecDeque<EpisodePlan>> = vec![VecDeque::new(); workers];
        let mut task_order: Vec<(String, usize)> = Vec::new();
        for e in &plan {
            let t = (e.env.benchmark.clone(), e.env.task_index);
            if !task_order.contains(&t) {
                task_order.push(t);
            }
        }
        for e in plan {
            let t = task_order.iter().position(|t| *t == (e.env.benchmark.clone(), e.env.task_index)).unwrap();
            queues[t % workers].push_back(e);
        }
        let total: usize = queues.iter().map(VecDeque::len).sum();
        let mut current: Vec<Option<EpisodePlan>> = vec![None; workers];
        let mut packages = BTreeMap::new();
        let mut out = BTreeMap::new();
        let bar = indicatif::ProgressBar::new(total as u64);
        bar.set_style(indicatif::ProgressStyle::with_template("preflight {bar:30} {pos}/{len} init states, {elapsed}").unwrap());
        let mut started = 0;
        while out.len() < total {
            let Some(event) = pool.recv_timeout(Duration::from_secs(900)) else {
                bail!("preflight: no answer from the env workers in 900 s (logs in {})", log_dir.display());
            };
            let (worker, msg) = match event {
                Event::Message { worker, msg, .. } => (worker, msg),
                Event::Lost { worker, reason, .. } => bail!("preflight: env worker {worker} died ({reason}; log in {})", pool.log_path(worker).display()),
            };
            match msg {
                FromWorker::Hello(h) => {
                    if h.protocol_version != WORKER_PROTOCOL_VERSION {
                        bail!("env worker speaks protocol v{}, this binary v{WORKER_PROTOCOL_VERSION}: rebuild", h.protocol_version);
                    }
                    packages = h.packages;
                    started += 1;
                }
                FromWorker::EpisodeStarted(s) => {
                    let e = current[worker].take().context("a reset answer nobody asked for")?;
                    out.insert((e.env.benchmark.clone(), entry_key(e.env.task_index, e.init_state_index)), fingerprint(&s.obs));
                    bar.inc(1);
                }
                FromWorker::Failed { message } => {
                    let e = current[worker].as_ref();
                    bail!("preflight: resetting {} failed in the simulator: {message}", e.map_or("an env".into(), |e| format!("{} task {} init {}", e.env.benchmark, e.env.task_index, e.init_state_index)));
                }
                other => bail!("preflight: unexpected worker message {other:?}"),
            }
            if started == workers {
                for w in 0..workers {
                    if current[w].is_none() {
                        if let Some(e) = queues[w].pop_front() {
                            pool.send(w, &ToWorker::Reset(reset_request(protocol, &e, None, geopredict_envs::messages::Rendering::RGB)));
                            current[w] = Some(e);
                        }
                    }
                }
            }
        }
        bar.finish_and_clear();
        Ok((out, packages))
    })();
    pool.shutdown();
    result
}

pub struct Outcome {
    pub checked: usize,
    /// (benchmark, task, init, what differs)
    pub drifted: Vec<(String, usize, usize, &'static str)>,
    pub golden_dir: PathBuf,
}

pub fn run(args: &PreflightArgs) -> Result<Outcome> {
    let protocol = Protocol::load(&args.protocol)?;
    let suites = resolve_suites(&args.suite)?;
    let num_tasks = suites.iter().map(|s| s.tasks).min().unwrap_or(0);
    let tasks = crate::protocol::selection::parse_tasks(&args.tasks, num_tasks)?;
    let available = match &args.init_states {
        Some(p) => crate::protocol::selection::npy_rows(p)?,
        None => suites.iter().map(|s| s.init_states).min().unwrap_or(0),
    };
    if args.first_trial >= available {
        bail!("--first-trial {} is out of range: init states are 0..{}", args.first_trial, available.saturating_sub(1));
    }
    let trials = args.trials.unwrap_or(available - args.first_trial);
    if trials == 0 || args.first_trial + trials > available {
        bail!("--trials {trials} from init state {} exceeds the {available} init states available", args.first_trial);
    }
    let golden_dir = args.golden.clone().unwrap_or_else(|| pyenv::project_root().join("tasks/preflight").join(args.stack.name()).join(&protocol.name));
    let path_of = |benchmark: &str| golden_dir.join(format!("{benchmark}.json"));
    // Read every golden file first: a missing or foreign one fails before any worker starts.
    let mut goldens: BTreeMap<String, GoldenFile> = BTreeMap::new();
    for s in &suites {
        let path = path_of(&s.benchmark);
        if !path.exists() {
            if args.write_golden {
                continue;
            }
            bail!("no golden file {} for {} on the {} stack; make it on a trusted machine with `geopredict-eval preflight --suite {} --write-golden`", path.display(), s.benchmark, args.stack.name(), s.name);
        }
        let text = std::fs::read_to_string(&path).with_context(|| format!("cannot read {}", path.display()))?;
        let g: GoldenFile = serde_json::from_str(&text).with_context(|| format!("{} is corrupt; restore it from git or rewrite it with --write-golden", path.display()))?;
        if g.protocol_hash != protocol.hash() && !args.write_golden {
            bail!("{} was made for protocol {} ({}), not {} ({}); rewrite it with --write-golden", path.display(), g.protocol, g.protocol_hash, protocol.name, protocol.hash());
        }
        goldens.insert(s.benchmark.clone(), g);
    }
    let plan = plan_episodes(&protocol, &suites, tasks.as_deref(), args.first_trial..args.first_trial + trials, args.init_states.as_ref())?;
    let checked = plan.len();
    let logs = std::env::temp_dir().join(format!("geopredict-preflight-{}", std::process::id()));
    let (prints, packages) = settle_all(plan, &protocol, args.stack, args.workers, &logs)?;
    let _ = std::fs::remove_dir_all(&logs);

    if args.write_golden {
        if args.init_states.is_some() {
            bail!("--write-golden records the benchmark's own init states: drop --init-states");
        }
        std::fs::create_dir_all(&golden_dir).with_context(|| format!("cannot create {}", golden_dir.display()))?;
        for s in &suites {
            let fresh = GoldenFile {
                benchmark: s.benchmark.clone(),
                protocol: protocol.name.clone(),
                protocol_hash: protocol.hash(),
                stack: args.stack.name().to_string(),
                packages: packages.clone(),
                state_quantum: STATE_QUANTUM,
                init_states: BTreeMap::new(),
            };
            // Entries of another protocol or package set are dropped, not mixed in.
            let mut g = match goldens.remove(&s.benchmark) {
                Some(g) if g.protocol_hash == fresh.protocol_hash && g.packages == fresh.packages => g,
                _ => fresh,
            };
            for ((b, k), f) in &prints {
                if *b == s.benchmark {
                    g.init_states.insert(k.clone(), f.clone());
                }
            }
            write_atomic(&path_of(&s.benchmark), (serde_json::to_string_pretty(&g)? + "\n").as_bytes())?;
        }
        return Ok(Outcome { checked, drifted: Vec::new(), golden_dir });
    }

    let mut drifted = Vec::new();
    for ((benchmark, key), f) in &prints {
        let g = &goldens[benchmark];
        let (task, init) = key.split_once('/').map(|(t, i)| (t.parse().unwrap_or(0), i.parse().unwrap_or(0))).unwrap_or((0, 0));
        let Some(want) = g.init_states.get(key) else {
            bail!("{} has no entry for task {task} init state {init}; extend it with --write-golden on a trusted machine", path_of(benchmark).display());
        };
        let what = match (want.state == f.state, want.pixels == f.pixels) {
            (true, true) => continue,
            (false, _) => "simulator state",
            (true, false) => "pixels only",
        };
        drifted.push((benchmark.clone(), task, init, what));
    }
    drifted.sort();
    if !drifted.is_empty() {
        let g = goldens.values().next().unwrap();
        let diff: Vec<String> = g.packages.iter().filter(|(k, v)| packages.get(*k) != Some(v)).map(|(k, v)| format!("{k} {v} in the golden, {} here", packages.get(k).map_or("none", String::as_str))).collect();
        for (b, t, i, what) in &drifted {
            println!("drift: {b} task {t} init state {i}: {what} differs from the golden");
        }
        let pkgs = if diff.is_empty() { "same package versions as the golden".to_string() } else { diff.join(", ") };
        bail!(
            "preflight: {} of {checked} settled first observations differ from {} ({pkgs}); results here would not be comparable; fix the stack (`geopredict-eval setup`) before evaluating",
            drifted.len(),
            golden_dir.display()
        );
    }
    Ok(Outcome { checked, drifted, golden_dir })
}
