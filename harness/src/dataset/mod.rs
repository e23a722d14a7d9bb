//! Demonstration datasets recorded through the harness (`geopredict-eval record`), and their
//! reader.
//!
//! A dataset folder is a run folder (`run.json`, `episodes.jsonl`, `summary.*`: what produced
//! it and the expert's success over every attempted episode, failures included) plus:
//!
//! | file | what |
//! |---|---|
//! | `episodes/<suite>_task<TT>_init<II>.safetensors` | one kept episode (a success; with `--expert-labels` any episode), tensors below |
//! | `dataset.json` | format, cameras, image size, control rate, and the episode list (rebuilt from the files after every run) |
//!
//! Tensors of an episode of `T` steps (frame t is the observation before action t; all images
//! upright, row 0 at the top, matching the camera matrices):
//!
//! | name | dtype, shape | what |
//! |---|---|---|
//! | `{cam}.rgb` | u8 `[T, H, W, 3]` | camera image |
//! | `{cam}.depth` | f32 `[T, H, W]` | metric depth along the optical axis (m) |
//! | `{cam}.intrinsics` | f64 `[3, 3]` | pinhole K (pixels) |
//! | `{cam}.cam_to_world` | f64 `[T, 4, 4]` | camera pose, OpenCV axes (x right, y down, z forward) |
//! | `keypoints` | f64 `[T, 8, 3]` | world positions of joint anchors 1-7 and the end effector |
//! | `state` | f32 `[T, S]` | the protocol's policy state (openpi: eef pos, axis-angle, gripper qpos) |
//! | `action` | f32 `[T, 7]` | the action executed |
//! | `action_label` | f32 `[T, 7]` | the clean expert action (the training target; equal to `action` without noise) |
//! | `eef_pos`, `eef_quat_xyzw`, `gripper_qpos`, `joint_pos` | f64 `[T, 3/4/2/7]` | raw proprioception |
//! | `sim_state` | f64 `[T, D]` | MuJoCo's flattened state (time, qpos, qvel), as LIBERO's demos store `states` |
//!
//! The safetensors metadata holds the episode's [`EpisodeMeta`] as JSON under `episode`.
//! Files are written as `*.partial` and renamed, before the episode's record is appended, so
//! a resumed recording never lists an episode whose file is missing.
//!
//! The room also holds [`import`]: LIBERO's HDF5 demonstrations replayed through a worker
//! into the same format. It imports the foundations, `workers` and `recording`'s file names;
//! `run` writes datasets through it, so it never imports `run`.

pub mod import;

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use anyhow::{bail, ensure, Context, Result};
use geopredict_envs::messages::{Observation, TaskInfo};
use safetensors::tensor::{Dtype, TensorView};
use serde::{Deserialize, Serialize};

use crate::protocol::plan::EpisodePlan;
use crate::protocol::StateLayout;
use crate::recording::episode_file_stem;
use crate::results::records::write_atomic;
use crate::protocol::transform;

pub const FORMAT: &str = "geopredict-dataset";
pub const FORMAT_VERSION: u32 = 1;
pub const DATASET_FILE: &str = "dataset.json";
pub const EPISODES_DIR: &str = "episodes";
/// LIBERO's control rate (robosuite `control_freq`): one frame per step.
pub const FPS: u32 = 20;

/// Who the episode was and what it holds; stored in each file and listed in `dataset.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpisodeMeta {
    /// `<suite>_task<TT>_init<II>`: unique in a dataset, and the file's stem.
    pub key: String,
    pub suite: String,
    pub benchmark: String,
    pub task_index: usize,
    pub task_name: String,
    pub instruction: String,
    pub init_state_index: usize,
    pub seed: u64,
    pub steps: usize,
    pub cameras: Vec<String>,
    pub bytes: u64,
    /// `harness` (recorded closed loop) or `libero-hdf5:<file>#<demo>` (imported).
    pub source: String,
    /// Whether the episode ended in success; only `record --expert-labels` keeps failures
    /// (their labels are the expert's way back), so a dataset without the field held successes.
    #[serde(default = "kept_success")]
    pub success: bool,
}

