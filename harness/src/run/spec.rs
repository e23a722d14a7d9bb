//! What one evaluation or recording run is: its flags (`RunArgs`, `RecordArgs`; clap, the doc
//! comments are the help) and their lowering to a validated [`RunSpec`], the default policy,
//! and the task and init-state selections. Validation only: nothing here starts a worker or
//! writes a file.

use std::path::PathBuf;

use anyhow::{bail, Context, Result};
use clap::Args;
use serde::Deserialize;
use geopredict_envs::pyenv::Stack;

use crate::run::orchestrator::{ExpertSettings, FaultPolicy, Labeller};
use crate::protocol::selection::{npy_rows, parse_tasks};
use crate::protocol::{resolve_suites, Protocol, Suite};
use crate::recording::{KeepMax, KeepRecordings};

#[derive(Debug, Clone, Args)]
pub struct RunArgs {
    /// Suite: libero-spatial, libero-object, libero-goal, libero-long, libero (all four), or
    /// robocasa (the 24 atomic kitchen tasks; needs RoboCasa and its assets installed).
    #[arg(long)]
    pub suite: Option<String>,
    /// Task indices: `all`, a list `0,3,7`, a range `0-4`, or a mix `0-2,7`; for robocasa also
    /// task names and the paper's abbreviations (`PnPCounterToCab`, `"PnP CTC1"`, `TFM`).
    #[arg(long, default_value = "all")]
    pub tasks: String,
    /// Trials per task = init states 0..N-1 in order (default: the protocol's, 50 for openpi).
    #[arg(long)]
    pub trials: Option<usize>,
    /// Start the trials at this init state: `--first-trial 40 --trials 10` runs init states
    /// 40..49 (held-out states of a policy trained on 0..39).
    #[arg(long, default_value_t = 0)]
    pub first_trial: usize,
    /// Env worker processes (each ~2 GB RAM and ~1.3 cores while rendering).
    #[arg(long, default_value_t = 2)]
    pub workers: usize,
    /// Policy (absent: the shipped default of tasks/default_policy.toml, GeoPredict-small with
    /// `--noise-scale 0`): `zero` (holds still, gripper open), `zero-predicting` (zero plus
    /// stand-in track and depth predictions, to check recordings' prediction views), `expert`
    /// (the privileged scripted expert in each worker; tasks in tasks/expert.toml; the default
    /// of `record`), `pi0` or `geopredict` (both need --checkpoint; a GeoPredict checkpoint has
    /// a `geopredict` config section), or `ws://HOST:PORT`: a policy server speaking openpi's
    /// websocket protocol (openpi's serve_policy.py, or `geopredict-eval serve`).
    #[arg(long)]
    pub policy: Option<String>,
    /// `--policy ws://..`: sent as `Authorization: Api-Key KEY`, as openpi's client does.
    #[arg(long)]
    pub api_key: Option<String>,
    /// `--policy ws://..`: seconds to wait for one response (a request past it is an infra
    /// failure of its episode, retried), and for the server to accept a connection.
    #[arg(long, default_value_t = 300)]
    pub server_timeout: u64,
    /// `--policy expert`: std of Gaussian noise added to the executed arm commands (DART);
    /// the clean expert action is recorded as the label.
    #[arg(long, default_value_t = 0.0)]
    pub expert_noise: f64,
    /// `--policy expert`: draw the approach, carry and release heights and a small grasp
    /// offset per episode (seeded by the episode), for varied demonstrations.
    #[arg(long)]
    pub expert_randomize: bool,
    /// `--policy expert`: gain of its arm commands, 1 = full command at 1.2 cm (0.25 rad) of
    /// error; below 1 it slows down proportionally near each waypoint instead of overshooting
    /// it, so its labels are a smooth function of the pose (0.3: full command at 4 cm).
    #[arg(long, default_value_t = 1.0)]
    pub expert_gain: f64,
    /// `--policy expert`: approach and descend as one funnel onto the grasp point, higher the
    /// farther off-centre, closing within 6 mm of it (docs/expert.md), instead of two phases.
    #[arg(long)]
    pub expert_cone: bool,
    /// Build the envs without cameras: nothing is rendered (physics only, ~5x faster). For
    /// policies that read no images (`expert`, `zero`); changes the protocol hash.
    #[arg(long)]
    pub no_render: bool,
    /// Checkpoint directory for `--policy pi0|geopredict` (config.json, *.safetensors,
    /// norm_stats.json).
    #[arg(long)]
    pub checkpoint: Option<PathBuf>,
    /// Run a checkpoint that has no norm_stats.json: states go in and actions come out
    /// unnormalised (test weights; a trained policy without its stats acts wrongly).
    #[arg(long)]
    pub no_normalize: bool,
    /// SentencePiece tokenizer for `--policy pi0` when the checkpoint folder has none
    /// (openpi: PaliGemma's `paligemma_tokenizer.model`).
    #[arg(long)]
    pub tokenizer: Option<PathBuf>,
    /// Protocol: openpi, openpi-fresh, lerobot, libero-official, or a path to a protocol .toml.
    #[arg(long, default_value = "openpi")]
    pub protocol: String,
    /// Override the protocol's policy steps per episode (smoke runs; changes the protocol hash).
    #[arg(long)]
    pub max_steps: Option<usize>,
    /// Override the protocol's seed (changes the protocol hash).
    #[arg(long)]
    pub seed: Option<u64>,
    /// Reflections and MSAA off: ~3x faster rendering, slightly different pixels (changes the hash).
    #[arg(long)]
    pub fast_render: bool,
    /// Init states from a .npy file [N, state_dim] instead of the benchmark's own; `{task}`
    /// in the path stands for the task index, one file per task (fresh states are drawn per
    /// task: `tasks/init_states/libero-object-{task}-fresh-1000.npy`).
    #[arg(long)]
    pub init_states: Option<PathBuf>,
    /// Prompt each task with another task's instruction: task t gets task (t + K) mod n's
    /// (n: the suite's tasks), in t's own scene and judged by t's own goal, to measure how much
    /// the policy follows the words. Records keep the instruction used and whose it was.
    #[arg(long, value_name = "K")]
    pub instruction_shift: Option<usize>,
    /// Python stack: reference (mujoco 2.3.7, the published numbers' stack) or current.
    #[arg(long, default_value = "reference")]
    pub stack: Stack,
    /// Rerun recording per episode in <out>/recordings/: `off`, `failures` (episodes that did
    /// not succeed) or `all`. Open one with `rerun FILE.rrd` (pip rerun-sdk==0.36.3).
    #[arg(long, value_enum, default_value = "failures")]
    pub rerun: KeepRecordings,
    /// Stream recordings to a running viewer instead of writing .rrd files, e.g.
    /// `rerun+http://127.0.0.1:9876/proxy` (start one with `rerun`); every recorded episode is
    /// streamed (whether it fails is not known while it runs).
    #[arg(long, value_name = "URL")]
    pub rerun_connect: Option<String>,
    /// Recordings kept per task (a count or `all`): those of the lowest init states among
    /// the episodes `--rerun` keeps, whatever the order episodes finish in. The default 3 keeps
    /// a failing policy on all 40 LIBERO tasks to 120 recordings, not one per failed episode.
    #[arg(long, value_parser = crate::recording::parse_keep_max, default_value = "3")]
    pub rerun_max: KeepMax,
    /// mp4 per episode in <out>/videos/ (cameras side by side, 20 fps): `off`, `failures`, `all`.
    #[arg(long, value_enum, default_value = "off")]
    pub video: KeepRecordings,
    /// Videos kept per task (a count or `all`), chosen as for `--rerun-max`.
    #[arg(long, value_parser = crate::recording::parse_keep_max, default_value = "3")]
    pub video_max: KeepMax,
    /// GeoPredict: also decode the predicted Gaussians at each replan and render every camera's
    /// predicted depth into the recordings (costs a render per camera; actions are unchanged).
    #[arg(long)]
    pub predicted_depth: bool,
    /// pi0/GeoPredict: standard deviation of the flow-matching sampler's initial noise. 1 is
    /// pi0's N(0, 1); 0 integrates from zero noise, one deterministic chunk per observation
    /// (as openpi's pi0-FAST decodes greedily at its default temperature 0). Part of the
    /// policy's identity, so runs at different scales never resume or merge into one table.
    /// Default 1, or the default policy's (tasks/default_policy.toml) when --policy is absent.
    #[arg(long)]
    pub noise_scale: Option<f32>,
    /// Output folder (default: results/<suite>_<policy>_<protocol>_<UTC time>). An existing
    /// folder of the same protocol and policy is resumed.
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Seconds a worker may take to answer any one request before it is killed as hung and its
    /// episode rerun in a fresh worker (default: 300 s to start, 600 s to build an env and
    /// reset, 120 s per step request).
    #[arg(long, value_name = "SECONDS")]
    pub worker_timeout: Option<u64>,
    /// Reruns of an episode whose worker crashed, hung or raised, each in a fresh worker,
    /// before it is recorded as an infra failure.
    #[arg(long, default_value_t = crate::run::orchestrator::FaultPolicy::default().max_retries)]
    pub max_retries: u32,
    /// Replace each worker with a fresh process after this many episodes (0: never).
    #[arg(long, default_value_t = 0)]
    pub recycle_after: usize,
    /// Run shard I of N (counting from 1) of the episode plan: contiguous parts of equal
    /// expected steps, cut at task boundaries where one is near. Put the shard folders back
    /// together with `geopredict-eval merge`.
    #[arg(long, value_name = "I/N")]
    pub shard: Option<crate::run::shard::Shard>,
    /// Render both cameras (with depth) at every step, as robosuite does, instead of only the
    /// steps whose observation is read (the policy's, a recording's, a dataset's). The same
    /// records, tables and pixels, about 3x slower: the baseline of `bench` and of the tests.
    #[arg(long)]
    pub render_every_step: bool,
}

