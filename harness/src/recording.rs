//! Per-episode Rerun recordings (`--rerun off|failures|all`) and videos (`--video ...`),
//! written on their own thread (videos encoded by a Python process per episode) so that
//! recording never holds up the episode loop, through a bounded queue (a slow disk slows the
//! run instead of filling memory). Each task keeps at most `--rerun-max` recordings and
//! `--video-max` videos (default 3): those of the lowest init states among the episodes that
//! qualify, so the kept set does not depend on worker count, order or resumes, and an episode
//! that cannot make the set is not recorded at all.
//!
//! Whether an episode is kept may be known only at its end (`failures`): such an episode runs
//! at the fast rate, rendering only what its policy reads, and the orchestrator re-simulates
//! it with every frame observed when it ends as one the set keeps ([`Capture::Deferred`]).
//!
//! Entity tree of one recording (timelines `sim_step`, the policy steps after the wait steps,
//! and `replan`, the index of the policy call):
//!
//! | entity | what |
//! |---|---|
//! | `world/cameras/{cam}` | `Transform3D`: camera pose in the world |
//! | `world/cameras/{cam}/image` | `Pinhole` (OpenCV axes, RDF) |
//! | `world/cameras/{cam}/image/rgb`, `.../depth` | `EncodedImage` (upright RGB, JPEG), `DepthImage` (millimetres, `meter` = 1000): the 3D view shows depth as a point cloud |
//! | `world/keypoints` | `Points3D`: the 8 keypoints (7 arm joints + end effector) |
//! | `world/keypoints/trajectories` | `LineStrips3D`: each keypoint's path over the last `TRAIL_STEPS` steps (the whole path once, at the end) |
//! | `policy/input/{key}` | `Image`: what the policy was fed at each replan |
//! | `policy/chunk` | `Tensor` `[horizon, 7]`: the action chunk of each replan |
//! | `world/predictions/tracks` | `LineStrips3D`: the policy's predicted future track of each keypoint (GeoPredict) |
//! | `world/cameras/{cam}/image/predicted_depth` | `DepthImage`: the policy's predicted depth, beside the real one |
//! | `predictions/depth_error/{cam}` | `Image` (f32 metres): per-pixel absolute error of the predicted depth |
//! | `actions/executed` | `Scalars` (7 series): the action executed at each step |
//! | `expert/phase` | `TextLog`: the scripted expert's plan phase at each step (`--policy expert`) |
//! | `episode/task` | `TextDocument`: suite, task, init state, instruction |
//! | `episode/outcome`, `episode/success` | `TextDocument`, `Scalars`: how it ended |

use std::collections::HashMap;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};
use std::process::{Child, ChildStdin, Command, Stdio};
use std::collections::BTreeSet;
use std::sync::mpsc::{sync_channel, Receiver, SyncSender};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;

use anyhow::{Context, Result};
use geopredict_envs::messages::{CameraObs, Observation};
use geopredict_policy::{PolicyImage, PredictedDepth, Predictions};
use serde::{Deserialize, Serialize};

/// Which episodes keep their recording.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum KeepRecordings {
    Off,
    /// Episodes that did not succeed (policy or infra failures).
    Failures,
    All,
}

pub const RECORDINGS_DIR: &str = "recordings";
pub const VIDEOS_DIR: &str = "videos";

/// Video frame rate: LIBERO's control rate (robosuite `control_freq` = 20 Hz), so a video
/// plays in simulated real time.
pub const VIDEO_FPS: u32 = 20;

/// What to record and where the encoder runs.
#[derive(Debug, Clone)]
pub struct RecordingConfig {
    pub rerun: KeepRecordings,
    pub video: KeepRecordings,
    /// Python with OpenCV (the LIBERO venv) for `envs/python/video_writer.py`.
    pub python: PathBuf,
    /// Stream every recorded episode to this viewer (gRPC URL) instead of writing .rrd files.
    pub connect: Option<String>,
    /// Recordings / videos kept per task (None: all).
    pub rerun_max: Option<usize>,
    pub video_max: Option<usize>,
    /// The protocol's cameras, in order (the first is the scene camera of the layout's point
    /// cloud and depth views), and the policy image keys they feed: what the layout names.
    pub cameras: Vec<String>,
    pub policy_inputs: Vec<String>,
    /// The policy renders its predicted depth (`--predicted-depth`): the layout shows it and
    /// its error beside the real depth.
    pub predicted_depth: bool,
}

/// Messages the recorder may fall behind by before `send` blocks (each step carries the
/// cameras: ~1 MB at 256 px).
const QUEUE_CAPACITY: usize = 64;

/// Steps of each keypoint's trail shown at a time (5 s at LIBERO's 20 Hz): logging the whole
/// path at every step would grow a recording with the square of the episode length.
const TRAIL_STEPS: usize = 100;

/// Every this many pixels per axis the scene camera's RGB-D frame becomes a coloured point
/// (64 x 64 points at 256 px), at each replan: the scene as the policy saw it when it chose.
const CLOUD_STRIDE: usize = 4;
/// Points farther than this from the camera (the background) are left out of the cloud.
const CLOUD_MAX_DEPTH_M: f32 = 3.5;
/// Real keypoint paths thin and blue, predicted future tracks thicker and orange: told apart
/// at a glance without a legend.
const REAL_PATH_COLOR: [u8; 3] = [70, 130, 230];
const PREDICTED_COLOR: [u8; 3] = [255, 140, 0];
/// Where the action plot marks a new chunk (actions are normalised to [-1, 1]).
const CHUNK_MARK_Y: f64 = 1.1;