fn kept_success() -> bool {
    true
}

/// `dataset.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DatasetInfo {
    pub format: String,
    pub format_version: u32,
    pub fps: u32,
    pub image_size: usize,
    pub cameras: Vec<String>,
    pub state_layout: StateLayout,
    /// The policy that acted, as records name it (e.g. the expert with its settings).
    pub policy: String,
    pub protocol_hash: String,
    pub episodes: Vec<EpisodeMeta>,
    pub total_steps: usize,
    pub total_bytes: u64,
}

/// One episode being recorded: its metadata (steps and bytes filled when written), the
/// observations 0..=T (one after the final action, which is not a frame), actions and labels.
pub struct Buffer {
    pub meta: EpisodeMeta,
    pub obs: Vec<Observation>,
    pub actions: Vec<[f32; 7]>,
    pub labels: Vec<[f32; 7]>,
}

impl Buffer {
    /// An episode run by the harness from `plan`.
    pub fn for_plan(plan: &EpisodePlan, task: &TaskInfo, first: &Observation) -> Self {
        let meta = EpisodeMeta {
            key: episode_file_stem(&plan.suite, plan.env.task_index, plan.init_state_index),
            suite: plan.suite.clone(),
            benchmark: plan.env.benchmark.clone(),
            task_index: plan.env.task_index,
            task_name: task.name.clone(),
            instruction: task.instruction.clone(),
            init_state_index: plan.init_state_index,
            seed: plan.seed,
            steps: 0,
            cameras: first.cameras.iter().map(|c| c.name.clone()).collect(),
            bytes: 0,
            source: "harness".into(),
            success: true,
        };
        Self { meta, obs: vec![first.clone()], actions: Vec::new(), labels: Vec::new() }
    }
}

/// Collects every step of the running episodes and writes the successful ones.
pub struct DatasetWriter {
    dir: PathBuf,
    state_layout: StateLayout,
    running: HashMap<u64, Buffer>,
}

impl DatasetWriter {
    /// Opens `dir` (already a run folder of this recording) for episodes.
    pub fn open(dir: &Path, state_layout: StateLayout) -> Result<Self> {
        std::fs::create_dir_all(dir.join(EPISODES_DIR)).with_context(|| format!("cannot create {}/{EPISODES_DIR}", dir.display()))?;
        Ok(Self { dir: dir.to_path_buf(), state_layout, running: HashMap::new() })
    }

    pub fn start(&mut self, id: u64, plan: &EpisodePlan, task: &TaskInfo, first: &Observation) {
        self.running.insert(id, Buffer::for_plan(plan, task, first));
    }

    /// One executed step: its action, its label, and the observation after it.
    pub fn step(&mut self, id: u64, action: [f32; 7], label: [f32; 7], after: &Observation) {
        if let Some(b) = self.running.get_mut(&id) {
            b.actions.push(action);
            b.labels.push(label);
            b.obs.push(after.clone());
        }
    }

    /// Forgets an episode (a failure, or an attempt that will be rerun).
    pub fn discard(&mut self, id: u64) {
        self.running.remove(&id);
    }

    /// Writes a finished episode kept for training (a success, or a labelled failure);
    /// returns its metadata.
    pub fn keep(&mut self, id: u64, success: bool) -> Result<EpisodeMeta> {
        let mut b = self.running.remove(&id).context("dataset: finished an episode that never started")?;
        b.meta.success = success;
        self.write(&b)
    }

    /// Writes one complete episode.
    pub fn write(&self, b: &Buffer) -> Result<EpisodeMeta> {
        write_episode(&self.dir, self.state_layout, b)
    }

