//! The command tree (clap; the doc comments are the help). The flags of a run and their
//! lowering to a validated `RunSpec` live in [`crate::run::spec`]; each subcommand's own flags live
//! with the code that runs it. Nothing in the library imports this module.

use std::path::PathBuf;

use clap::{Parser, Subcommand};

use geopredict_envs::pyenv::Stack;

use crate::bench::BenchArgs;
use crate::run::spec::{RecordArgs, RunArgs};

#[derive(Debug, Parser)]
#[command(name = "geopredict-eval", version, about = "Simulation-in-the-loop evaluation of GeoPredict / pi0 policies on LIBERO")]
#[command(args_conflicts_with_subcommands = true)]
pub struct Cli {
    #[command(subcommand)]
    pub command: Option<Command>,
    #[command(flatten)]
    pub run: RunArgs,
}

#[derive(Debug, Subcommand)]
pub enum Command {
    /// Rebuild summary.csv/json/md of a run folder from its episodes.jsonl (no simulator).
    Summarize { dir: PathBuf },
    /// Merge run folders (the `--shard` parts of one plan, from any machines) into one run
    /// folder whose tables equal a single-machine run's. Refuses mixed protocols, policies,
    /// checkpoints, stacks or plans, and missing shards or episodes unless --allow-partial.
    Merge(crate::nightly::merge::MergeArgs),
    /// Success tables of a run with Wilson intervals, the paper's numbers beside them, and
    /// against a baseline run a paired exact McNemar test per task and suite; appends to a
    /// history CSV and plots it.
    Report(crate::nightly::report::ReportArgs),
    /// Check that this machine's stack reproduces the pinned one: hash the settled first
    /// observation of every init state and compare with the golden file committed for the
    /// stack, naming any task and init state that drifted. Run it before a nightly evaluation.
    Preflight(crate::nightly::preflight::PreflightArgs),
    /// Record a demonstration dataset: run a policy (by default the scripted expert) through
    /// the protocol and keep every successful episode's frames, depth, keypoints and actions
    /// (format: docs/dataset.md). Rerunning the same command resumes.
    Record(RecordArgs),
    /// Import LIBERO's own HDF5 demonstrations (`*_demo.hdf5`) into the dataset format:
    /// each demo's recorded states are replayed in the env to render both cameras with depth
    /// and read the keypoints; the recorded actions are kept.
    ImportLibero(crate::dataset::import::ImportArgs),
    /// Train a pi0 / GeoPredict policy on recorded datasets (config: tasks/train/*.toml).
    /// The output folder is a checkpoint `--policy pi0|geopredict --checkpoint` loads;
    /// rerunning the same command resumes from its last save.
    Train(crate::train::TrainArgs),
    /// A checkpoint's open-loop error on recorded episodes: at each policy call the recorded
    /// frame goes through the evaluation's transform and the policy, and the executed part of
    /// the chunk is compared with the expert's labels (per episode and action dimension).
    Replay(crate::train::replay::ReplayArgs),
    /// Install the pinned Python environment now (otherwise it happens on first use).
    Setup {
        #[arg(long, default_value = "reference")]
        stack: Stack,
        /// Also install the viewer tools (pip rerun-sdk==0.36.3) into .venv/viewer.
        #[arg(long)]
        viewer: bool,
        /// Also install Ray into .venv/ray (for envs/python/tools/ray_eval.py).
        #[arg(long)]
        ray: bool,
    },
    /// Serve a policy over openpi's websocket protocol (what openpi's LIBERO client and
    /// `--policy ws://HOST:PORT` speak), with GET /healthz and batching of concurrent requests.
    Serve(crate::openpi_ws::server::ServeArgs),
    /// Env-steps/s of geopredict-eval (zero policy) beside a plain Python loop, 1 and 2 processes.
    Bench(BenchArgs),
    /// Policy tools.
    #[command(subcommand)]
    Policy(PolicyCommand),
    /// Internal: an env worker process (spawned by the orchestrator).
    #[command(hide = true)]
    Worker {
        #[arg(long)]
        stack: Stack,
        #[arg(long)]
        venv: PathBuf,
    },
}

#[derive(Debug, Clone, Copy, PartialEq, clap::ValueEnum)]
pub enum GoldenDtype {
    F32,
    F64,
}

#[derive(Debug, Subcommand)]
pub enum PolicyCommand {
    /// Check the Rust pi0 against a golden directory (pi0_tiny format): max abs and relative
    /// error per output, and our own rounding beside it (the same model in f64). With
    /// `--dtype f64` the f64 model is checked instead: what remains is the reference's rounding.
    Golden {
        dir: PathBuf,
        #[arg(long, value_enum, default_value = "f32")]
        dtype: GoldenDtype,
    },
    /// Render depth and alpha of 3D Gaussians (and gradients, given grad_depth) from a
    /// safetensors file; see policy/src/geopredict/rasterizer.rs for the tensors.
    RenderDepth { input: PathBuf, output: PathBuf },
    /// Make a GeoPredict checkpoint from a pi0 one: the pi0 weights plus the new tensors
    /// initialised from --seed, config.json with the paper's `geopredict` settings.
    InitGeopredict {
        pi0_dir: PathBuf,
        out_dir: PathBuf,
        #[arg(long, default_value_t = 0)]
        seed: u64,
    },
    /// What a checkpoint folder is (ours, lerobot's, openpi's PyTorch conversion) and what
    /// loading it would use: config, parameters, dtypes, norm stats, tokenizer, and any tensor
    /// missing, misshaped or left over (exit 1 then). Reads headers only.
    Inspect { dir: PathBuf },
    /// Print, for each TEXT, a JSON line {"text", "ids"} with exactly what SentencePiece's
    /// `encode(TEXT)` gives (no BOS, no cleaning); with --prompt, the pi0 prompt openpi builds
    /// (cleaned, BOS, text, "\n", padded to --max-len) as "ids" and "mask".
    Tokenize {
        /// A SentencePiece .model file (PaliGemma's `paligemma_tokenizer.model`, or a checkpoint's).
        #[arg(long)]
        tokenizer: PathBuf,
        #[arg(long)]
        prompt: bool,
        /// Prompt length openpi pads to (pi0: 48).
        #[arg(long, default_value_t = 48)]
        max_len: usize,
        #[arg(required = true, num_args = 1..)]
        text: Vec<String>,
    },
}