/// The layout every recording opens with, sent first in its file or stream. A recording
/// answers "why did this episode end as it did": the 3D scene is large, the task and outcome
/// are text beside it, the policy's inputs at the replan under the cursor and real beside
/// predicted depth are side by side, and the executed actions run under the scene with each
/// new chunk marked. Views are never auto-added, so nothing shows twice. The time panel
/// follows the data, so a finished file opens at its last step.
pub fn episode_blueprint(cameras: &[String], policy_inputs: &[String], predicted_depth: bool) -> rerun::blueprint::Blueprint {
    use rerun::blueprint::components::{PanelState, PlayState};
    use rerun::blueprint::{Blueprint, BlueprintPanel, ContainerLike, Horizontal, SelectionPanel, Spatial2DView, Spatial3DView, TextDocumentView, TimePanel, TimeSeriesView, Vertical};
    // The camera images and depth maps have their own views; in 3D the RGB cloud shows them.
    let mut contents = vec!["+ /world/**".to_string()];
    for cam in cameras {
        for image in ["rgb", "depth", "predicted_depth"] {
            contents.push(format!("- /world/cameras/{cam}/image/{image}"));
        }
    }
    let scene = Spatial3DView::new("scene: RGB-D points, keypoints (blue paths), predicted tracks (orange)").with_origin("/world").with_contents(contents);
    let actions = TimeSeriesView::new("executed actions (dots: a new chunk starts)").with_origin("/actions");
    let summary = TextDocumentView::new("episode").with_origin("/episode/summary");
    let inputs: Vec<ContainerLike> = policy_inputs.iter().map(|k| Spatial2DView::new(format!("policy input {k}")).with_origin(format!("/policy/input/{k}")).into()).collect();
    let mut right: Vec<ContainerLike> = vec![summary.into(), Horizontal::new(inputs).into()];
    if let Some(cam) = cameras.first() {
        let image = format!("/world/cameras/{cam}/image");
        let mut depth: Vec<ContainerLike> = vec![Spatial2DView::new(format!("{cam} depth")).with_origin(image.as_str()).with_contents([format!("+ {image}/depth")]).into()];
        if predicted_depth {
            depth.push(Spatial2DView::new(format!("{cam} predicted depth")).with_origin(image.as_str()).with_contents([format!("+ {image}/predicted_depth")]).into());
            depth.push(Spatial2DView::new("|predicted - real| depth").with_origin(format!("/predictions/depth_error/{cam}")).into());
        }
        right.push(Horizontal::new(depth).into());
    }
    let shares = if right.len() == 3 { vec![1.0, 2.0, 2.0] } else { vec![1.0, 2.0] };
    let left = Vertical::new([scene.into(), actions.into()]).with_row_shares([3.0, 1.0]);
    Blueprint::new(Horizontal::new([left.into(), Vertical::new(right).with_row_shares(shares).into()]).with_column_shares([3.0, 2.0]))
        .with_auto_views(false)
        .with_auto_layout(false)
        .with_time_panel(TimePanel::new().with_timeline("sim_step").with_play_state(PlayState::Following))
        .with_blueprint_panel(BlueprintPanel::new().with_state(PanelState::Collapsed))
        .with_selection_panel(SelectionPanel::new().with_state(PanelState::Collapsed))
}

/// `--rerun-max` / `--video-max`: files kept per task, `None` for `all`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct KeepMax(pub Option<usize>);

/// Parses a count or `all`.
pub fn parse_keep_max(s: &str) -> std::result::Result<KeepMax, String> {
    match s {
        "all" => Ok(KeepMax(None)),
        n => n.parse().map(|n| KeepMax(Some(n))).map_err(|_| format!("{n:?} is not a count or `all`")),
    }
}

impl RecordingConfig {
    pub fn any(&self) -> bool {
        self.rerun != KeepRecordings::Off || self.video != KeepRecordings::Off
    }
}

fn keeps(keep: KeepRecordings, success: bool) -> bool {
    match keep {
        KeepRecordings::Off => false,
        KeepRecordings::Failures => !success,
        KeepRecordings::All => true,
    }
}

const KEYPOINT_LABELS: [&str; 8] = ["joint1", "joint2", "joint3", "joint4", "joint5", "joint6", "joint7", "eef"];

/// The name shared by one episode's files: `<suite>_task<TT>_init<II>`, unique in a run folder.
pub fn episode_file_stem(suite: &str, task_index: usize, init_state_index: usize) -> String {
    format!("{}_init{init_state_index:02}", task_file_prefix(suite, task_index))
}

fn task_file_prefix(suite: &str, task_index: usize) -> String {
    format!("{suite}_task{task_index:02}")
}

/// Which episodes of each task keep a file of one kind (recording or video): the
/// `max` lowest init states among those that qualified.
struct Budget {
    max: Option<usize>,
    dir: PathBuf,
    ext: &'static str,
    kept: HashMap<String, BTreeSet<usize>>,
}