    /// Whether an episode of this key is already on disk (a resumed import skips it).
    pub fn has(&self, key: &str) -> bool {
        self.dir.join(EPISODES_DIR).join(format!("{key}.safetensors")).exists()
    }

    /// Rebuilds `dataset.json` from the episode files present.
    pub fn write_index(&self, image_size: usize, cameras: &[String], policy: &str, protocol_hash: &str) -> Result<DatasetInfo> {
        let mut episodes = Vec::new();
        let dir = self.dir.join(EPISODES_DIR);
        let mut files: Vec<PathBuf> = std::fs::read_dir(&dir)?
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| p.extension().is_some_and(|x| x == "safetensors"))
            .collect();
        files.sort();
        for path in files {
            episodes.push(read_meta(&path)?);
        }
        let info = DatasetInfo {
            format: FORMAT.into(),
            format_version: FORMAT_VERSION,
            fps: FPS,
            image_size,
            cameras: cameras.to_vec(),
            state_layout: self.state_layout,
            policy: policy.into(),
            protocol_hash: protocol_hash.into(),
            total_steps: episodes.iter().map(|e| e.steps).sum(),
            total_bytes: episodes.iter().map(|e| e.bytes).sum(),
            episodes,
        };
        write_atomic(&self.dir.join(DATASET_FILE), serde_json::to_string_pretty(&info)?.as_bytes())?;
        Ok(info)
    }
}

fn bytes_of<T: Copy>(v: &[T]) -> Vec<u8> {
    // Little-endian hosts only (x86-64, aarch64): safetensors is little-endian.
    let n = std::mem::size_of_val(v);
    // SAFETY: plain-old-data slices reinterpreted as bytes; the length is the slice's size.
    unsafe { std::slice::from_raw_parts(v.as_ptr() as *const u8, n) }.to_vec()
}