#[derive(Debug, Args)]
pub struct RecordArgs {
    #[command(flatten)]
    pub run: RunArgs,
    /// Episodes per task: init states 0..N-1 (an alias of --trials).
    #[arg(long)]
    pub episodes: Option<usize>,
    /// Square render size of the recorded cameras (LIBERO's own demonstrations: 128).
    #[arg(long, default_value_t = 128)]
    pub image_size: usize,
    /// DAgger: the `--policy` (pi0, geopredict or ws://) acts and the scripted expert labels
    /// every state it reaches with the action it would take there (`--expert-*` set that
    /// expert); failed episodes are kept too, since their labels show the way back.
    #[arg(long)]
    pub expert_labels: bool,
    /// With --expert-labels: the share of policy calls (seeded per episode and call) at which
    /// the expert acts instead, for its 5 steps (DAgger's beta; 0: the policy alone).
    #[arg(long, default_value_t = 0.0)]
    pub expert_share: f64,
}

impl RecordArgs {
    pub fn lower(&self) -> Result<RunSpec> {
        if self.run.out.is_none() {
            bail!("record needs --out DATA (the dataset folder; an existing one is resumed)");
        }
        if self.run.no_render {
            bail!("record keeps camera frames and depth: drop --no-render");
        }
        if self.run.suite.as_deref() == Some("robocasa") {
            bail!("record makes datasets of LIBERO demonstrations (the scripted expert's); RoboCasa's are its own human datasets");
        }
        if self.image_size < 16 {
            bail!("--image-size must be at least 16 pixels");
        }
        let mut args = RunArgs { trials: self.episodes.or(self.run.trials), ..self.run.clone() };
        args.policy = Some(args.policy.unwrap_or_else(|| "expert".into()));
        if !self.expert_labels && self.expert_share != 0.0 {
            bail!("--expert-share is for --expert-labels");
        }
        let labeller = if self.expert_labels {
            if matches!(args.policy.as_deref(), Some("expert" | "zero" | "zero-predicting")) {
                bail!("--expert-labels labels another policy's episodes: pass --policy geopredict|pi0 --checkpoint DIR (or ws://HOST:PORT)");
            }
            if !(0.0..=1.0).contains(&self.expert_share) {
                bail!("--expert-share must be between 0 and 1 (the share of policy calls the expert takes)");
            }
            let expert = ExpertSettings { noise_std: args.expert_noise, randomize: args.expert_randomize, gain: args.expert_gain, cone: args.expert_cone };
            // The expert flags configure the labeller here; the policy check below is for the actor.
            (args.expert_noise, args.expert_randomize, args.expert_gain, args.expert_cone) = (0.0, false, 1.0, false);
            check_expert_settings(&expert)?;
            Some(Labeller { expert, expert_share: self.expert_share })
        } else {
            None
        };
        let mut spec = args.lower()?;
        if let Some(l) = &labeller {
            crate::run::expert::check_covered(&spec.suites, spec.tasks.as_deref())?;
            spec.labeller = Some(*l);
        }
        spec.protocol.render_size = self.image_size;
        spec.record = true;
        Ok(spec)
    }
}

