//! `geopredict-eval bench`: env-steps/s through geopredict-eval (zero policy) beside a plain
//! Python loop over the same env, task, init states, cameras and render settings, with 1 and
//! 2 processes, interleaved in one run so both sides see the same machine load.
//!
//! Both sides count wait steps plus policy steps, and time from the first reset to the last
//! step, env construction excluded.

use std::path::Path;
use std::process::{Command, Stdio};
use std::sync::atomic::AtomicBool;
use std::sync::Arc;

use anyhow::{bail, Context, Result};
use geopredict_envs::pyenv::{self, PythonEnv};
use serde::{Deserialize, Serialize};

use crate::cli::BenchArgs;
use clap::Parser;
use crate::records::EpisodeRecord;

#[derive(Debug, Clone, Serialize)]
pub struct Measurement {
    pub runner: String,
    pub processes: usize,
    pub round: usize,
    pub env_steps: usize,
    pub seconds: f64,
    pub steps_per_s: f64,
}

#[derive(Debug, Deserialize)]
struct PlainLoopOutput {
    steps: usize,
    start: f64,
    end: f64,
}

pub fn run(args: &BenchArgs) -> Result<()> {
    let suite = crate::protocol::resolve_suites(&args.suite)?;
    if suite.len() != 1 {
        bail!("bench runs one suite, not the group {}", args.suite);
    }
    let suite = &suite[0];
    if args.episodes < 2 {
        bail!("--episodes must be at least 2 (two processes split them)");
    }
    let python = pyenv::ensure(args.stack)?;
    let out = args.out.clone().unwrap_or_else(|| {
        pyenv::project_root().join("results").join(format!(
            "bench_{}",
            crate::stamp::utc_iso(crate::stamp::unix_now()).replace(':', "")
        ))
    });
    std::fs::create_dir_all(&out)?;
    let protocol = crate::protocol::Protocol::load("openpi")?;
    let mut rows = Vec::new();
    for round in 0..args.rounds {
        for processes in [1usize, 2] {
            let inits: Vec<usize> = (0..args.episodes).collect();
            let chunks: Vec<Vec<usize>> = (0..processes).map(|p| inits.iter().copied().filter(|i| i % processes == p).collect()).collect();
            let (steps, secs) = plain_python(&python, &suite.benchmark, args.task, &chunks, args.steps, protocol.render_size, protocol.wait_steps)?;
            rows.push(measurement("plain-python", processes, round, steps, secs));
            eprintln!("{}", describe(rows.last().unwrap()));
            let (steps, secs) = harness(args, &out.join(format!("harness-r{round}-w{processes}")), processes, protocol.wait_steps as usize)?;
            rows.push(measurement("geopredict-eval", processes, round, steps, secs));
            eprintln!("{}", describe(rows.last().unwrap()));
        }
    }
    let report = serde_json::json!({
        "machine": machine(),
        "suite": args.suite, "task": args.task, "episodes": args.episodes, "policy_steps": args.steps,
        "render_size": protocol.render_size, "stack": args.stack.name(),
        "measurements": rows,
    });
    crate::records::write_atomic(&out.join("bench.json"), serde_json::to_string_pretty(&report)?.as_bytes())?;
    println!("| runner | processes | round | env steps | seconds | env-steps/s |\n|---|---:|---:|---:|---:|---:|");
    for r in &rows {
        println!("| {} | {} | {} | {} | {:.1} | {:.2} |", r.runner, r.processes, r.round, r.env_steps, r.seconds, r.steps_per_s);
    }
    for processes in [1, 2] {
        let mean = |runner: &str| {
            let v: Vec<f64> = rows.iter().filter(|r| r.runner == runner && r.processes == processes).map(|r| r.steps_per_s).collect();
            v.iter().sum::<f64>() / v.len() as f64
        };
        println!("{processes} process(es): geopredict-eval / plain Python = {:.3}", mean("geopredict-eval") / mean("plain-python"));
    }
    println!("bench.json: {}", out.join("bench.json").display());
    Ok(())
}

fn measurement(runner: &str, processes: usize, round: usize, env_steps: usize, seconds: f64) -> Measurement {
    Measurement { runner: runner.into(), processes, round, env_steps, seconds, steps_per_s: env_steps as f64 / seconds }
}

fn describe(m: &Measurement) -> String {
    format!("{} x{}: {} env steps in {:.1} s = {:.2} steps/s", m.runner, m.processes, m.env_steps, m.seconds, m.steps_per_s)
}

fn plain_python(
    python: &PythonEnv,
    benchmark: &str,
    task: usize,
    chunks: &[Vec<usize>],
    steps: usize,
    render: usize,
    wait: u32,
) -> Result<(usize, f64)> {
    let script = pyenv::project_root().join("envs/python/tools/plain_loop.py");
    let children: Vec<_> = chunks
        .iter()
        .map(|inits| {
            Command::new(python.python())
                .arg(&script)
                .args(["--benchmark", benchmark, "--task", &task.to_string(), "--steps", &steps.to_string()])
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

fn harness(args: &BenchArgs, out: &Path, workers: usize, wait_steps: usize) -> Result<(usize, f64)> {
    // The flags a user would type, so the bench runs exactly what the CLI would.
    let flags = [
        "geopredict-eval".to_string(),
        format!("--suite={}", args.suite),
        format!("--tasks={}", args.task),
        format!("--trials={}", args.episodes),
        format!("--workers={workers}"),
        "--policy=zero".into(),
        format!("--max-steps={}", args.steps),
        format!("--stack={}", args.stack),
        "--rerun=off".into(),
        "--video=off".into(),
        "--max-retries=0".into(),
        format!("--out={}", out.display()),
    ];
    let run_args = crate::cli::Cli::try_parse_from(&flags).context("bench flags")?.run;
    let spec = run_args.lower()?;
    let eval = crate::run::evaluate(&spec, Arc::new(AtomicBool::new(false)), false)?;
    let records = crate::records::read_records(out)?;
    if eval.new_episodes != args.episodes {
        bail!("bench run finished {} of {} episodes", eval.new_episodes, args.episodes);
    }
    Ok(stepping_span(&records, wait_steps))
}

/// Env steps and seconds from the first episode's first reset (after env construction) to
/// the last episode's end.
pub fn stepping_span(records: &[EpisodeRecord], wait_steps: usize) -> (usize, f64) {
    let steps = records.iter().map(|r| r.steps + wait_steps).sum();
    let start = records.iter().map(|r| r.started_at + r.env_build_s).fold(f64::INFINITY, f64::min);
    let end = records.iter().map(|r| r.started_at + r.env_build_s + r.wall_s).fold(0.0, f64::max);
    (steps, end - start)
}

fn machine() -> String {
    let cpu = std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|s| s.lines().find(|l| l.starts_with("model name")).map(|l| l.split(':').nth(1).unwrap_or("").trim().to_string()))
        .unwrap_or_default();
    let cores = std::thread::available_parallelism().map(|n| n.get()).unwrap_or(0);
    format!("{cpu}, {cores} cores")
}
