//! Env worker processes as the orchestrator sees them: spawn, send, receive, replace.
//!
//! Each worker is this same binary run as `geopredict-eval worker`, with piped stdin/stdout
//! for frames and its stderr appended to `workers/worker-N.log` in the run folder. A reader
//! thread per worker turns its frames into [`Event`]s on one channel, so the orchestrator
//! waits on all workers at once.

use std::fs::{self, OpenOptions};
use std::io::{BufReader, BufWriter};
use std::os::unix::process::CommandExt;
use std::path::{Path, PathBuf};
use std::process::{Child, ChildStdin, Command, Stdio};
use std::sync::mpsc::{channel, Receiver, RecvTimeoutError, Sender};
use std::time::Duration;

use anyhow::{Context, Result};
use geopredict_envs::framing::{read_frame, write_frame};
use geopredict_envs::messages::{FromWorker, ToWorker};
use geopredict_envs::pyenv::PythonEnv;

pub enum Event {
    Message { worker: usize, generation: u64, msg: FromWorker },
    /// The worker's stdout ended or broke: it exited or crashed.
    Lost { worker: usize, generation: u64, reason: String },
}

struct Worker {
    child: Child,
    stdin: BufWriter<ChildStdin>,
    /// Incremented on every respawn, so events of a dead process are recognised and dropped.
    generation: u64,
}

pub struct WorkerPool {
    workers: Vec<Worker>,
    tx: Sender<Event>,
    rx: Receiver<Event>,
    /// The binary run as `<exe> worker`: geopredict-eval itself (tests pass its path).
    exe: PathBuf,
    python: PythonEnv,
    log_dir: PathBuf,
}

impl WorkerPool {
    /// Starts `count` workers of this same binary.
    /// Workers run this executable's `worker` command, or `$GEOPREDICT_WORKER_EXE`'s (a program
    /// that embeds the harness as a library, a test, names the geopredict-eval binary there).
    pub fn spawn(count: usize, python: &PythonEnv, log_dir: &Path) -> Result<Self> {
        let exe = match std::env::var_os("GEOPREDICT_WORKER_EXE") {
            Some(exe) if !exe.is_empty() => std::path::PathBuf::from(exe),
            _ => std::env::current_exe().context("locating the geopredict-eval binary")?,
        };
        Self::spawn_exe(&exe, count, python, log_dir)
    }

    /// Starts `count` workers of the geopredict-eval binary at `exe`.
    pub fn spawn_exe(exe: &Path, count: usize, python: &PythonEnv, log_dir: &Path) -> Result<Self> {
        fs::create_dir_all(log_dir)?;
        let (tx, rx) = channel();
        let mut pool =
            WorkerPool { workers: Vec::new(), tx, rx, exe: exe.to_path_buf(), python: python.clone(), log_dir: log_dir.to_path_buf() };
        for id in 0..count {
            let w = pool.start(id, 0)?;
            pool.workers.push(w);
        }
        Ok(pool)
    }

    fn start(&self, id: usize, generation: u64) -> Result<Worker> {
        let log = OpenOptions::new().create(true).append(true).open(self.log_dir.join(format!("worker-{id}.log")))?;
        let mut child = Command::new(&self.exe)
            .args(["worker", "--stack", self.python.stack.name(), "--venv"])
            .arg(&self.python.venv)
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .stderr(Stdio::from(log))
            // Own process group: Ctrl-C reaches the orchestrator only, which stops workers itself.
            .process_group(0)
            .spawn()
            .context("spawning an env worker")?;
        let stdin = BufWriter::new(child.stdin.take().expect("piped"));
        let mut stdout = BufReader::new(child.stdout.take().expect("piped"));
        let tx = self.tx.clone();
        std::thread::spawn(move || loop {
            match read_frame::<_, FromWorker>(&mut stdout) {
                Ok(Some(msg)) => {
                    if tx.send(Event::Message { worker: id, generation, msg }).is_err() {
                        return;
                    }
                }
                Ok(None) => {
                    let _ = tx.send(Event::Lost { worker: id, generation, reason: "worker exited".into() });
                    return;
                }
                Err(e) => {
                    let _ = tx.send(Event::Lost { worker: id, generation, reason: format!("{e:#}") });
                    return;
                }
            }
        });
        Ok(Worker { child, stdin, generation })
    }

    pub fn generation(&self, id: usize) -> u64 {
        self.workers[id].generation
    }

    pub fn log_path(&self, id: usize) -> PathBuf {
        self.log_dir.join(format!("worker-{id}.log"))
    }

    /// Sends a request. A worker that cannot take it (it died, its pipe broke) is killed, so
    /// the failure arrives as the `Lost` event of its reader thread, like any other death.
    pub fn send(&mut self, id: usize, msg: &ToWorker) {
        if write_frame(&mut self.workers[id].stdin, msg).is_err() {
            kill_group(&self.workers[id].child);
        }
    }

    /// Kills worker `id` (its whole process group: it may be stopped or mid-render) and starts
    /// a fresh one in its slot.
    pub fn replace(&mut self, id: usize) -> Result<()> {
        let old = &mut self.workers[id];
        kill_group(&old.child);
        let _ = old.child.wait();
        let generation = old.generation + 1;
        self.workers[id] = self.start(id, generation)?;
        Ok(())
    }

    pub fn recv_timeout(&self, timeout: Duration) -> Option<Event> {
        match self.rx.recv_timeout(timeout) {
            Ok(e) => Some(e),
            Err(RecvTimeoutError::Timeout) => None,
            Err(RecvTimeoutError::Disconnected) => None,
        }
    }

    pub fn try_recv(&self) -> Option<Event> {
        self.rx.try_recv().ok()
    }

    /// Asks every worker to stop, then makes sure they are gone.
    pub fn shutdown(mut self) {
        for w in &mut self.workers {
            let _ = write_frame(&mut w.stdin, &ToWorker::Shutdown);
        }
        for w in &mut self.workers {
            for _ in 0..50 {
                if matches!(w.child.try_wait(), Ok(Some(_))) {
                    break;
                }
                std::thread::sleep(Duration::from_millis(20));
            }
            kill_group(&w.child);
            let _ = w.child.wait();
        }
    }
}

/// SIGKILL to a worker's process group (each worker leads its own, see `start`).
fn kill_group(child: &Child) {
    // SAFETY: kill(2) on a process group this pool created; a group already gone gives ESRCH.
    unsafe {
        libc::kill(-(child.id() as i32), libc::SIGKILL);
    }
}