fn write_episode(dir: &Path, layout: StateLayout, b: &Buffer) -> Result<EpisodeMeta> {
    let t = b.actions.len();
    ensure!(t > 0, "dataset: an episode with no steps cannot be kept");
    ensure!(b.obs.len() >= t && b.labels.len() == t, "dataset: {} observations and {} labels for {t} actions", b.obs.len(), b.labels.len());
    let frames = &b.obs[..t];
    let key = b.meta.key.clone();
    let mut tensors: Vec<(String, Dtype, Vec<usize>, Vec<u8>)> = Vec::new();
    let cameras: Vec<String> = frames[0].cameras.iter().map(|c| c.name.clone()).collect();
    for (ci, name) in cameras.iter().enumerate() {
        let first = &frames[0].cameras[ci];
        let (h, w) = (first.height, first.width);
        let mut rgb = Vec::with_capacity(t * h * w * 3);
        let mut depth: Vec<f32> = Vec::with_capacity(t * h * w);
        let mut pose: Vec<f64> = Vec::with_capacity(t * 16);
        for f in frames {
            let c = f.cameras.get(ci).filter(|c| &c.name == name && c.height == h && c.width == w);
            let c = c.with_context(|| format!("dataset: camera {name} changed within episode {key}"))?;
            rgb.extend_from_slice(&c.rgb);
            depth.extend_from_slice(&c.depth_m);
            pose.extend(c.cam_to_world.iter().flatten());
        }
        let k: Vec<f64> = first.intrinsics.iter().flatten().copied().collect();
        tensors.push((format!("{name}.rgb"), Dtype::U8, vec![t, h, w, 3], rgb));
        tensors.push((format!("{name}.depth"), Dtype::F32, vec![t, h, w], bytes_of(&depth)));
        tensors.push((format!("{name}.intrinsics"), Dtype::F64, vec![3, 3], bytes_of(&k)));
        tensors.push((format!("{name}.cam_to_world"), Dtype::F64, vec![t, 4, 4], bytes_of(&pose)));
    }
    let f64s = |f: &dyn Fn(&Observation) -> Vec<f64>| -> Vec<u8> { bytes_of(&frames.iter().flat_map(f).collect::<Vec<f64>>()) };
    tensors.push(("keypoints".into(), Dtype::F64, vec![t, 8, 3], f64s(&|o| o.keypoints.iter().flatten().copied().collect())));
    tensors.push(("eef_pos".into(), Dtype::F64, vec![t, 3], f64s(&|o| o.eef_pos.to_vec())));
    tensors.push(("eef_quat_xyzw".into(), Dtype::F64, vec![t, 4], f64s(&|o| o.eef_quat_xyzw.to_vec())));
    tensors.push(("gripper_qpos".into(), Dtype::F64, vec![t, 2], f64s(&|o| o.gripper_qpos.to_vec())));
    tensors.push(("joint_pos".into(), Dtype::F64, vec![t, 7], f64s(&|o| o.joint_pos.to_vec())));
    let dim = frames[0].sim_state.len();
    ensure!(frames.iter().all(|o| o.sim_state.len() == dim), "dataset: the sim state changed size within episode {key}");
    tensors.push(("sim_state".into(), Dtype::F64, vec![t, dim], f64s(&|o| o.sim_state.clone())));
    let states: Vec<f32> = frames.iter().flat_map(|o| transform::state(layout, o)).collect();
    tensors.push(("state".into(), Dtype::F32, vec![t, states.len() / t], bytes_of(&states)));
    tensors.push(("action".into(), Dtype::F32, vec![t, 7], bytes_of(&b.actions.concat())));
    tensors.push(("action_label".into(), Dtype::F32, vec![t, 7], bytes_of(&b.labels.concat())));

    let mut meta = EpisodeMeta { steps: t, cameras, ..b.meta.clone() };
    let views = tensors
        .iter()
        .map(|(n, d, s, data)| Ok((n.clone(), TensorView::new(*d, s.clone(), data)?)))
        .collect::<Result<Vec<_>>>()?;
    let path = dir.join(EPISODES_DIR).join(format!("{key}.safetensors"));
    let partial = path.with_extension("safetensors.partial");
    let info = HashMap::from([("episode".to_string(), serde_json::to_string(&meta)?)]);
    safetensors::serialize_to_file(views, Some(info), &partial).with_context(|| format!("writing {}", partial.display()))?;
    std::fs::rename(&partial, &path)?;
    meta.bytes = std::fs::metadata(&path)?.len();
    Ok(meta)
}

/// An episode's metadata, from its file's header (no tensor data is read).
pub fn read_meta(path: &Path) -> Result<EpisodeMeta> {
    use std::io::Read;
    let bad = || format!("{} is not a geopredict dataset episode; remove it or record again", path.display());
    let mut f = std::fs::File::open(path).with_context(bad)?;
    let mut len = [0u8; 8];
    f.read_exact(&mut len).with_context(bad)?;
    let n = u64::from_le_bytes(len);
    ensure!(n < 100 << 20, bad());
    let mut header = vec![0u8; n as usize];
    f.read_exact(&mut header).with_context(bad)?;
    let header: serde_json::Value = serde_json::from_slice(&header).with_context(bad)?;
    let text = header["__metadata__"]["episode"].as_str().with_context(bad)?;
    let mut meta: EpisodeMeta = serde_json::from_str(text).with_context(bad)?;
    meta.bytes = f.metadata()?.len();
    Ok(meta)
}

/// One camera stream of a loaded episode.
#[derive(Debug, Clone, PartialEq)]
pub struct CameraFrames {
    pub name: String,
    pub height: usize,
    pub width: usize,
    /// `[T, H, W, 3]` upright RGB.
    pub rgb: Vec<u8>,
    /// `[T, H, W]` metres.
    pub depth_m: Vec<f32>,
    pub intrinsics: [[f64; 3]; 3],
    pub cam_to_world: Vec<[[f64; 4]; 4]>,
}