/// A validated evaluation request.
#[derive(Debug, Clone)]
pub struct RunSpec {
    pub suite_arg: String,
    pub suites: Vec<Suite>,
    pub tasks: Option<Vec<usize>>,
    pub trials: usize,
    /// Trials run init states `first_trial..first_trial + trials`.
    pub first_trial: usize,
    pub workers: usize,
    pub policy: String,
    pub checkpoint: Option<PathBuf>,
    pub tokenizer: Option<PathBuf>,
    pub no_normalize: bool,
    /// With CLI overrides applied, so its hash covers them.
    pub protocol: Protocol,
    pub init_states: Option<PathBuf>,
    /// `--instruction-shift`: 0 prompts every task with its own instruction.
    pub instruction_shift: usize,
    pub stack: Stack,
    pub rerun: KeepRecordings,
    pub rerun_connect: Option<String>,
    pub rerun_max: Option<usize>,
    pub video: KeepRecordings,
    pub video_max: Option<usize>,
    pub predicted_depth: bool,
    /// `--noise-scale`: the sampler's initial noise std (1 = pi0's).
    pub noise_scale: f32,
    pub out: PathBuf,
    /// With `--policy expert`.
    pub expert: Option<ExpertSettings>,
    /// With `record --expert-labels`: the expert that labels the policy's episodes.
    pub labeller: Option<Labeller>,
    /// `geopredict-eval record`: keep a dataset of the successful episodes in `out`.
    pub record: bool,
    /// Worker deadlines, retries and recycling (they never change results, only robustness).
    pub faults: FaultPolicy,
    /// With `--policy ws://..`.
    pub server: Option<crate::openpi_ws::client::ClientSettings>,
    pub shard: Option<crate::run::shard::Shard>,
    /// `--render-every-step`: every frame renders, read or not (never changes a result).
    pub render_every_step: bool,
    /// `--suite robocasa`: the install and the tasks (then `suites` is empty and `protocol` is
    /// RoboCasa's Human-50, built from `tasks/robocasa.toml`).
    pub robocasa: Option<crate::robocasa::RoboCasaRun>,
}