impl Budget {
    /// Reads what a resumed folder already keeps.
    fn new(max: Option<usize>, dir: PathBuf, ext: &'static str) -> Self {
        let mut kept: HashMap<String, BTreeSet<usize>> = HashMap::new();
        for entry in std::fs::read_dir(&dir).into_iter().flatten().flatten() {
            let name = entry.file_name().to_string_lossy().into_owned();
            let Some(stem) = name.strip_suffix(ext) else { continue };
            if let Some((task, init)) = stem.rsplit_once("_init").and_then(|(t, i)| Some((t, i.parse::<usize>().ok()?))) {
                kept.entry(task.to_string()).or_default().insert(init);
            }
        }
        Budget { max, dir, ext, kept }
    }

    /// Whether an episode could still make its task's set (if not, it is not recorded).
    fn may_keep(&self, task: &str, init: usize) -> bool {
        match (self.max, self.kept.get(task)) {
            (Some(0), _) => false,
            (None, _) | (_, None) => true,
            (Some(max), Some(k)) => k.len() < max || k.last().is_some_and(|&last| init < last),
        }
    }

    /// Adds a kept episode and deletes the files that fell out of the set.
    fn keep(&mut self, task: &str, init: usize) -> Result<()> {
        let k = self.kept.entry(task.to_string()).or_default();
        k.insert(init);
        while self.max.is_some_and(|m| k.len() > m) {
            let last = k.pop_last().expect("over a positive count");
            let path = self.dir.join(format!("{task}_init{last:02}{}", self.ext));
            std::fs::remove_file(&path).with_context(|| format!("removing {} (over the per-task budget)", path.display()))?;
        }
        Ok(())
    }
}

/// The per-task sets of both kinds of file, shared by the recorder thread (which keeps and
/// deletes files) and the orchestrator (which asks whether an episode could still make one).
struct Budgets {
    rrd: Budget,
    video: Budget,
}

/// How an episode is captured for the recordings and videos.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Capture {
    /// No file or stream can keep it: it runs at the fast rate and nothing is sent.
    None,
    /// Recorded as it runs, every step observed: a viewer stream, `all`, a RoboCasa trial,
    /// `--render-every-step`.
    Live,
    /// Runs at the fast rate keeping its actions, and is re-simulated with every frame observed
    /// if it ends as one the set keeps (`failures`).
    Deferred,
}

/// What the recorder thread is told. Episodes are told apart by an id the orchestrator picks.
pub enum RecorderMsg {
    /// Files are named by [`episode_file_stem`] of these.
    Start { id: u64, suite: String, task_index: usize, init_state_index: usize, description: String },
    /// The observation after `sim_step` policy steps, and the action that led to it.
    /// `phase`: the scripted expert's plan phase that chose the action (expert runs only).
    Step { id: u64, sim_step: i64, obs: Box<Observation>, executed: Option<Vec<f32>>, phase: Option<String> },
    Replan { id: u64, replan: i64, sim_step: i64, chunk: Vec<Vec<f32>>, inputs: Vec<PolicyImage>, predictions: Option<Box<Predictions>> },
    Finish { id: u64, outcome: String, success: bool },
    /// Forget an episode that will be rerun (worker failure).
    Discard { id: u64 },
}

pub struct Recorder {
    tx: SyncSender<RecorderMsg>,
    thread: JoinHandle<Result<()>>,
    cfg: RecordingConfig,
    budgets: Arc<Mutex<Budgets>>,
}

impl Recorder {
    pub fn spawn(cfg: RecordingConfig, run_dir: &Path) -> Result<Self> {
        let files = [(cfg.connect.is_none() && cfg.rerun != KeepRecordings::Off, RECORDINGS_DIR), (cfg.video != KeepRecordings::Off, VIDEOS_DIR)];
        for (writes, dir) in files {
            if writes {
                std::fs::create_dir_all(run_dir.join(dir))?;
            }
        }
        // A viewer gets every episode; files are budgeted.
        let rrd_max = if cfg.connect.is_some() { None } else { cfg.rerun_max };
        let budgets = Arc::new(Mutex::new(Budgets {
            rrd: Budget::new(rrd_max, run_dir.join(RECORDINGS_DIR), ".rrd"),
            video: Budget::new(cfg.video_max, run_dir.join(VIDEOS_DIR), ".mp4"),
        }));
        let (tx, rx) = sync_channel(QUEUE_CAPACITY);
        let run_dir = run_dir.to_path_buf();
        let (thread_cfg, thread_budgets) = (cfg.clone(), budgets.clone());
        let thread = std::thread::Builder::new().name("recorder".into()).spawn(move || record_loop(&thread_cfg, &run_dir, &thread_budgets, rx))?;
        Ok(Self { tx, thread, cfg, budgets })
    }

    /// How an episode starting now is captured. `deferrable`: its worker can re-simulate it
    /// exactly (a LIBERO env rendering only what is read); otherwise a keepable episode is
    /// recorded live. The budget may shrink before the episode ends (a lower init state kept
    /// meanwhile), never grow, so an episode told `None` could not have been kept.
    pub fn capture(&self, suite: &str, task_index: usize, init_state_index: usize, deferrable: bool) -> Capture {
        let task = task_file_prefix(suite, task_index);
        let b = self.budgets.lock().expect("recording budgets");
        let rrd = self.cfg.rerun != KeepRecordings::Off && b.rrd.may_keep(&task, init_state_index);
        let video = self.cfg.video != KeepRecordings::Off && b.video.may_keep(&task, init_state_index);
        if !rrd && !video {
            return Capture::None;
        }
        let known_now = (rrd && (self.cfg.rerun == KeepRecordings::All || self.cfg.connect.is_some())) || (video && self.cfg.video == KeepRecordings::All);
        if known_now || !deferrable {
            Capture::Live
        } else {
            Capture::Deferred
        }
    }