/// A loaded episode (the reader for training).
#[derive(Debug, Clone, PartialEq)]
pub struct Episode {
    pub meta: EpisodeMeta,
    pub cameras: Vec<CameraFrames>,
    pub keypoints: Vec<[[f64; 3]; 8]>,
    pub state: Vec<Vec<f32>>,
    pub action: Vec<[f32; 7]>,
    pub action_label: Vec<[f32; 7]>,
    pub eef_pos: Vec<[f64; 3]>,
    pub eef_quat_xyzw: Vec<[f64; 4]>,
    pub gripper_qpos: Vec<[f64; 2]>,
    pub joint_pos: Vec<[f64; 7]>,
    pub sim_state: Vec<Vec<f64>>,
}

impl Episode {
    pub fn steps(&self) -> usize {
        self.action.len()
    }

    pub fn load(path: &Path) -> Result<Self> {
        let bytes = std::fs::read(path).with_context(|| format!("cannot read {}", path.display()))?;
        let st = safetensors::SafeTensors::deserialize(&bytes)
            .with_context(|| format!("{} is not a safetensors file; remove it or record again", path.display()))?;
        let meta = read_meta(path)?;
        let t = meta.steps;
        let get = |name: &str, dtype: Dtype, shape: &[usize]| -> Result<Vec<u8>> {
            let v = st.tensor(name).with_context(|| format!("{}: no tensor {name}", path.display()))?;
            if v.dtype() != dtype || v.shape() != shape {
                bail!("{}: tensor {name} is {:?} {:?}, expected {dtype:?} {shape:?}", path.display(), v.dtype(), v.shape());
            }
            Ok(v.data().to_vec())
        };
        let f64s = |name: &str, shape: &[usize]| -> Result<Vec<f64>> {
            Ok(get(name, Dtype::F64, shape)?.chunks_exact(8).map(|c| f64::from_le_bytes(c.try_into().unwrap())).collect())
        };
        let f32s = |name: &str, shape: &[usize]| -> Result<Vec<f32>> {
            Ok(get(name, Dtype::F32, shape)?.chunks_exact(4).map(|c| f32::from_le_bytes(c.try_into().unwrap())).collect())
        };
        fn rows<const N: usize, T: Copy + Default>(v: &[T]) -> Vec<[T; N]> {
            v.chunks_exact(N).map(|c| c.try_into().unwrap()).collect()
        }
        let mut cameras = Vec::new();
        for name in &meta.cameras {
            let shape = st.tensor(&format!("{name}.depth")).with_context(|| format!("{}: no tensor {name}.depth", path.display()))?.shape().to_vec();
            ensure!(shape.len() == 3 && shape[0] == t, "{}: {name}.depth has shape {shape:?}", path.display());
            let (h, w) = (shape[1], shape[2]);
            let k = f64s(&format!("{name}.intrinsics"), &[3, 3])?;
            let pose = f64s(&format!("{name}.cam_to_world"), &[t, 4, 4])?;
            cameras.push(CameraFrames {
                name: name.clone(),
                height: h,
                width: w,
                rgb: get(&format!("{name}.rgb"), Dtype::U8, &[t, h, w, 3])?,
                depth_m: f32s(&format!("{name}.depth"), &[t, h, w])?,
                intrinsics: [[k[0], k[1], k[2]], [k[3], k[4], k[5]], [k[6], k[7], k[8]]],
                cam_to_world: pose.chunks_exact(16).map(|m| [0, 1, 2, 3].map(|r| [m[4 * r], m[4 * r + 1], m[4 * r + 2], m[4 * r + 3]])).collect(),
            });
        }
        let kp = f64s("keypoints", &[t, 8, 3])?;
        let dim = |name: &str| st.tensor(name).map(|v| v.shape().get(1).copied().unwrap_or(0)).unwrap_or(0);
        let (state_dim, sim_dim) = (dim("state"), dim("sim_state"));
        Ok(Self {
            cameras,
            keypoints: kp.chunks_exact(24).map(|c| [0, 1, 2, 3, 4, 5, 6, 7].map(|k| [c[3 * k], c[3 * k + 1], c[3 * k + 2]])).collect(),
            state: f32s("state", &[t, state_dim])?.chunks_exact(state_dim.max(1)).map(|c| c.to_vec()).collect(),
            action: rows(&f32s("action", &[t, 7])?),
            action_label: rows(&f32s("action_label", &[t, 7])?),
            eef_pos: rows(&f64s("eef_pos", &[t, 3])?),
            eef_quat_xyzw: rows(&f64s("eef_quat_xyzw", &[t, 4])?),
            gripper_qpos: rows(&f64s("gripper_qpos", &[t, 2])?),
            joint_pos: rows(&f64s("joint_pos", &[t, 7])?),
            sim_state: f64s("sim_state", &[t, sim_dim])?.chunks_exact(sim_dim.max(1)).map(|c| c.to_vec()).collect(),
            meta,
        })
    }
}

