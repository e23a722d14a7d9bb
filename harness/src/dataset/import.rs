//! `geopredict-eval import-libero`: LIBERO's own HDF5 demonstrations (`*_demo.hdf5`) into the
//! dataset format of `record` (docs/dataset.md). One worker replays each demo's recorded
//! states in the task's env, renders both cameras with depth and reads the keypoints; the
//! recorded actions are kept as both `action` and `action_label`.

use std::path::PathBuf;
use std::time::Duration;

use anyhow::{bail, Context, Result};
use geopredict_envs::messages::{EnvSpec, FromWorker, ReplayRequest, ToWorker, WORKER_PROTOCOL_VERSION};
use geopredict_envs::pyenv::{self, Stack};
use indicatif::{ProgressBar, ProgressStyle};

use crate::dataset::{refuse_non_dataset, Buffer, DatasetInfo, DatasetWriter, EpisodeMeta};
use crate::protocol::{resolve_suites, Protocol};
use crate::workers::{Event, WorkerPool};

#[derive(Debug, clap::Args)]
pub struct ImportArgs {
    /// LIBERO demonstration files of one suite (`<task name>_demo.hdf5`).
    #[arg(required = true)]
    pub files: Vec<PathBuf>,
    /// The suite the files belong to: libero-spatial, libero-object, libero-goal, libero-long.
    #[arg(long)]
    pub suite: String,
    /// Dataset folder (an existing one is resumed: demos already there are skipped).
    #[arg(long)]
    pub out: PathBuf,
    /// Square render size of the cameras (LIBERO's demonstrations were recorded at 128).
    #[arg(long, default_value_t = 128)]
    pub image_size: usize,
    /// Protocol whose cameras and state layout the dataset uses.
    #[arg(long, default_value = "openpi")]
    pub protocol: String,
    #[arg(long, default_value = "reference")]
    pub stack: Stack,
}

/// A single worker's answer, or its failure as one error.
fn answer(pool: &WorkerPool, what: &str) -> Result<FromWorker> {
    loop {
        match pool.recv_timeout(Duration::from_secs(3600)) {
            Some(Event::Message { msg: FromWorker::Failed { message }, .. }) => {
                bail!("{what}: {}", message.lines().last().unwrap_or(&message))
            }
            Some(Event::Message { msg, .. }) => return Ok(msg),
            Some(Event::Lost { reason, .. }) => bail!("{what}: the env worker died ({reason}; log in workers/worker-0.log)"),
            None => bail!("{what}: no answer from the env worker in an hour"),
        }
    }
}

pub fn run(args: &ImportArgs) -> Result<DatasetInfo> {
    let suites = resolve_suites(&args.suite)?;
    let [suite] = suites.as_slice() else { bail!("--suite {} names several suites; import one suite's files at a time", args.suite) };
    let protocol = Protocol::load(&args.protocol)?;
    for f in &args.files {
        if !f.is_file() {
            bail!("{} does not exist or is not a file", f.display());
        }
    }
    refuse_non_dataset(&args.out)?;
    let files: Vec<PathBuf> = args.files.iter().map(|f| std::fs::canonicalize(f).unwrap_or_else(|_| f.clone())).collect();
    let writer = DatasetWriter::open(&args.out, protocol.state)?;
    let policy = "libero-hdf5";
    let write_index = || writer.write_index(args.image_size, &protocol.cameras, policy, &protocol.hash());
    write_index()?;
    let python = pyenv::ensure(args.stack).context("preparing the Python environment")?;
    let mut pool = WorkerPool::spawn(1, &python, &args.out.join("workers"))?;
    let result = (|| -> Result<()> {
        match answer(&pool, "starting the env worker")? {
            FromWorker::Hello(h) if h.protocol_version == WORKER_PROTOCOL_VERSION => {}
            _ => bail!("the env worker speaks another protocol; rebuild"),
        }
        let mut jobs = Vec::new();
        for file in &files {
            pool.send(0, &ToWorker::IdentifyDemos { benchmark: suite.benchmark.clone(), file: file.clone() });
            match answer(&pool, &format!("reading {}", file.display()))? {
                FromWorker::DemoFile { task_index, demos } => jobs.extend((0..demos.len()).map(|d| (file.clone(), task_index, d, demos[d].clone()))),
                other => bail!("unexpected answer {other:?}"),
            }
        }
        let bar = ProgressBar::new(jobs.len() as u64);
        bar.set_style(ProgressStyle::with_template("{bar:30} {pos}/{len} demos, {elapsed} elapsed, ETA {eta}").expect("valid template"));
        for (file, task_index, demo_index, demo) in jobs {
            let key = format!("{}_task{task_index:02}_demo{demo_index:02}", suite.name);
            if writer.has(&key) {
                bar.inc(1);
                continue;
            }
            let env = EnvSpec {
                benchmark: suite.benchmark.clone(),
                task_index,
                render_size: args.image_size,
                cameras: protocol.cameras.clone(),
                hard_reset: false,
                fast_render: protocol.fast_render,
                init_states_file: None,
                instruction_task: None,
                bddl_instruction: suite.bddl_instruction(),
            };
            pool.send(0, &ToWorker::Replay(ReplayRequest { env, file: file.clone(), demo_index }));
            let FromWorker::Replayed(r) = answer(&pool, &format!("replaying {} {demo}", file.display()))? else {
                bail!("unexpected answer to a replay")
            };
            let actions: Vec<[f32; 7]> = r.actions.iter().map(|a| a.map(|v| v as f32)).collect();
            let name = file.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
            let meta = EpisodeMeta {
                key,
                suite: suite.name.clone(),
                benchmark: suite.benchmark.clone(),
                task_index,
                task_name: r.task.name.clone(),
                instruction: r.task.instruction.clone(),
                init_state_index: demo_index,
                seed: 0,
                steps: 0,
                cameras: protocol.cameras.clone(),
                bytes: 0,
                source: format!("libero-hdf5:{name}#{}", r.demo),
                success: true,
            };
            writer.write(&Buffer { meta, obs: r.observations, labels: actions.clone(), actions })?;
            bar.inc(1);
        }
        bar.finish_and_clear();
        Ok(())
    })();
    pool.shutdown();
    result?;
    write_index()
}