    /// Whether a finished episode of this outcome would be kept (a deferred one is then
    /// re-simulated for its recording).
    pub fn keeps_finished(&self, suite: &str, task_index: usize, init_state_index: usize, success: bool) -> bool {
        let task = task_file_prefix(suite, task_index);
        let b = self.budgets.lock().expect("recording budgets");
        (keeps(self.cfg.rerun, success) && b.rrd.may_keep(&task, init_state_index))
            || (keeps(self.cfg.video, success) && b.video.may_keep(&task, init_state_index))
    }

    pub fn send(&self, msg: RecorderMsg) {
        // A dead recorder thread reports its error from `close`.
        let _ = self.tx.send(msg);
    }

    /// Waits until every recording is on disk.
    pub fn close(self) -> Result<()> {
        drop(self.tx);
        self.thread.join().map_err(|_| anyhow::anyhow!("the recorder thread panicked"))?
    }
}

/// An episode being recorded: its Rerun stream and/or its video encoder.
struct Open {
    task: String,
    init: usize,
    rrd: Option<Rrd>,
    video: Option<Video>,
}

struct Rrd {
    rec: rerun::RecordingStream,
    /// `(partial, final)` file paths; `None` when streaming to a viewer.
    files: Option<(PathBuf, PathBuf)>,
    trajectories: Vec<Vec<[f32; 3]>>,
    replan: i64,
    /// The replan whose scene cloud was last logged.
    cloud_replan: i64,
    /// The task card, repeated under the outcome when the episode ends.
    description: String,
    /// The latest real depth per camera, to score predicted depth against.
    last_depth: HashMap<String, Vec<f32>>,
}

/// `video_writer.py` fed raw frames (the cameras side by side) on its stdin.
struct Video {
    /// Started with the first frame, when the frame size is known.
    encoder: Option<(Child, BufWriter<ChildStdin>)>,
    partial: PathBuf,
    path: PathBuf,
    height: usize,
}