/// `--out DIR` of `record` and `import-libero`: DIR must be new, empty, or a dataset folder
/// (which is resumed); anything else is refused untouched.
pub fn refuse_non_dataset(dir: &Path) -> Result<()> {
    let Ok(mut entries) = std::fs::read_dir(dir) else { return Ok(()) };
    if entries.next().is_some() && !dir.join(DATASET_FILE).exists() {
        bail!("{} exists and is not a dataset folder (no {DATASET_FILE}); choose another --out", dir.display());
    }
    Ok(())
}

/// A dataset folder's `dataset.json`, checked to be one.
pub fn read_info(dir: &Path) -> Result<DatasetInfo> {
    let path = dir.join(DATASET_FILE);
    let text = std::fs::read_to_string(&path)
        .with_context(|| format!("{} has no {DATASET_FILE}: not a dataset (make one with `geopredict-eval record`)", dir.display()))?;
    let info: DatasetInfo = serde_json::from_str(&text).with_context(|| format!("{} is corrupt; run the same record command again to rebuild it", path.display()))?;
    ensure!(info.format == FORMAT && info.format_version == FORMAT_VERSION, "{}: format {} v{} is not {FORMAT} v{FORMAT_VERSION}", path.display(), info.format, info.format_version);
    Ok(info)
}

/// Path of an episode's file in a dataset folder.
pub fn episode_path(dir: &Path, meta: &EpisodeMeta) -> PathBuf {
    dir.join(EPISODES_DIR).join(format!("{}.safetensors", meta.key))
}

#[cfg(test)]
mod tests {
    use super::*;
    use geopredict_envs::messages::CameraObs;

    fn obs(t: usize) -> Observation {
        let cam = |name: &str, k: f64| CameraObs {
            name: name.into(),
            height: 3,
            width: 4,
            rgb: (0..36).map(|i| (i * 7 + t) as u8).collect(),
            depth_m: (0..12).map(|i| 0.5 + i as f32 * 0.01 + t as f32).collect(),
            intrinsics: [[k, 0.0, 2.0], [0.0, k, 1.5], [0.0, 0.0, 1.0]],
            cam_to_world: [[1.0, 0.0, 0.0, t as f64], [0.0, 1.0, 0.0, 0.2], [0.0, 0.0, 1.0, 0.3], [0.0, 0.0, 0.0, 1.0]],
        };
        Observation {
            cameras: vec![cam("agentview", 300.0), cam("robot0_eye_in_hand", 150.0)],
            eef_pos: [0.1 * t as f64, -0.2, 1.0],
            eef_quat_xyzw: [0.0, 0.0, 0.0, 1.0],
            gripper_qpos: [0.04, -0.04],
            joint_pos: [t as f64; 7],
            keypoints: std::array::from_fn(|k| [k as f64, t as f64, 0.5]),
            sim_state: vec![t as f64, 1.0, 2.0, 3.0],
        }
    }

