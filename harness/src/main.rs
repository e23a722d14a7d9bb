//! `geopredict-eval`: evaluate a policy on LIBERO (the default command) or one of the
//! subcommands. Exit codes: 0 done, 1 error (one line on stderr), 2 bad usage (clap),
//! 130 interrupted (finished episodes are kept; rerun the same command to resume).

use std::process::ExitCode;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

use anyhow::Result;
use clap::Parser;
use geopredict_harness::cli::{Cli, Command, GoldenDtype, PolicyCommand};
use geopredict_harness::{bench, run};

fn main() -> ExitCode {
    let cli = Cli::parse();
    match dispatch(cli) {
        Ok(code) => code,
        Err(e) => {
            eprintln!("error: {}", format!("{e:#}").replace('\n', " | "));
            ExitCode::from(1)
        }
    }
}

fn dispatch(cli: Cli) -> Result<ExitCode> {
    match cli.command {
        None => {
            let spec = cli.run.lower()?;
            evaluate(&spec)
        }
        Some(Command::ImportLibero(args)) => {
            let d = geopredict_harness::dataset::import::run(&args)?;
            println!("dataset: {} episodes, {} steps, {:.1} MB in {}", d.episodes.len(), d.total_steps, d.total_bytes as f64 / 1e6, args.out.display());
            Ok(ExitCode::SUCCESS)
        }
        Some(Command::Train(args)) => {
            let r = geopredict_harness::train::run(&args)?;
            let l = r.final_losses.map_or("-".into(), |l| format!("{:.4} (action {:.4}, track {:.4}, depth {:.4})", l[0], l[1], l[2], l[3]));
            println!("checkpoint {} at step {}: loss {l}, {:.1} samples/s, {:.0} s", args.out.display(), r.step, r.samples_per_s, r.wall_s);
            Ok(ExitCode::SUCCESS)
        }
        Some(Command::Replay(args)) => {
            let eps = geopredict_harness::train::replay::run(&args)?;
            let n = eps.len() as f64;
            let mae: Vec<String> = (0..7).map(|d| format!("{:.3}", eps.iter().map(|e| e.mae[d]).sum::<f64>() / n)).collect();
            println!("replay: {} episodes, mean |error| of the executed actions per dim [{}], gripper sign {:.1} %", eps.len(), mae.join(", "), 100.0 * eps.iter().map(|e| e.gripper_agree).sum::<f64>() / n);
            Ok(ExitCode::SUCCESS)
        }
        Some(Command::Record(args)) => {
            let spec = args.lower()?;
            evaluate(&spec)
        }
        Some(Command::Summarize { dir }) => {
            let s = geopredict_harness::results::summary::write_summary(&dir)?;
            print!("{}", s.markdown());
            Ok(ExitCode::SUCCESS)
        }
        Some(Command::Merge(args)) => {
            let m = geopredict_harness::nightly::merge::run(&args)?;
            print!("{}", m.summary.markdown());
            println!("\nmerged {} episodes from {} folders into {}", m.episodes, args.dirs.len(), args.out.display());
            if !m.missing.is_empty() || !m.missing_shards.is_empty() {
                eprintln!(
                    "warning: partial merge: {} planned episodes of the given shards have no record, and shards [{}] are missing (run.json lists both)",
                    m.missing.len(),
                    m.missing_shards.join(", ")
                );
            }
            Ok(ExitCode::SUCCESS)
        }
        Some(Command::Preflight(args)) => {
            let o = geopredict_harness::nightly::preflight::run(&args)?;
            if args.write_golden {
                println!("preflight: wrote the fingerprints of {} init states into {}", o.checked, o.golden_dir.display());
            } else {
                println!("preflight: all {} settled first observations match {} ({} stack)", o.checked, o.golden_dir.display(), args.stack.name());
            }
            Ok(ExitCode::SUCCESS)
        }
        Some(Command::Report(args)) => geopredict_harness::nightly::report::run(&args),
        Some(Command::Setup { stack, viewer, ray }) => {
            let env = geopredict_envs::pyenv::ensure(stack)?;
            println!("{} stack ready in {}", stack, env.venv.display());
            if viewer {
                let venv = geopredict_envs::pyenv::ensure_viewer()?;
                println!("viewer ready: {}", venv.join("bin").join("rerun").display());
            }
            if ray {
                let venv = geopredict_envs::pyenv::ensure_ray()?;
                println!("ray ready: {}", venv.join("bin").join("python").display());
            }
            Ok(ExitCode::SUCCESS)
        }
        Some(Command::Serve(args)) => {
            geopredict_harness::openpi_ws::server::run(&args)?;
            Ok(ExitCode::SUCCESS)
        }
        Some(Command::Bench(args)) => {
            bench::run(&args)?;
            Ok(ExitCode::SUCCESS)
        }
        Some(Command::Policy(PolicyCommand::Golden { dir, dtype })) => {
            let report = match dtype {
                GoldenDtype::F32 => geopredict_policy::golden::run(&dir)?,
                GoldenDtype::F64 => geopredict_policy::golden::run_as(&dir, candle_core::DType::F64)?,
            };
            println!("{report}");
            Ok(if report.all_within() { ExitCode::SUCCESS } else { ExitCode::from(1) })
        }
        Some(Command::Policy(PolicyCommand::RenderDepth { input, output })) => {
            geopredict_policy::geopredict::rasterizer::render_file(&input, &output)?;
            Ok(ExitCode::SUCCESS)
        }
        Some(Command::Policy(PolicyCommand::InitGeopredict { pi0_dir, out_dir, seed })) => {
            let geo = geopredict_policy::config::GeoConfig::paper();
            geopredict_policy::train::init_geopredict(&pi0_dir, &out_dir, &geo, seed)?;
            println!("wrote {} (pi0 weights + GeoPredict tensors from seed {seed})", out_dir.display());
            Ok(ExitCode::SUCCESS)
        }
        Some(Command::Policy(PolicyCommand::Inspect { dir })) => {
            let (lines, complete) = geopredict_policy::io::layout::inspect(&dir)?;
            for l in lines {
                println!("{l}");
            }
            Ok(if complete { ExitCode::SUCCESS } else { ExitCode::from(1) })
        }
        Some(Command::Policy(PolicyCommand::Tokenize { tokenizer, prompt, max_len, text })) => {
            let tok = geopredict_policy::io::tokenizer::Tokenizer::from_file(&tokenizer)?;
            for t in &text {
                let line = if prompt {
                    let (ids, mask) = tok.tokenize_prompt(t, max_len);
                    serde_json::json!({"text": t, "ids": ids, "mask": mask})
                } else {
                    serde_json::json!({"text": t, "ids": tok.encode(t)})
                };
                println!("{line}");
            }
            Ok(ExitCode::SUCCESS)
        }
        Some(Command::Worker { stack, venv }) => {
            geopredict_envs::worker::run(&geopredict_envs::pyenv::PythonEnv { stack, venv })?;
            Ok(ExitCode::SUCCESS)
        }
    }
}