/// Refuses expert settings outside their ranges, in one line each.
fn check_expert_settings(e: &ExpertSettings) -> Result<()> {
    if !(e.gain > 0.0 && e.gain <= 1.0) {
        bail!("--expert-gain must be in (0, 1] (1 is the default, fastest expert)");
    }
    if !(0.0..=1.0).contains(&e.noise_std) {
        bail!("--expert-noise must be between 0 and 1 (a std in action units)");
    }
    Ok(())
}

pub const POLICIES: [&str; 5] = ["zero", "zero-predicting", "expert", "pi0", "geopredict"];

impl RunArgs {
    /// What a RoboCasa run cannot take, refused before the install is looked for.
    fn check_robocasa_flags(&self) -> Result<()> {
        if self.protocol != "openpi" && self.protocol != crate::robocasa::PROTOCOL_NAME {
            bail!("--protocol {} is a LIBERO protocol: RoboCasa runs under its Human-50 protocol (tasks/robocasa.toml); drop --protocol", self.protocol);
        }
        if self.instruction_shift.is_some() {
            bail!("--instruction-shift is for LIBERO suites: a RoboCasa trial's instruction comes from the kitchen it draws");
        }
        if self.init_states.is_some() {
            bail!("--init-states is for LIBERO suites: a RoboCasa trial is fixed by its index (scene k mod 5, seed)");
        }
        if self.policy.as_deref() == Some("expert") {
            bail!("the scripted expert solves LIBERO tasks only (tasks/expert.toml); use --policy pi0|geopredict|ws://HOST:PORT for RoboCasa");
        }
        if self.no_render || self.fast_render {
            bail!("--no-render and --fast-render are for LIBERO suites");
        }
        Ok(())
    }