fn record_loop(cfg: &RecordingConfig, run_dir: &Path, budgets: &Mutex<Budgets>, rx: Receiver<RecorderMsg>) -> Result<()> {
    let mut open: HashMap<u64, Open> = HashMap::new();
    for msg in rx {
        match msg {
            RecorderMsg::Start { id, suite, task_index, init_state_index, description } => {
                let (task, stem) = (task_file_prefix(&suite, task_index), episode_file_stem(&suite, task_index, init_state_index));
                let (rrd_may, video_may) = {
                    let b = budgets.lock().expect("recording budgets");
                    (b.rrd.may_keep(&task, init_state_index), b.video.may_keep(&task, init_state_index))
                };
                let rrd = if cfg.rerun == KeepRecordings::Off || !rrd_may {
                    None
                } else {
                    let builder = rerun::RecordingStreamBuilder::new("geopredict-eval")
                        .recording_name(stem.as_str())
                        .with_blueprint(episode_blueprint(&cfg.cameras, &cfg.policy_inputs, cfg.predicted_depth));
                    let (rec, files) = match &cfg.connect {
                        Some(url) => {
                            let rec = builder.connect_grpc_opts(url.clone()).with_context(|| format!("connecting to the viewer at {url}"))?;
                            (rec, None)
                        }
                        None => {
                            // Written under a temporary name; renamed when kept, deleted otherwise.
                            let path = run_dir.join(RECORDINGS_DIR).join(format!("{stem}.rrd"));
                            let partial = path.with_extension("rrd.partial");
                            let rec = builder.save(&partial).with_context(|| format!("creating {}", partial.display()))?;
                            (rec, Some((partial, path)))
                        }
                    };
                    rec.log_static("episode/task", &rerun::TextDocument::from_markdown(description.as_str()))?;
                    // On the timelines from their first step (the episode's first Step follows).
                    rec.set_time_sequence("sim_step", 0);
                    rec.set_time_sequence("replan", 0);
                    rec.log("episode/summary", &rerun::TextDocument::from_markdown(format!("## running\n\n{description}")))?;
                    rec.log_static("actions/new_chunk", &rerun::SeriesPoints::new().with_names(["new chunk"]).with_marker_sizes([3.0]).with_colors([[120, 120, 120]]))?;
                    Some(Rrd { rec, files, trajectories: vec![Vec::new(); 8], replan: 0, cloud_replan: -1, last_depth: HashMap::new(), description })
                };
                let video = (cfg.video != KeepRecordings::Off && video_may)
                    .then(|| Video::pending(run_dir.join(VIDEOS_DIR).join(format!("{stem}.mp4"))));
                if rrd.is_some() || video.is_some() {
                    open.insert(id, Open { task, init: init_state_index, rrd, video });
                }
            }
            RecorderMsg::Step { id, sim_step, obs, executed, phase } => {
                let Some(o) = open.get_mut(&id) else { continue };
                if let Some(v) = &mut o.video {
                    v.frame(&cfg.python, &obs)?;
                }
                if let Some(o) = &mut o.rrd {
                    o.rec.set_time_sequence("sim_step", sim_step);
                    o.rec.set_time_sequence("replan", o.replan);
                    log_observation(o, &obs)?;
                    if let Some(a) = executed {
                        o.rec.log("actions/executed", &rerun::Scalars::new(a.iter().map(|&v| v as f64)))?;
                    }
                    if let Some(phase) = phase {
                        o.rec.log("expert/phase", &rerun::TextLog::new(phase))?;
                    }
                }
            }
            RecorderMsg::Replan { id, replan, sim_step, chunk, inputs, predictions } => {
                if let Some(o) = open.get_mut(&id).and_then(|o| o.rrd.as_mut()) {
                    o.replan = replan;
                    o.rec.set_time_sequence("sim_step", sim_step);
                    o.rec.set_time_sequence("replan", replan);
                    for img in &inputs {
                        let image = rerun::Image::from_rgb24(img.rgb.clone(), [img.width as u32, img.height as u32]);
                        o.rec.log(format!("policy/input/{}", img.key), &image)?;
                    }
                    // The expert chooses each action as it goes: it has no chunk to show.
                    if !chunk.is_empty() {
                        let (h, w) = (chunk.len() as u64, chunk.first().map_or(0, |a| a.len()) as u64);
                        let flat: Vec<f32> = chunk.into_iter().flatten().collect();
                        let data = rerun::datatypes::TensorData::new(vec![h, w], rerun::datatypes::TensorBuffer::F32(flat.into()));
                        o.rec.log("policy/chunk", &rerun::Tensor::new(data).with_dim_names(["step", "action"]))?;
                        o.rec.log("actions/new_chunk", &rerun::Scalars::new([CHUNK_MARK_Y]))?;
                    }
                    if let Some(p) = predictions {
                        log_predictions(o, &p)?;
                    }
                }
            }
            RecorderMsg::Finish { id, outcome, success } => {
                if let Some(o) = open.remove(&id) {
                    if let Some(r) = &o.rrd {
                        r.rec.log("world/keypoints/trajectories", &real_paths(r.trajectories.clone()))?;
                        let mark = if success { "SUCCESS" } else { "FAILURE" };
                        r.rec.log("episode/summary", &rerun::TextDocument::from_markdown(format!("# {mark}\n\n**{outcome}**\n\n{}", r.description)))?;
                        r.rec.log("episode/outcome", &rerun::TextDocument::new(outcome))?;
                        r.rec.log("episode/success", &rerun::Scalars::new([if success { 1.0 } else { 0.0 }]))?;
                    }
                    let keep_rrd = o.rrd.is_some() && keeps(cfg.rerun, success);
                    let keep_video = o.video.is_some() && keeps(cfg.video, success);
                    let (task, init) = (o.task.clone(), o.init);
                    close(o, keep_rrd, keep_video)?;
                    let mut b = budgets.lock().expect("recording budgets");
                    if keep_rrd && cfg.connect.is_none() {
                        b.rrd.keep(&task, init)?;
                    }
                    if keep_video {
                        b.video.keep(&task, init)?;
                    }
                }
            }
            RecorderMsg::Discard { id } => {
                if let Some(o) = open.remove(&id) {
                    close(o, false, false)?;
                }
            }
        }
    }
    // Episodes still open when the run stops (interrupted): not finished, not kept.
    for (_, o) in open.drain() {
        close(o, false, false)?;
    }
    Ok(())
}

fn close(o: Open, keep_rrd: bool, keep_video: bool) -> Result<()> {
    if let Some(r) = o.rrd {
        r.rec.flush_blocking()?;
        drop(r.rec);
        if let Some((partial, path)) = &r.files {
            finish_file(partial, path, keep_rrd)?;
        }
    }
    if let Some(v) = o.video {
        v.close(keep_video)?;
    }
    Ok(())
}

/// Renames a finished file into place, or deletes it.
fn finish_file(partial: &Path, path: &Path, keep: bool) -> Result<()> {
    if keep {
        std::fs::rename(partial, path).with_context(|| format!("writing {}", path.display()))
    } else {
        let _ = std::fs::remove_file(partial);
        Ok(())
    }
}

impl Video {
    fn pending(path: PathBuf) -> Self {
        Video { encoder: None, partial: path.with_extension("partial.mp4"), path, height: 0 }
    }

    /// Appends one frame: the cameras side by side (all have the protocol's render size).
    fn frame(&mut self, python: &Path, obs: &Observation) -> Result<()> {
        let h = obs.cameras.first().map_or(0, |c| c.height);
        let w: usize = obs.cameras.iter().map(|c| c.width).sum();
        if self.encoder.is_none() {
            let script = geopredict_envs::pyenv::project_root().join("envs/python/video_writer.py");
            let mut child = Command::new(python)
                .arg(script)
                .args(["--width", &w.to_string(), "--height", &h.to_string(), "--fps", &VIDEO_FPS.to_string(), "--out"])
                .arg(&self.partial)
                .stdin(Stdio::piped())
                .stdout(Stdio::null())
                .spawn()
                .context("starting the video encoder")?;
            let stdin = BufWriter::new(child.stdin.take().expect("piped"));
            self.encoder = Some((child, stdin));
            self.height = h;
        }
        anyhow::ensure!(h == self.height, "camera frame height changed mid-episode");
        let (_, stdin) = self.encoder.as_mut().expect("started above");
        for r in 0..h {
            for cam in &obs.cameras {
                stdin.write_all(&cam.rgb[r * cam.width * 3..(r + 1) * cam.width * 3])?;
            }
        }
        Ok(())
    }