    fn meta(key: &str) -> EpisodeMeta {
        EpisodeMeta {
            key: key.into(),
            suite: "libero-object".into(),
            benchmark: "libero_object".into(),
            task_index: 3,
            task_name: "pick_up".into(),
            instruction: "pick up".into(),
            init_state_index: 5,
            seed: 7,
            steps: 0,
            cameras: vec![],
            bytes: 0,
            source: "harness".into(),
            success: true,
        }
    }

    #[test]
    fn an_episode_reads_back_as_written() {
        let dir = tempfile::tempdir().unwrap();
        let writer = DatasetWriter::open(dir.path(), StateLayout::EefPosAxisangleGripper).unwrap();
        let observations: Vec<Observation> = (0..4).map(obs).collect();
        let actions: Vec<[f32; 7]> = (0..3).map(|t| [t as f32, 0.5, -0.5, 0.0, 0.1, 0.2, 1.0]).collect();
        let labels: Vec<[f32; 7]> = (0..3).map(|t| [t as f32, 0.25, -0.5, 0.0, 0.1, 0.2, 1.0]).collect();
        let b = Buffer { meta: meta("libero-object_task03_init05"), obs: observations.clone(), actions: actions.clone(), labels: labels.clone() };
        let written = writer.write(&b).unwrap();
        assert_eq!(written.steps, 3, "T frames for T actions: the observation after the last is not a frame");
        let path = episode_path(dir.path(), &written);
        assert!(path.exists() && !path.with_extension("safetensors.partial").exists());

        let ep = Episode::load(&path).unwrap();
        assert_eq!(ep.meta, written);
        assert_eq!((ep.action.clone(), ep.action_label.clone()), (actions, labels));
        for (t, o) in observations[..3].iter().enumerate() {
            assert_eq!(ep.keypoints[t], o.keypoints);
            assert_eq!((ep.eef_pos[t], ep.joint_pos[t], &ep.sim_state[t]), (o.eef_pos, o.joint_pos, &o.sim_state));
            assert_eq!(ep.state[t], transform::state(StateLayout::EefPosAxisangleGripper, o));
            for (c, cam) in ep.cameras.iter().zip(&o.cameras) {
                assert_eq!(c.name, cam.name);
                assert_eq!(&c.rgb[t * 36..(t + 1) * 36], &cam.rgb[..]);
                assert_eq!(&c.depth_m[t * 12..(t + 1) * 12], &cam.depth_m[..]);
                assert_eq!((c.intrinsics, c.cam_to_world[t]), (cam.intrinsics, cam.cam_to_world));
            }
        }

        let info = writer.write_index(3, &["agentview".into()], "expert:x", "abc").unwrap();
        assert_eq!((info.episodes.len(), info.total_steps, info.total_bytes), (1, 3, written.bytes));
        assert_eq!(read_info(dir.path()).unwrap(), info);
        assert!(writer.has("libero-object_task03_init05") && !writer.has("libero-object_task03_init06"));
    }

    #[test]
    fn corrupt_files_and_folders_are_named_in_the_error() {
        let dir = tempfile::tempdir().unwrap();
        let bad = dir.path().join("x.safetensors");
        std::fs::write(&bad, b"not a tensor file").unwrap();
        let err = format!("{:#}", Episode::load(&bad).unwrap_err());
        assert!(err.contains("x.safetensors") && err.contains("record again"), "{err}");
        let err = read_info(dir.path()).unwrap_err().to_string();
        assert!(err.contains("not a dataset"), "{err}");
        assert!(refuse_non_dataset(dir.path()).unwrap_err().to_string().contains("is not a dataset folder"));
        assert!(refuse_non_dataset(&dir.path().join("new")).is_ok());
    }
}