    pub fn lower(&self) -> Result<RunSpec> {
        let suite_arg = self.suite.clone().context("--suite is required (libero-spatial, libero-object, libero-goal, libero-long, libero, robocasa)")?;
        if suite_arg == "robocasa" {
            self.check_robocasa_flags()?;
        }
        let robocasa = match suite_arg.as_str() {
            "robocasa" => Some(crate::robocasa::prepare_run(&self.tasks)?),
            _ => None,
        };
        let (suites, mut protocol) = match &robocasa {
            Some(r) => (Vec::new(), crate::robocasa::Registry::load().protocol(&r.series)),
            None => (resolve_suites(&suite_arg)?, Protocol::load(&self.protocol)?),
        };
        if let Some(n) = self.max_steps {
            if n == 0 {
                bail!("--max-steps must be at least 1");
            }
            protocol.max_steps.values_mut().for_each(|v| *v = n);
        }
        if let Some(seed) = self.seed {
            protocol.seed = seed;
        }
        if self.fast_render {
            protocol.fast_render = true;
        }
        let num_tasks = suites.iter().map(|s| s.tasks).min().unwrap_or(0);
        let instruction_shift = self.instruction_shift.unwrap_or(0);
        if let Some(s) = suites.iter().find(|s| instruction_shift != 0 && instruction_shift % s.tasks == 0) {
            bail!("--instruction-shift {instruction_shift} would prompt every task of {} with its own instruction; use 1..{}", s.name, s.tasks - 1);
        }
        let tasks = if robocasa.is_some() { None } else { parse_tasks(&self.tasks, num_tasks)? };
        let available = match (&self.init_states, &robocasa) {
            (Some(path), _) => {
                let all: Vec<usize> = (0..num_tasks).collect();
                let mut rows = usize::MAX;
                for &t in tasks.as_deref().unwrap_or(&all) {
                    rows = rows.min(npy_rows(&crate::protocol::plan::init_states_file_for(path, t))?);
                }
                rows
            }
            // A RoboCasa trial is a seed and a scene: as many as asked for.
            (None, Some(_)) => usize::MAX,
            (None, None) => suites.iter().map(|s| s.init_states).min().unwrap_or(0),
        };
        if self.first_trial >= available {
            bail!("--first-trial {} is out of range: init states are 0..{}", self.first_trial, available.saturating_sub(1));
        }
        let left = available - self.first_trial;
        let trials = self.trials.unwrap_or(protocol.default_trials.min(left));
        if trials == 0 {
            bail!("--trials must be at least 1");
        }
        if trials > left {
            bail!("--trials {trials} from init state {} exceeds the {available} init states available; use --trials {left} or fewer", self.first_trial);
        }
        if self.workers == 0 {
            bail!("--workers must be at least 1");
        }
        let mut faults = FaultPolicy { max_retries: self.max_retries, recycle_after: self.recycle_after, ..FaultPolicy::default() };
        if let Some(secs) = self.worker_timeout {
            if secs == 0 {
                bail!("--worker-timeout must be at least 1 second");
            }
            faults = faults.with_timeout(std::time::Duration::from_secs(secs));
        }
        let default = match (&self.policy, &self.checkpoint) {
            (None, None) => Some(DefaultPolicy::load()?),
            (None, Some(_)) => bail!("--checkpoint needs --policy pi0|geopredict (without both, the shipped default of tasks/default_policy.toml runs)"),
            (Some(_), _) => None,
        };
        let policy = match &default {
            Some(d) => d.policy.clone(),
            None => self.policy.clone().expect("checked above"),
        };
        let checkpoint = match &default {
            Some(d) => Some(d.checkpoint()),
            None => self.checkpoint.clone(),
        };
        let noise_scale = self.noise_scale.unwrap_or(default.as_ref().map_or(1.0, |d| d.noise_scale));
        if policy.starts_with("wss://") {
            bail!("--policy {policy}: TLS (wss://) is not supported; reach the server over ws:// (an SSH tunnel, for example)");
        }
        let remote = policy.starts_with("ws://");
        if !remote && !POLICIES.contains(&policy.as_str()) {
            bail!("unknown policy {policy:?}; valid: {}, or ws://HOST:PORT (an openpi policy server)", POLICIES.join(", "));
        }
        if remote && (checkpoint.is_some() || self.tokenizer.is_some()) {
            bail!("--policy {policy} is served remotely: drop --checkpoint/--tokenizer (the server loads its own)");
        }
        if remote && self.server_timeout == 0 {
            bail!("--server-timeout must be at least 1 second");
        }
        if !remote && self.api_key.is_some() {
            bail!("--api-key is for --policy ws://HOST:PORT");
        }
        let server = remote.then(|| crate::openpi_ws::client::ClientSettings {
            url: policy.clone(),
            api_key: self.api_key.clone(),
            request_timeout: std::time::Duration::from_secs(self.server_timeout),
            connect_wait: std::time::Duration::from_secs(self.server_timeout),
        });
        if (policy == "pi0" || policy == "geopredict") && checkpoint.is_none() {
            bail!("--policy {policy} needs --checkpoint DIR (config.json + safetensors)");
        }
        if self.no_normalize && checkpoint.is_none() {
            bail!("--no-normalize is for --policy pi0|geopredict checkpoints without norm_stats.json");
        }
        let expert =
            (policy == "expert").then_some(ExpertSettings { noise_std: self.expert_noise, randomize: self.expert_randomize, gain: self.expert_gain, cone: self.expert_cone });
        if expert.is_none() && (self.expert_noise != 0.0 || self.expert_randomize || self.expert_gain != 1.0 || self.expert_cone) {
            bail!("--expert-noise, --expert-randomize, --expert-gain and --expert-cone need --policy expert (or record --expert-labels)");
        }
        if let Some(e) = &expert {
            check_expert_settings(e)?;
        }
        if expert.is_some() {
            crate::run::expert::check_covered(&suites, tasks.as_deref())?;
        }
        if self.no_render {
            if !matches!(policy.as_str(), "expert" | "zero") {
                bail!("--no-render gives the policy no images: use it with --policy expert or zero");
            }
            if self.video != KeepRecordings::Off {
                bail!("--no-render has no frames for --video; drop one of them");
            }
            protocol.cameras.clear();
        }
        crate::policies::check_noise_scale(noise_scale)?;
        if noise_scale != 1.0 && !(policy == "pi0" || policy == "geopredict") {
            bail!("--noise-scale is for --policy pi0|geopredict (a served policy samples its own noise)");
        }
        if self.predicted_depth && policy != "geopredict" {
            bail!("--predicted-depth needs --policy geopredict (only GeoPredict predicts depth)");
        }
        if self.predicted_depth && self.rerun == KeepRecordings::Off && self.rerun_connect.is_none() {
            bail!("--predicted-depth only feeds recordings; use it with --rerun failures|all or --rerun-connect");
        }
        let out = self.out.clone().unwrap_or_else(|| {
            let stamp = crate::results::stamp::utc_iso(crate::results::stamp::unix_now()).replace(':', "");
            // `ws://host:8000` -> `ws-host-8000`: one folder, no nesting.
            let slug: String = policy.trim_start_matches("ws://").chars().map(|c| if c.is_ascii_alphanumeric() || "._-".contains(c) { c } else { '-' }).collect();
            let slug = if remote { format!("ws-{slug}") } else { slug };
            let shard = self.shard.map(|s| format!("_shard{}of{}", s.index, s.count)).unwrap_or_default();
            geopredict_envs::pyenv::project_root()
                .join("results")
                .join(format!("{suite_arg}_{slug}_{}{shard}_{stamp}", protocol.name))
        });
        // Said once the arguments are valid, so that a refused run prints only its error.
        if let Some(d) = &default {
            let trained = crate::policies::trained_on(&d.checkpoint()).unwrap_or_else(|| "unknown data (no train.json)".into());
            eprintln!(
                "no --policy: evaluating the shipped default, --policy {} --checkpoint {} --noise-scale {noise_scale}, trained on {trained} (tasks/default_policy.toml; --policy zero for the zero policy)",
                d.policy, d.checkpoint
            );
        }
        Ok(RunSpec {
            suite_arg,
            suites,
            tasks,
            trials,
            first_trial: self.first_trial,
            workers: self.workers,
            policy,
            checkpoint,
            tokenizer: self.tokenizer.clone(),
            no_normalize: self.no_normalize,
            protocol,
            init_states: self.init_states.clone(),
            instruction_shift,
            stack: if robocasa.is_some() { geopredict_envs::pyenv::Stack::RoboCasa } else { self.stack },
            robocasa,
            rerun: if self.rerun_connect.is_some() && self.rerun == KeepRecordings::Failures { KeepRecordings::All } else { self.rerun },
            rerun_connect: self.rerun_connect.clone(),
            rerun_max: self.rerun_max.0,
            video: self.video,
            video_max: self.video_max.0,
            predicted_depth: self.predicted_depth,
            noise_scale,
            out,
            expert,
            labeller: None,
            record: false,
            faults,
            server,
            shard: self.shard,
            render_every_step: self.render_every_step,
        })
    }
}

