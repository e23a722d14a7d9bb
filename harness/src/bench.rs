//! `geopredict-eval bench`: env-steps/s of geopredict-eval beside plain Python loops over the
//! same env, task, init states and render size, with 1 and 2 processes, interleaved in one
//! run so every configuration sees the same machine load:
//!
//! - `openpi client loop`: as openpi's LIBERO client runs, both cameras rendered and
//!   transformed (rotate, resize with padding to 224) at every step (`plain_loop.py`);
//! - `read-only loop`: openpi's loop rendering and transforming only the frames its policy
//!   reads (every 5th step), the floor of any harness that renders what is read;
//! - `physics floor`: the same loop with no cameras at all;
//! - `geopredict-eval zero` and `geopredict-eval <checkpoint>`: the harness under the openpi
//!   protocol with default flags (`--rerun failures` on), the zero policy and a trained one.
//!
//! Each counts wait steps plus policy steps, from the first reset after env construction to
//! the end (for the harness: the run's return, so re-simulations for recordings count).
//! `--rerun-max` keeps this bench's share of the default 3 recordings per 50-trial task
//! (rounded up), so recordings weigh on it as on a full suite.

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::atomic::AtomicBool;
use std::sync::Arc;

use anyhow::{bail, Context, Result};
use geopredict_envs::pyenv::{self, PythonEnv, Stack};
use serde::{Deserialize, Serialize};

use clap::{Args, Parser};
use crate::results::records::EpisodeRecord;

/// `geopredict-eval bench`: what it measures and where it writes.
#[derive(Debug, Args)]
pub struct BenchArgs {
    #[arg(long, default_value = "libero-object")]
    pub suite: String,
    #[arg(long, default_value_t = 0)]
    pub task: usize,
    /// Episodes per measurement (init states 0..N-1); split across processes.
    #[arg(long, default_value_t = 10)]
    pub episodes: usize,
    /// Policy steps per episode (after the 10 wait steps).
    #[arg(long, default_value_t = 60)]
    pub steps: usize,
    /// Rounds; each round runs every configuration once, interleaved.
    #[arg(long, default_value_t = 1)]
    pub rounds: usize,
    /// The trained policy measured beside the zero policy (run with `--noise-scale 0`, as the
    /// README's main command runs it).
    #[arg(long, default_value = "checkpoints/geopredict-small-libero-object-3seeds")]
    pub checkpoint: PathBuf,
    #[arg(long, default_value = "reference")]
    pub stack: Stack,
    /// Where to write bench.json (default: results/bench_<UTC time>).
    #[arg(long)]
    pub out: Option<PathBuf>,
}

/// The flags of a run, parsed as the CLI's top level parses them (it flattens [`RunArgs`]).
#[derive(Debug, clap::Parser)]
struct RunFlags {
    #[command(flatten)]
    run: crate::run::spec::RunArgs,
}

#[derive(Debug, Clone, Serialize)]
pub struct Measurement {
    pub runner: String,
    pub processes: usize,
    pub round: usize,
    pub env_steps: usize,
    pub seconds: f64,
    pub steps_per_s: f64,
    /// Harness runs: camera frames rendered per episode (the workers' own count), recordings
    /// kept, and seconds spent in policy calls.
    pub frames_per_episode: Option<f64>,
    pub recordings: Option<usize>,
    pub policy_seconds: Option<f64>,
}

#[derive(Debug, Deserialize)]
struct PlainLoopOutput {
    steps: usize,
    start: f64,
    end: f64,
}

const OPENPI_LOOP: &str = "openpi client loop";
const READ_ONLY: &str = "read-only loop";
const FLOOR: &str = "physics floor";
const ZERO: &str = "geopredict-eval zero";