    fn close(self, keep: bool) -> Result<()> {
        let Some((mut child, stdin)) = self.encoder else { return Ok(()) };
        drop(stdin.into_inner().map_err(|e| e.into_error())?); // EOF: the encoder finishes the file
        let status = child.wait()?;
        if keep {
            anyhow::ensure!(status.success(), "the video encoder failed ({status}) on {}", self.path.display());
        }
        finish_file(&self.partial, &self.path, keep)
    }
}

fn log_observation(o: &mut Rrd, obs: &Observation) -> Result<()> {
    for cam in &obs.cameras {
        log_camera(&o.rec, cam)?;
        o.last_depth.insert(cam.name.clone(), cam.depth_m.clone());
    }
    // The scene as a cloud once per replan: every step would be ~15x the data for frames
    // the policy did not read.
    if o.cloud_replan != o.replan {
        if let Some(cam) = obs.cameras.iter().find(|c| !c.depth_m.is_empty()) {
            let (points, colors) = rgbd_points(cam, CLOUD_STRIDE);
            o.rec.log("world/scene/points", &rerun::Points3D::new(points).with_colors(colors).with_radii([rerun::Radius::new_scene_units(0.006)]))?;
            o.cloud_replan = o.replan;
        }
    }
    let points: Vec<[f32; 3]> = obs.keypoints.iter().map(|p| p.map(|v| v as f32)).collect();
    for (trail, p) in o.trajectories.iter_mut().zip(&points) {
        trail.push(*p);
    }
    // Eight labels in a few centimetres pile up: the joints are plain dots, the end effector
    // alone is named (its own entity: an entity with exactly one label shows it).
    if let Some(eef) = points.last() {
        o.rec.log("world/keypoints/eef", &rerun::Points3D::new([*eef]).with_labels(["eef"]).with_radii([0.014]).with_colors([[230, 40, 40]]))?;
    }
    o.rec.log("world/keypoints", &rerun::Points3D::new(points).with_labels(KEYPOINT_LABELS).with_show_labels(false).with_radii([0.01]).with_colors([REAL_PATH_COLOR]))?;
    let recent: Vec<Vec<[f32; 3]>> = o.trajectories.iter().map(|t| t[t.len().saturating_sub(TRAIL_STEPS)..].to_vec()).collect();
    o.rec.log("world/keypoints/trajectories", &real_paths(recent))?;
    Ok(())
}

fn real_paths(paths: Vec<Vec<[f32; 3]>>) -> rerun::LineStrips3D {
    rerun::LineStrips3D::new(paths).with_colors([REAL_PATH_COLOR]).with_radii([rerun::Radius::new_scene_units(0.003)])
}

/// The camera's RGB-D frame back-projected to world points with their pixel colours, every
/// `stride`-th pixel per axis, the background (beyond `CLOUD_MAX_DEPTH_M`) left out. rerun
/// colours a depth image's own cloud by a colour map only, which made the scene unreadable.
pub fn rgbd_points(cam: &CameraObs, stride: usize) -> (Vec<[f32; 3]>, Vec<[u8; 3]>) {
    let (k, t) = (cam.intrinsics, cam.cam_to_world);
    let (fx, fy, cx, cy) = (k[0][0] as f32, k[1][1] as f32, k[0][2] as f32, k[1][2] as f32);
    let (mut points, mut colors) = (Vec::new(), Vec::new());
    for v in (0..cam.height).step_by(stride) {
        for u in (0..cam.width).step_by(stride) {
            let i = v * cam.width + u;
            let d = cam.depth_m[i];
            if !(d > 0.0 && d < CLOUD_MAX_DEPTH_M) {
                continue;
            }
            // OpenCV camera axes (x right, y down, z forward), as cam_to_world expects.
            let c = [(u as f32 + 0.5 - cx) / fx * d, (v as f32 + 0.5 - cy) / fy * d, d];
            points.push(std::array::from_fn(|r| t[r][0] as f32 * c[0] + t[r][1] as f32 * c[1] + t[r][2] as f32 * c[2] + t[r][3] as f32));
            colors.push([cam.rgb[3 * i], cam.rgb[3 * i + 1], cam.rgb[3 * i + 2]]);
        }
    }
    (points, colors)
}

fn log_predictions(o: &Rrd, p: &Predictions) -> Result<()> {
    if !p.tracks.is_empty() {
        let labels = KEYPOINT_LABELS.iter().take(p.tracks.len()).copied();
        let tracks = rerun::LineStrips3D::new(p.tracks.clone()).with_labels(labels).with_show_labels(false).with_colors([PREDICTED_COLOR]);
        o.rec.log("world/predictions/tracks", &tracks.with_radii([rerun::Radius::new_scene_units(0.006)]))?;
        // Where each track ends: the policy's guess of the arm 50 steps ahead.
        let ends: Vec<[f32; 3]> = p.tracks.iter().filter_map(|t| t.last().copied()).collect();
        o.rec.log("world/predictions/track_ends", &rerun::Points3D::new(ends).with_colors([PREDICTED_COLOR]).with_radii([0.012]))?;
    }
    for d in &p.depth {
        let (w, h) = (d.width as u32, d.height as u32);
        o.rec.log(format!("world/cameras/{}/image/predicted_depth", d.camera), &depth_image(&d.depth_m, w, h))?;
        // As a depth map (metres, colour-mapped): a grey f32 image of errors under 1 m drew black.
        if let Some(err) = depth_error(d, o.last_depth.get(&d.camera)) {
            o.rec.log(format!("predictions/depth_error/{}", d.camera), &depth_image(&err, w, h))?;
        }
    }
    Ok(())
}