/// What a run without `--policy` evaluates (`tasks/default_policy.toml`).
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DefaultPolicy {
    pub policy: String,
    /// Relative to the project root.
    pub checkpoint: String,
    pub noise_scale: f32,
}

impl DefaultPolicy {
    pub const FILE: &'static str = "tasks/default_policy.toml";

    pub fn load() -> Result<Self> {
        let path = geopredict_envs::pyenv::project_root().join(Self::FILE);
        let text = std::fs::read_to_string(&path).with_context(|| format!("reading {} (the default policy; pass --policy to choose one)", path.display()))?;
        toml::from_str(&text).with_context(|| format!("{} is malformed", path.display()))
    }

    pub fn checkpoint(&self) -> PathBuf {
        geopredict_envs::pyenv::project_root().join(&self.checkpoint)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::Parser;

    /// The run flags alone, as the CLI's top level flattens them.
    #[derive(Debug, Parser)]
    struct Flags {
        #[command(flatten)]
        run: RunArgs,
    }

    fn args(extra: &[&str]) -> Result<RunSpec> {
        let mut v = vec!["geopredict-eval"];
        v.extend_from_slice(extra);
        Flags::try_parse_from(v)?.run.lower()
    }

    #[test]
    fn robocasa_refuses_libero_only_flags_before_looking_for_its_install() {
        for (flags, want) in [
            (&["--protocol", "lerobot"][..], "--protocol lerobot is a LIBERO protocol"),
            (&["--init-states", "x.npy"][..], "--init-states is for LIBERO suites"),
            (&["--policy", "expert"][..], "the scripted expert solves LIBERO tasks only"),
            (&["--fast-render"][..], "--no-render and --fast-render are for LIBERO suites"),
        ] {
            let mut a = vec!["--suite", "robocasa"];
            a.extend_from_slice(flags);
            let err = args(&a).unwrap_err().to_string();
            assert!(err.contains(want), "{flags:?}: {err}");
        }
    }

    #[test]
    fn out_of_range_task_and_trials_are_refused_with_the_valid_range() {
        let err = args(&["--suite", "libero-object", "--tasks", "10"]).unwrap_err().to_string();
        assert!(err.contains("task index 10 is out of range: the suite has tasks 0..9"), "{err}");
        let err = args(&["--suite", "libero-object", "--trials", "51"]).unwrap_err().to_string();
        assert!(err.contains("exceeds the 50 init states"), "{err}");
        // Held-out init states: 40..49, and nothing past the last one.
        let spec = args(&["--suite", "libero-object", "--first-trial", "40"]).unwrap();
        assert_eq!((spec.first_trial, spec.trials), (40, 10));
        let err = args(&["--suite", "libero-object", "--first-trial", "40", "--trials", "11"]).unwrap_err().to_string();
        assert!(err.contains("use --trials 10 or fewer"), "{err}");
        let err = args(&["--suite", "libero-object", "--first-trial", "50"]).unwrap_err().to_string();
        assert!(err.contains("init states are 0..49"), "{err}");
    }

    #[test]
    fn unknown_suite_protocol_policy_are_refused() {
        assert!(args(&["--suite", "libero-100"]).unwrap_err().to_string().contains("valid: libero-spatial"));
        assert!(args(&["--suite", "libero-goal", "--protocol", "x"]).unwrap_err().to_string().contains("valid: openpi"));
        assert!(args(&["--suite", "libero-goal", "--policy", "random"]).unwrap_err().to_string().contains("valid: zero, zero-predicting, expert, pi0, geopredict"));
        assert!(args(&["--suite", "libero-goal", "--policy", "pi0"]).unwrap_err().to_string().contains("--checkpoint"));
    }

    #[test]
    fn overrides_change_the_protocol_hash() {
        let base = args(&["--suite", "libero-goal"]).unwrap();
        assert_eq!(base.trials, 50);
        let short = args(&["--suite", "libero-goal", "--max-steps", "20"]).unwrap();
        assert_eq!(short.protocol.max_steps("libero_goal").unwrap(), 20);
        assert_ne!(base.protocol.hash(), short.protocol.hash());
        let seeded = args(&["--suite", "libero-goal", "--seed", "8"]).unwrap();
        assert_ne!(base.protocol.hash(), seeded.protocol.hash());
        let official = args(&["--suite", "libero-goal", "--protocol", "libero-official"]).unwrap();
        assert_eq!(official.trials, 20);
    }

    #[test]
    fn the_sampler_noise_scale_is_part_of_the_policy_identity() {
        let ckpt = ["--suite", "libero-object", "--policy", "geopredict", "--checkpoint", "checkpoints/x"];
        let pi0_sampler = args(&ckpt).unwrap();
        assert_eq!(pi0_sampler.noise_scale, 1.0);
        assert!(!crate::run::policy_id(&pi0_sampler, "geopredict").contains("noise_scale"), "pi0's sampler keeps the plain id");
        let deterministic = args(&[&ckpt[..], &["--noise-scale", "0"]].concat()).unwrap();
        let id = crate::run::policy_id(&deterministic, "geopredict");
        assert!(id.ends_with("@noise_scale=0"), "{id}");
        assert_ne!(id, crate::run::policy_id(&args(&[&ckpt[..], &["--noise-scale", "0.5"]].concat()).unwrap(), "geopredict"));
        let err = |a: &[&str]| args(a).unwrap_err().to_string();
        assert!(err(&[&ckpt[..], &["--noise-scale", "nan"]].concat()).contains("finite number >= 0"));
        assert!(err(&["--suite", "libero-object", "--policy", "expert", "--noise-scale", "0"]).contains("--policy pi0|geopredict"));
    }

    #[test]
    fn expert_flags_are_checked_and_no_render_drops_the_cameras() {
        let spec = args(&["--suite", "libero-object", "--policy", "expert", "--no-render", "--expert-noise", "0.1"]).unwrap();
        assert_eq!(spec.expert, Some(ExpertSettings { noise_std: 0.1, randomize: false, gain: 1.0, cone: false }));
        assert!(spec.protocol.cameras.is_empty());
        assert_ne!(spec.protocol.hash(), args(&["--suite", "libero-object", "--policy", "expert"]).unwrap().protocol.hash());
        let err = |a: &[&str]| args(a).unwrap_err().to_string();
        assert!(err(&["--suite", "libero-object", "--expert-noise", "0.1"]).contains("need --policy expert"));
        assert!(err(&["--suite", "libero-object", "--expert-gain", "0.3"]).contains("need --policy expert"));
        assert!(err(&["--suite", "libero-object", "--expert-cone"]).contains("need --policy expert"));
        let cone = args(&["--suite", "libero-object", "--policy", "expert", "--expert-cone"]).unwrap();
        assert_eq!(cone.expert.map(|e| e.cone), Some(true));
        assert!(err(&["--suite", "libero-object", "--policy", "expert", "--expert-gain", "0"]).contains("--expert-gain must be in (0, 1]"));
        assert!(err(&["--suite", "libero-object", "--policy", "expert", "--expert-gain", "1.5"]).contains("--expert-gain must be in (0, 1]"));
        let soft = args(&["--suite", "libero-object", "--policy", "expert", "--expert-gain", "0.3"]).unwrap();
        assert_eq!(soft.expert, Some(ExpertSettings { noise_std: 0.0, randomize: false, gain: 0.3, cone: false }));
        assert!(err(&["--suite", "libero-object", "--policy", "pi0", "--checkpoint", "x", "--no-render"]).contains("--no-render"));
        assert!(err(&["--suite", "libero-object", "--policy", "expert", "--no-render", "--video", "all"]).contains("--video"));
        assert!(err(&["--suite", "libero-long", "--policy", "expert", "--tasks", "2"]).contains("no plan for libero-long task(s) 2"));
    }

    #[test]
    fn record_defaults_to_the_expert_and_needs_an_out_folder() {
        let record = |extra: &[&str]| {
            #[derive(Debug, Parser)]
            struct RecordFlags {
                #[command(flatten)]
                record: RecordArgs,
            }
            let mut v = vec!["geopredict-eval", "--suite", "libero-object", "--tasks", "0"];
            v.extend_from_slice(extra);
            RecordFlags::try_parse_from(v).unwrap().record.lower()
        };
        let spec = record(&["--episodes", "3", "--out", "d"]).unwrap();
        assert!(spec.record && spec.expert.is_some());
        assert_eq!((spec.trials, spec.protocol.render_size), (3, 128));
        assert!(record(&[]).unwrap_err().to_string().contains("needs --out"));
        assert!(record(&["--out", "d", "--no-render"]).unwrap_err().to_string().contains("--no-render"));

        // DAgger: the policy acts, the expert (with the --expert-* settings) labels.
        let dagger = record(&["--out", "d", "--policy", "geopredict", "--checkpoint", "c", "--expert-labels", "--expert-share", "0.25", "--expert-gain", "0.3", "--expert-cone"]).unwrap();
        assert_eq!(dagger.expert, None);
        let expert = ExpertSettings { noise_std: 0.0, randomize: false, gain: 0.3, cone: true };
        assert_eq!(dagger.labeller, Some(Labeller { expert, expert_share: 0.25 }));
        assert_eq!(spec.labeller, None);
        let err = |a: &[&str]| record(a).unwrap_err().to_string();
        assert!(err(&["--out", "d", "--expert-labels"]).contains("--expert-labels labels another policy's episodes"));
        assert!(err(&["--out", "d", "--policy", "zero", "--expert-labels"]).contains("--policy geopredict|pi0"));
        assert!(err(&["--out", "d", "--expert-share", "0.5"]).contains("--expert-share is for --expert-labels"));
        assert!(err(&["--out", "d", "--policy", "pi0", "--checkpoint", "c", "--expert-labels", "--expert-share", "1.5"]).contains("between 0 and 1"));
        assert!(err(&["--out", "d", "--policy", "pi0", "--checkpoint", "c", "--expert-labels", "--expert-gain", "2"]).contains("--expert-gain must be in (0, 1]"));
        assert!(err(&["--out", "d", "--policy", "pi0", "--checkpoint", "c", "--expert-noise", "0.1"]).contains("need --policy expert"));
    }
}