pub fn run(args: &BenchArgs) -> Result<()> {
    let suite = crate::protocol::resolve_suites(&args.suite)?;
    if suite.len() != 1 {
        bail!("bench runs one suite, not the group {}", args.suite);
    }
    let suite = &suite[0];
    if args.episodes < 2 {
        bail!("--episodes must be at least 2 (two processes split them)");
    }
    let checkpoint = if args.checkpoint.is_absolute() { args.checkpoint.clone() } else { pyenv::project_root().join(&args.checkpoint) };
    if !checkpoint.join("config.json").is_file() {
        bail!("--checkpoint {}: no config.json there; pass a GeoPredict or pi0 checkpoint folder", checkpoint.display());
    }
    let trained = format!("geopredict-eval {}", checkpoint.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default());
    let python = pyenv::ensure(args.stack)?;
    let out = args.out.clone().unwrap_or_else(|| {
        pyenv::project_root().join("results").join(format!(
            "bench_{}",
            crate::results::stamp::utc_iso(crate::results::stamp::unix_now()).replace(':', "")
        ))
    });
    std::fs::create_dir_all(&out)?;
    let protocol = crate::protocol::Protocol::load("openpi")?;
    let trials = protocol.default_trials;
    let rerun_max = (3 * args.episodes).div_ceil(trials);
    let mut rows = Vec::new();
    for round in 0..args.rounds {
        for processes in [1usize, 2] {
            let inits: Vec<usize> = (0..args.episodes).collect();
            let chunks: Vec<Vec<usize>> = (0..processes).map(|p| inits.iter().copied().filter(|i| i % processes == p).collect()).collect();
            for (runner, mode) in [(OPENPI_LOOP, "openpi"), (READ_ONLY, "read"), (FLOOR, "floor")] {
                let (steps, secs) = plain_python(&python, &suite.benchmark, args.task, &chunks, args.steps, protocol.render_size, protocol.wait_steps, mode)?;
                rows.push(measurement(runner, processes, round, steps, secs));
                eprintln!("{}", describe(rows.last().unwrap()));
            }
            for (runner, policy) in [(ZERO, None), (trained.as_str(), Some(checkpoint.as_path()))] {
                let dir = out.join(format!("{}-r{round}-w{processes}", if policy.is_some() { "trained" } else { "zero" }));
                rows.push(harness(args, &dir, processes, protocol.wait_steps as usize, rerun_max, policy, runner, round)?);
                eprintln!("{}", describe(rows.last().unwrap()));
            }
        }
    }
    let report = serde_json::json!({
        "machine": machine(),
        "suite": args.suite, "task": args.task, "episodes": args.episodes, "policy_steps": args.steps,
        "render_size": protocol.render_size, "stack": args.stack.name(), "rerun_max": rerun_max,
        "checkpoint": checkpoint,
        "measurements": rows,
    });
    crate::results::records::write_atomic(&out.join("bench.json"), serde_json::to_string_pretty(&report)?.as_bytes())?;
    println!("{} ({} episodes of {} steps after {} wait steps; recordings: --rerun failures --rerun-max {rerun_max})\n", machine(), args.episodes, args.steps, protocol.wait_steps);
    println!("| runner | processes | round | env steps | seconds | env-steps/s | ms/step | frames/episode | recordings | policy s |\n|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|");
    for r in &rows {
        let opt = |v: Option<String>| v.unwrap_or_else(|| "-".into());
        println!(
            "| {} | {} | {} | {} | {:.1} | {:.2} | {:.1} | {} | {} | {} |",
            r.runner,
            r.processes,
            r.round,
            r.env_steps,
            r.seconds,
            r.steps_per_s,
            1000.0 / r.steps_per_s,
            opt(r.frames_per_episode.map(|f| format!("{f:.1}"))),
            opt(r.recordings.map(|n| n.to_string())),
            opt(r.policy_seconds.map(|s| format!("{s:.1}")))
        );
    }
    println!();
    for processes in [1, 2] {
        let of = |runner: &str| rows.iter().filter(|r| r.runner == runner && r.processes == processes).collect::<Vec<_>>();
        let mean = |runner: &str| of(runner).iter().map(|r| r.steps_per_s).sum::<f64>() / of(runner).len() as f64;
        let (plain, read_only, floor) = (mean(OPENPI_LOOP), mean(READ_ONLY), mean(FLOOR));
        println!("{processes} process(es): {ZERO} / {OPENPI_LOOP} = {:.2}x; {trained} / {OPENPI_LOOP} = {:.2}x", mean(ZERO) / plain, mean(&trained) / plain);
        // The floor plus the policy's own time per env step, against the trained run's time per step.
        let t = of(&trained);
        let policy_per_step = t.iter().map(|r| r.policy_seconds.unwrap_or(0.0) / r.env_steps as f64).sum::<f64>() / t.len() as f64;
        let per_step = 1.0 / mean(&trained);
        println!(
            "{processes} process(es): {trained} at {:.1} ms/step = {:.2}x (physics floor {:.1} ms/step + its policy {:.1} ms/step), {:.2}x (read-only loop {:.1} ms/step + its policy)",
            1000.0 * per_step,
            per_step / (1.0 / floor + policy_per_step),
            1000.0 / floor,
            1000.0 * policy_per_step,
            per_step / (1.0 / read_only + policy_per_step),
            1000.0 / read_only,
        );
    }
    println!("bench.json: {}", out.join("bench.json").display());
    Ok(())
}

fn measurement(runner: &str, processes: usize, round: usize, env_steps: usize, seconds: f64) -> Measurement {
    Measurement {
        runner: runner.into(),
        processes,
        round,
        env_steps,
        seconds,
        steps_per_s: env_steps as f64 / seconds,
        frames_per_episode: None,
        recordings: None,
        policy_seconds: None,
    }
}