/// |predicted - real| per pixel, when the real depth of that camera has the predicted size.
fn depth_error(pred: &PredictedDepth, real: Option<&Vec<f32>>) -> Option<Vec<f32>> {
    let real = real.filter(|r| r.len() == pred.depth_m.len())?;
    Some(pred.depth_m.iter().zip(real).map(|(p, r)| (p - r).abs()).collect())
}

/// Metric depth as a `DepthImage` of u16 millimetres (up to 65 m; `meter` = 1000): a quarter
/// of f32 metres' size before compression.
fn depth_image(depth_m: &[f32], w: u32, h: u32) -> rerun::DepthImage {
    let mm: Vec<u8> = depth_m.iter().flat_map(|d| ((d * 1000.0).round().clamp(0.0, u16::MAX as f32) as u16).to_le_bytes()).collect();
    rerun::DepthImage::from_data_type_and_bytes(mm, [w, h], rerun::ChannelDatatype::U16).with_meter(1000.0)
}

fn log_camera(rec: &rerun::RecordingStream, cam: &CameraObs) -> Result<()> {
    let base = format!("world/cameras/{}", cam.name);
    let t = cam.cam_to_world;
    let translation = [t[0][3] as f32, t[1][3] as f32, t[2][3] as f32];
    // rerun's 3x3 matrices are column-major: pass the rotation's columns.
    let columns: [[f32; 3]; 3] = std::array::from_fn(|c| std::array::from_fn(|r| t[r][c] as f32));
    rec.log(base.as_str(), &rerun::Transform3D::from_translation_mat3x3(translation, columns))?;
    let k = cam.intrinsics;
    let (w, h) = (cam.width as u32, cam.height as u32);
    let pinhole = rerun::Pinhole::from_focal_length_and_resolution([k[0][0] as f32, k[1][1] as f32], [w as f32, h as f32])
        .with_principal_point([k[0][2] as f32, k[1][2] as f32])
        .with_camera_xyz(rerun::components::ViewCoordinates::RDF)
        // A small frustum: at the default (1 m) the agentview's covered the whole table.
        .with_image_plane_distance(0.12)
        .with_color([200, 200, 60]);
    rec.log(format!("{base}/image"), &pinhole)?;
    rec.log(format!("{base}/image/rgb"), &rerun::EncodedImage::from_file_contents(jpeg(&cam.rgb, w, h)?))?;
    // Cameras without depth (RoboCasa's wrist camera) send none.
    if !cam.depth_m.is_empty() {
        rec.log(format!("{base}/image/depth"), &depth_image(&cam.depth_m, w, h))?;
    }
    Ok(())
}

/// Quality of the camera frames in recordings: visually lossless, ~10x smaller than raw.
const JPEG_QUALITY: u8 = 90;