fn evaluate(spec: &geopredict_harness::run::spec::RunSpec) -> Result<ExitCode> {
    let interrupted = Arc::new(AtomicBool::new(false));
    let flag = interrupted.clone();
    ctrlc::set_handler(move || flag.store(true, Ordering::SeqCst))?;
    let eval = run::evaluate(spec, interrupted, true)?;
    print!("{}", eval.summary.markdown());
    if let Some(d) = &eval.dataset {
        println!(
            "\ndataset: {} episodes, {} steps, {:.1} MB ({:.0} kB per step) in {}",
            d.episodes.len(),
            d.total_steps,
            d.total_bytes as f64 / 1e6,
            d.total_bytes as f64 / 1e3 / d.total_steps.max(1) as f64,
            spec.out.display()
        );
    }
    println!("\nresults: {}", spec.out.display());
    if eval.interrupted {
        eprintln!("interrupted: finished episodes are in {}; rerun the same command with --out to resume", spec.out.display());
        return Ok(ExitCode::from(130));
    }
    if let Some(last) = &eval.all_infra {
        anyhow::bail!(
            "every episode this run finished ({}) failed as infra (last: {}); nothing was measured: fix the setup (worker logs in {}/workers/) and rerun the same command",
            eval.new_episodes,
            last.lines().last().unwrap_or(last),
            spec.out.display()
        );
    }
    Ok(ExitCode::SUCCESS)
}