fn describe(m: &Measurement) -> String {
    format!("{} x{}: {} env steps in {:.1} s = {:.2} steps/s", m.runner, m.processes, m.env_steps, m.seconds, m.steps_per_s)
}

#[allow(clippy::too_many_arguments)]
fn plain_python(
    python: &PythonEnv,
    benchmark: &str,
    task: usize,
    chunks: &[Vec<usize>],
    steps: usize,
    render: usize,
    wait: u32,
    mode: &str,
) -> Result<(usize, f64)> {
    let script = pyenv::project_root().join("envs/python/tools/plain_loop.py");
    let children: Vec<_> = chunks
        .iter()
        .map(|inits| {
            Command::new(python.python())
                .arg(&script)
                .args(["--benchmark", benchmark, "--task", &task.to_string(), "--steps", &steps.to_string(), "--mode", mode])
                .args(["--render-size", &render.to_string(), "--wait-steps", &wait.to_string(), "--inits"])
                .args(inits.iter().map(|i| i.to_string()))
                .stdout(Stdio::piped())
                .stderr(Stdio::null())
                .spawn()
                .context("starting the plain Python loop")
        })
        .collect::<Result<_>>()?;
    let mut outs = Vec::new();
    for c in children {
        let o = c.wait_with_output()?;
        if !o.status.success() {
            bail!("plain Python loop failed ({})", o.status);
        }
        let line = String::from_utf8_lossy(&o.stdout).lines().last().unwrap_or("").to_string();
        outs.push(serde_json::from_str::<PlainLoopOutput>(&line).with_context(|| format!("plain loop printed {line:?}"))?);
    }
    let steps = outs.iter().map(|o| o.steps).sum();
    let start = outs.iter().map(|o| o.start).fold(f64::INFINITY, f64::min);
    let end = outs.iter().map(|o| o.end).fold(0.0, f64::max);
    Ok((steps, end - start))
}

#[allow(clippy::too_many_arguments)]
fn harness(
    args: &BenchArgs,
    out: &Path,
    workers: usize,
    wait_steps: usize,
    rerun_max: usize,
    checkpoint: Option<&Path>,
    runner: &str,
    round: usize,
) -> Result<Measurement> {
    // The flags a user would type, so the bench runs exactly what the CLI would.
    let mut flags = vec![
        "geopredict-eval".to_string(),
        format!("--suite={}", args.suite),
        format!("--tasks={}", args.task),
        format!("--trials={}", args.episodes),
        format!("--workers={workers}"),
        format!("--max-steps={}", args.steps),
        format!("--stack={}", args.stack),
        format!("--rerun-max={rerun_max}"),
        "--max-retries=0".into(),
        format!("--out={}", out.display()),
    ];
    match checkpoint {
        Some(c) => flags.extend(["--policy=geopredict".into(), format!("--checkpoint={}", c.display()), "--noise-scale=0".into()]),
        None => flags.push("--policy=zero".into()),
    }
    let run_args = RunFlags::try_parse_from(&flags).context("bench flags")?.run;
    let spec = run_args.lower()?;
    let eval = crate::run::evaluate(&spec, Arc::new(AtomicBool::new(false)), false)?;
    let end = crate::results::stamp::unix_now_f64();
    let records = crate::results::records::read_records(out)?;
    if eval.new_episodes != args.episodes {
        bail!("bench run finished {} of {} episodes", eval.new_episodes, args.episodes);
    }
    let (steps, start) = stepping_start(&records, wait_steps);
    let mut m = measurement(runner, workers, round, steps, end - start);
    let frames: u64 = records.iter().filter_map(|r| r.frames_rendered).sum();
    m.frames_per_episode = Some(frames as f64 / records.len() as f64);
    m.recordings = Some(std::fs::read_dir(out.join(crate::recording::RECORDINGS_DIR)).map(|d| d.count()).unwrap_or(0));
    m.policy_seconds = Some(eval.policy_seconds);
    Ok(m)
}

/// Env steps of the run's episodes, and when the first one's reset began (after its env
/// construction).
pub fn stepping_start(records: &[EpisodeRecord], wait_steps: usize) -> (usize, f64) {
    let steps = records.iter().map(|r| r.steps + wait_steps).sum();
    let start = records.iter().map(|r| r.started_at + r.env_build_s).fold(f64::INFINITY, f64::min);
    (steps, start)
}

fn machine() -> String {
    let cpu = std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|s| s.lines().find(|l| l.starts_with("model name")).map(|l| l.split(':').nth(1).unwrap_or("").trim().to_string()))
        .unwrap_or_default();
    let cores = std::thread::available_parallelism().map(|n| n.get()).unwrap_or(0);
    format!("{cpu}, {cores} cores")
}