fn jpeg(rgb: &[u8], w: u32, h: u32) -> Result<Vec<u8>> {
    let mut out = Vec::new();
    image::codecs::jpeg::JpegEncoder::new_with_quality(&mut out, JPEG_QUALITY)
        .encode(rgb, w, h, image::ExtendedColorType::Rgb8)
        .context("encoding a camera frame as JPEG")?;
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rgbd_points_back_project_through_the_camera_pose_with_pixel_colours() {
        // A 4x4 camera 2 m above the origin looking straight down (OpenCV axes: z forward =
        // world -z, y down = world -y), f = 2 px, principal point at the centre.
        let (w, h) = (4, 4);
        let mut depth = vec![1.5f32; w * h];
        depth[5] = 9.0; // background: left out
        let rgb: Vec<u8> = (0..w * h).flat_map(|i| [i as u8, 100, 200]).collect();
        let cam = CameraObs {
            name: "top".into(),
            height: h,
            width: w,
            rgb,
            depth_m: depth,
            intrinsics: [[2.0, 0.0, 2.0], [0.0, 2.0, 2.0], [0.0, 0.0, 1.0]],
            cam_to_world: [[1.0, 0.0, 0.0, 0.0], [0.0, -1.0, 0.0, 0.0], [0.0, 0.0, -1.0, 2.0], [0.0, 0.0, 0.0, 1.0]],
        };
        let (points, colors) = rgbd_points(&cam, 1);
        assert_eq!(points.len(), 15, "the far pixel is dropped");
        // Pixel (u=2, v=2) is index 10: its centre is 0.5 px right and below the principal
        // point, 1.5 m along the axis: camera (0.375, 0.375, 1.5) -> world (0.375, -0.375, 0.5).
        let at = points.iter().zip(&colors).find(|(_, c)| c[0] == 10).unwrap();
        assert!((at.0[0] - 0.375).abs() < 1e-6 && (at.0[1] + 0.375).abs() < 1e-6 && (at.0[2] - 0.5).abs() < 1e-6, "{:?}", at.0);
        assert_eq!(*at.1, [10, 100, 200]);
        assert_eq!(rgbd_points(&cam, 2).0.len(), 4, "stride 2: every other pixel per axis");
    }

    /// Plays episodes of one task finishing in `order` (each kept), creating the file the
    /// recorder would, and returns the init states whose files remain.
    fn play(dir: &Path, max: Option<usize>, order: &[usize]) -> Vec<usize> {
        let mut b = Budget::new(max, dir.to_path_buf(), ".rrd");
        for &init in order {
            if b.may_keep("s_task00", init) {
                std::fs::write(dir.join(format!("{}.rrd", episode_file_stem("s", 0, init))), b"x").unwrap();
                b.keep("s_task00", init).unwrap();
            }
        }
        let mut left: Vec<usize> = std::fs::read_dir(dir)
            .unwrap()
            .flatten()
            .filter_map(|e| e.file_name().to_string_lossy().strip_prefix("s_task00_init")?.strip_suffix(".rrd")?.parse().ok())
            .collect();
        left.sort();
        left
    }

    #[test]
    fn the_budget_keeps_the_lowest_init_states_whatever_the_order_and_across_resumes() {
        for order in [vec![0, 1, 2, 3, 4, 5], vec![5, 3, 4, 1, 0, 2], vec![2, 5, 4, 0, 3, 1]] {
            let dir = tempfile::tempdir().unwrap();
            assert_eq!(play(dir.path(), Some(3), &order), [0, 1, 2], "{order:?}");
        }
        // Resumed: files of the first run count, later ones replace them only when lower.
        let dir = tempfile::tempdir().unwrap();
        assert_eq!(play(dir.path(), Some(2), &[7, 9]), [7, 9]);
        assert_eq!(play(dir.path(), Some(2), &[12, 3]), [3, 7]);
        let b = Budget::new(Some(2), dir.path().to_path_buf(), ".rrd");
        assert!(!b.may_keep("s_task00", 8) && b.may_keep("s_task00", 6) && b.may_keep("s_task01", 40));
        // `all` keeps everything, 0 nothing.
        let dir = tempfile::tempdir().unwrap();
        assert_eq!(play(dir.path(), None, &[4, 2, 9]), [2, 4, 9]);
        let dir = tempfile::tempdir().unwrap();
        assert_eq!(play(dir.path(), Some(0), &[4, 2]), Vec::<usize>::new());
        assert_eq!(parse_keep_max("all"), Ok(KeepMax(None)));
        assert_eq!(parse_keep_max("5"), Ok(KeepMax(Some(5))));
        assert!(parse_keep_max("many").is_err());
    }

    fn recorder(dir: &Path, rerun: KeepRecordings, video: KeepRecordings, connect: Option<&str>) -> Recorder {
        let cfg = RecordingConfig {
            rerun,
            video,
            python: "python3".into(),
            connect: connect.map(str::to_string),
            rerun_max: Some(2),
            video_max: Some(2),
            cameras: vec!["agentview".into()],
            policy_inputs: vec!["base_0_rgb".into()],
            predicted_depth: false,
        };
        Recorder::spawn(cfg, dir).unwrap()
    }

    #[test]
    fn an_episode_is_recorded_live_only_when_its_keeping_is_known_at_its_start() {
        use KeepRecordings::{All, Failures, Off};
        let dir = tempfile::tempdir().unwrap();
        let cases = [
            // (rerun, video, deferrable) -> capture of a task with room in its budget
            (Off, Off, true, Capture::None),
            (Failures, Off, true, Capture::Deferred),
            (Failures, Off, false, Capture::Live),
            (All, Off, true, Capture::Live),
            (Off, Failures, true, Capture::Deferred),
            (Failures, All, true, Capture::Live),
        ];
        for (rerun, video, deferrable, want) in cases {
            let r = recorder(dir.path(), rerun, video, None);
            assert_eq!(r.capture("s", 0, 5, deferrable), want, "{rerun:?} {video:?} deferrable {deferrable}");
            r.close().unwrap();
        }
        // A viewer stream shows episodes as they run.
        let r = recorder(dir.path(), Failures, Off, Some("rerun+http://127.0.0.1:1/proxy"));
        assert_eq!(r.capture("s", 0, 5, true), Capture::Live);
        r.close().unwrap();
        // A task whose budget holds two lower init states can keep nothing more: fast, unrecorded.
        for init in [1, 2] {
            std::fs::write(dir.path().join(RECORDINGS_DIR).join(format!("{}.rrd", episode_file_stem("s", 0, init))), b"x").unwrap();
        }
        let r = recorder(dir.path(), Failures, Off, None);
        assert_eq!(r.capture("s", 0, 5, true), Capture::None);
        assert_eq!(r.capture("s", 0, 0, true), Capture::Deferred, "a lower init state still makes the set");
        assert_eq!(r.capture("s", 1, 5, true), Capture::Deferred, "another task has its own budget");
        assert!(r.keeps_finished("s", 0, 0, false) && !r.keeps_finished("s", 0, 0, true), "failures only");
        assert!(!r.keeps_finished("s", 0, 5, false), "over the budget");
        r.close().unwrap();
    }
}
