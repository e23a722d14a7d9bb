//! `geopredict-eval train`: trains a pi0 / GeoPredict policy on recorded datasets.
//!
//! Data flow: dataset episodes ([`crate::dataset::Episode`]) → [`TrainEpisode`]s in memory
//! (each camera through the evaluation protocol's own image transform and resize, then stored
//! at the model's input size, so a training image equals the one an evaluation would feed) →
//! one [`TrainBatch`] per step (seeded: sample order, augmentation, flow-matching noise and
//! time are functions of (seed, sample number) only) → `policy::train::trainer::Trainer`.
//!
//! The output folder is a checkpoint `--policy pi0|geopredict --checkpoint` loads
//! (`config.json`, `model.safetensors`, `norm_stats.json`, `tokenizer.model`) plus what makes
//! it resumable and readable: `train_state.safetensors` (optimiser), `train.toml` (the
//! config), `train.json` (data, progress, measurements), `losses.csv`, `losses.png`,
//! `model_card.md`. Rerunning the same command resumes; another config or other data is
//! refused before anything is written.
//!
//! The room also holds [`replay`]: a checkpoint's open-loop actions against a dataset's
//! recorded labels. Neither starts a worker.

pub mod replay;

use crate::dataset::{episode_path, read_info, Episode};
use crate::protocol::Protocol;
use crate::protocol::transform::{oriented_rgb, resize_with_pad};
use anyhow::{bail, ensure, Context, Result};
use candle_core::{Device, Tensor};
use clap::Args;
use geopredict_policy::config::{Config, DepthSource};
use geopredict_policy::geopredict::{DepthTarget, GeoTargets};
use geopredict_policy::preprocess::{resize_to_model, NormStats};
use geopredict_policy::geopredict::rasterizer::Camera;
use geopredict_policy::geopredict::render_op::world_to_cam;
use geopredict_policy::io::checkpoint::{safetensors_files, Weights};
use geopredict_policy::io::tokenizer::{vocabulary_model, Tokenizer, TOKENIZER_FILES};
use geopredict_policy::train::trainer::{sample_time, OptimConfig, PhaseSeconds, StepReport, TrainBatch, Trainer};
use geopredict_policy::train::Trainable;
use geopredict_policy::{model_inputs, PolicyImage, PolicyObservation};
use rand::{Rng, SeedableRng};
use rand_distr::{Distribution, StandardNormal};
use serde::{Deserialize, Serialize};
use std::io::Write;
use std::path::{Path, PathBuf};

#[derive(Debug, Args)]
pub struct TrainArgs {
    /// Training config (TOML; see tasks/train/*.toml): model dims, data, augmentation, optimiser.
    #[arg(long)]
    pub config: PathBuf,
    /// Dataset folders (`record` / `import-libero` output).
    #[arg(long, required = true, num_args = 1..)]
    pub data: Vec<PathBuf>,
    /// Checkpoint folder to write (and to resume from when it exists).
    #[arg(long)]
    pub out: PathBuf,
    /// Stop after this many steps in all (default: the config's); the schedule stays the config's.
    #[arg(long)]
    pub steps: Option<u64>,
}

/// A training config file.
#[derive(Debug, Clone, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct TrainConfig {
    /// One line on what this config is for.
    pub description: String,
    pub seed: u64,
    pub steps: u64,
    pub batch_size: usize,
    /// Each batch as this many shards of consecutive examples, trained in parallel, one per
    /// core (`Trainer::train_step_sharded`); the losses differ from one shard's only in the
    /// order of floating-point sums, so it is part of the config a run reproduces. 1: the whole
    /// batch at once, each op split across candle's threads.
    #[serde(default = "one", skip_serializing_if = "is_one")]
    pub shards: usize,
    /// Write the checkpoint every this many steps (and at the end).
    pub save_every: u64,
    /// Also keep the checkpoint of every this many steps as its own folder, `step-<N>/` in
    /// the output (a loadable checkpoint: weights, config, norm stats, tokenizer), for a
    /// learning curve; a multiple of `save_every`. Absent: only the latest is kept.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub keep_every: Option<u64>,
    pub data: DataConfig,
    #[serde(default)]
    pub augment: AugmentConfig,
    pub optim: OptimConfig,
    /// A checkpoint folder to start from (its weights and tokenizer; for example a pi0
    /// checkpoint made GeoPredict by `policy init-geopredict`); relative to the config file.
    /// Without it training starts from seeded random weights and a tokenizer built from the
    /// data's instructions.
    #[serde(default)]
    pub init: Option<PathBuf>,
    /// The model, in config.json's format (written there); `paligemma_lm.vocab_size = 0`
    /// takes the vocabulary of the tokenizer. Absent: the `init` checkpoint's config.json.
    #[serde(default)]
    pub model: Option<toml::Table>,
}

#[derive(Debug, Clone, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct DataConfig {
    /// The evaluation protocol whose inputs the model learns: image transform and size,
    /// cameras and their keys, state layout, and replan_steps (the keypoint history spacing).
    pub protocol: String,
    /// Init states trained on (`all`, `0-39`, ...); the rest are held out for evaluation.
    #[serde(default = "default_all")]
    pub init_states: String,
    /// Depth targets are `depth_size x depth_size` (nearest sample of the recorded depth).
    #[serde(default = "default_depth_size")]
    pub depth_size: usize,
    /// Future steps τ whose depth is supervised (the paper: every τ in 0..=H).
    #[serde(default)]
    pub depth_steps: Vec<usize>,
    /// Per state dimension, the least std the norm stats keep (0: the data's). The expert holds
    /// the gripper's orientation within ~0.5°, so the data's std makes a policy's few degrees
    /// of drift a 10-40 sigma input; a floor keeps such states in the range it was trained on.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub state_std_floor: Option<Vec<f32>>,
}

fn one() -> usize {
    1
}

fn is_one(n: &usize) -> bool {
    *n == 1
}

fn default_all() -> String {
    "all".into()
}
fn default_depth_size() -> usize {
    32
}

/// Raises each state dimension's std to at least `floor`'s value (`data.state_std_floor`).
fn floor_state_std(stats: &mut NormStats, floor: &[f32]) -> Result<()> {
    let std = &mut stats.state.std;
    ensure!(floor.len() == std.len(), "data.state_std_floor has {} values for a {}-D state: give one per state dimension", floor.len(), std.len());
    for (s, &f) in std.iter_mut().zip(floor) {
        *s = s.max(f);
    }
    Ok(())
}

/// Image augmentation (openpi's LIBERO training: random crop + resize on the third-person
/// camera, colour jitter on every camera).
#[derive(Debug, Clone, Copy, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct AugmentConfig {
    /// Side of the random crop as a fraction of the image (1.0: none); resized back.
    pub crop_scale: f32,
    /// Factors drawn uniformly from [1 - x, 1 + x].
    pub brightness: f32,
    pub contrast: f32,
    pub saturation: f32,
}

impl Default for AugmentConfig {
    fn default() -> Self {
        Self { crop_scale: 0.95, brightness: 0.3, contrast: 0.4, saturation: 0.5 }
    }
}

impl TrainConfig {
    /// Reads a config; `base = "other.toml"` (relative to the file) starts from that config and
    /// overrides it table by table, and `drop = ["model.geopredict"]` removes keys from it
    /// (the ablation configs are small.toml with their parts turned off).
    pub fn load(path: &Path) -> Result<Self> {
        let table = Self::merged(path, 0)?;
        let mut cfg: Self = table.try_into().with_context(|| format!("{} is not a valid training config", path.display()))?;
        if let Some(init) = &cfg.init {
            cfg.init = Some(path.parent().unwrap_or(Path::new(".")).join(init));
        }
        ensure!(cfg.batch_size > 0 && cfg.steps > 0 && cfg.save_every > 0, "{}: batch_size, steps and save_every must be positive", path.display());
        if let Some(k) = cfg.keep_every {
            ensure!(k > 0 && k % cfg.save_every == 0, "{}: keep_every = {k} must be a positive multiple of save_every ({})", path.display(), cfg.save_every);
        }
        Ok(cfg)
    }

    fn merged(path: &Path, depth: usize) -> Result<toml::Table> {
        ensure!(depth < 8, "{}: `base` nests too deep (a cycle?)", path.display());
        let text = std::fs::read_to_string(path).with_context(|| format!("cannot read training config {}", path.display()))?;
        let mut table: toml::Table = toml::from_str(&text).with_context(|| format!("{} is not a valid training config", path.display()))?;
        let drop = table.remove("drop");
        let Some(base) = table.remove("base") else {
            ensure!(drop.is_none(), "{}: `drop` needs a `base` config", path.display());
            return Ok(table);
        };
        let base = base.as_str().with_context(|| format!("{}: base must be a file name", path.display()))?;
        let mut merged = Self::merged(&path.parent().unwrap_or(Path::new(".")).join(base), depth + 1)?;
        for key in drop.as_ref().and_then(|d| d.as_array()).into_iter().flatten() {
            let key = key.as_str().with_context(|| format!("{}: drop lists dotted key names", path.display()))?;
            let (parent, last) = match key.rsplit_once('.') {
                Some((p, l)) => (Some(p), l),
                None => (None, key),
            };
            let mut t = &mut merged;
            for part in parent.into_iter().flat_map(|p| p.split('.')) {
                t = t.get_mut(part).and_then(|v| v.as_table_mut()).with_context(|| format!("{}: drop {key}: no table {part}", path.display()))?;
            }
            ensure!(t.remove(last).is_some(), "{}: drop {key}: the base config has no such key", path.display());
        }
        fn overlay(dst: &mut toml::Table, src: toml::Table) {
            for (k, v) in src {
                match (dst.get_mut(&k), v) {
                    (Some(toml::Value::Table(d)), toml::Value::Table(s)) => overlay(d, s),
                    (_, v) => {
                        dst.insert(k, v);
                    }
                }
            }
        }
        overlay(&mut merged, table);
        Ok(merged)
    }

    /// The model config as config.json holds it, with the vocabulary filled in.
    pub fn model_json(&self, vocab_size: usize) -> Result<serde_json::Value> {
        let mut json = match (&self.model, &self.init) {
            (Some(m), _) => serde_json::to_value(m)?,
            (None, Some(init)) => {
                let path = init.join("config.json");
                serde_json::from_str(&std::fs::read_to_string(&path).with_context(|| format!("cannot read {} (the config's init checkpoint)", path.display()))?)
                    .with_context(|| format!("{} is not JSON", path.display()))?
            }
            (None, None) => bail!("the config has neither a [model] section nor an init checkpoint"),
        };
        let lm = json.get_mut("paligemma_lm").and_then(|v| v.as_object_mut()).context("the config's [model.paligemma_lm] section is missing")?;
        if lm.get("vocab_size").and_then(|v| v.as_u64()).unwrap_or(0) == 0 {
            lm.insert("vocab_size".into(), vocab_size.into());
        }
        // The checkpoint names the time embedding's arithmetic it is trained with, so that a
        // later change of the default does not change what it evaluates.
        let root = json.as_object_mut().context("the model config is not a table")?;
        let posemb = root.entry("time_posemb").or_insert_with(|| serde_json::json!({}));
        let posemb = posemb.as_object_mut().context("the model config's time_posemb is not a table")?;
        if !posemb.contains_key("periods") {
            posemb.insert("periods".into(), serde_json::to_value(geopredict_policy::config::PeriodArithmetic::default())?);
        }
        Ok(json)
    }
}

/// One camera of one episode at the model's input size.
struct CameraTrack {
    /// The policy's image key (`base_0_rgb`, ...).
    key: String,
    /// `[T][size * size * 3]` after the protocol's transform and both resizes.
    images: Vec<Vec<u8>>,
    /// Depth target camera (intrinsics at `depth_size`) and its `[T][depth_size²]` depth.
    camera: Camera,
    cam_to_world: Vec<[[f32; 4]; 4]>,
    depth: Vec<Vec<f32>>,
}

/// An episode as training reads it.
struct TrainEpisode {
    prompt: String,
    cameras: Vec<CameraTrack>,
    keypoints: Vec<Vec<[f32; 3]>>,
    state: Vec<Vec<f32>>,
    /// The clean expert action (`action_label`).
    actions: Vec<[f32; 7]>,
}

impl TrainEpisode {
    fn steps(&self) -> usize {
        self.actions.len()
    }
}

/// Depth by nearest sample: output pixel `r` reads input row `r f + f / 2`, so
/// `c_out = (c_in - f / 2) / f`, `f_out = f_in / f` keep the geometry exact.
fn depth_camera(intr: [[f64; 3]; 3], in_h: usize, in_w: usize, size: usize) -> Result<(Camera, usize, usize)> {
    ensure!(in_h % size == 0 && in_w % size == 0, "recorded depth {in_h}x{in_w} is not a multiple of depth_size {size}");
    let (fy, fx) = (in_h / size, in_w / size);
    let k = [
        [(intr[0][0] / fx as f64) as f32, 0.0, ((intr[0][2] - (fx / 2) as f64) / fx as f64) as f32],
        [0.0, (intr[1][1] / fy as f64) as f32, ((intr[1][2] - (fy / 2) as f64) / fy as f64) as f32],
        [0.0, 0.0, 1.0],
    ];
    Ok((Camera { intrinsics: k, world_to_cam: [[0.0; 4]; 4], height: size, width: size }, fy, fx))
}

fn load_episode(ep: &Episode, protocol: &Protocol, model_size: usize, depth_size: usize) -> Result<TrainEpisode> {
    let t = ep.steps();
    let mut cameras = Vec::new();
    for cam in &ep.cameras {
        let Some(key) = protocol.policy_cameras.get(&cam.name) else { continue };
        let (h, w) = (cam.height, cam.width);
        let images = (0..t)
            .map(|i| {
                let frame = &cam.rgb[i * h * w * 3..(i + 1) * h * w * 3];
                let (h2, w2, rgb) = oriented_rgb(protocol.image_transform, h, w, frame);
                let (h3, w3, rgb) = resize_with_pad(&rgb, h2, w2, protocol.policy_image_size, protocol.policy_image_size);
                resize_to_model(&rgb, h3, w3, model_size)
            })
            .collect();
        let (camera, fy, fx) = depth_camera(cam.intrinsics, h, w, depth_size)?;
        let depth = (0..t)
            .map(|i| {
                let d = &cam.depth_m[i * h * w..(i + 1) * h * w];
                (0..depth_size * depth_size).map(|p| d[((p / depth_size) * fy + fy / 2) * w + (p % depth_size) * fx + fx / 2]).collect()
            })
            .collect();
        let cam_to_world = cam.cam_to_world.iter().map(|m| m.map(|r| r.map(|v| v as f32))).collect();
        cameras.push(CameraTrack { key: key.clone(), images, camera, cam_to_world, depth });
    }
    ensure!(!cameras.is_empty(), "episode {} has none of the protocol's cameras {:?}", ep.meta.key, protocol.policy_cameras.keys().collect::<Vec<_>>());
    Ok(TrainEpisode {
        prompt: ep.meta.instruction.clone(),
        cameras,
        keypoints: ep.keypoints.iter().map(|k| k.iter().map(|p| p.map(|v| v as f32)).collect()).collect(),
        state: ep.state.clone(),
        actions: ep.action_label.clone(),
    })
}

/// Everything a run trains on, and its fingerprint (dataset folders and episode keys).
struct TrainData {
    episodes: Vec<TrainEpisode>,
    /// (episode, frame) of every sample.
    samples: Vec<(usize, usize)>,
    keys: Vec<String>,
}

fn load_data(args: &TrainArgs, cfg: &TrainConfig, protocol: &Protocol, model_size: usize) -> Result<TrainData> {
    let init = crate::protocol::selection::parse_tasks(&cfg.data.init_states, usize::MAX).context("data.init_states")?;
    let mut jobs = Vec::new();
    for dir in &args.data {
        let info = read_info(dir)?;
        ensure!(
            info.state_layout == protocol.state,
            "{} records state {:?} but protocol {} feeds {:?}: record it with that protocol",
            dir.display(),
            info.state_layout,
            protocol.name,
            protocol.state
        );
        for meta in info.episodes {
            if init.as_ref().is_some_and(|l| !l.contains(&meta.init_state_index)) {
                continue;
            }
            jobs.push((dir.clone(), meta));
        }
    }
    // Decoding and resizing every frame is the slow part of loading: one episode per task.
    use rayon::prelude::*;
    let episodes = jobs
        .par_iter()
        .map(|(dir, meta)| load_episode(&Episode::load(&episode_path(dir, meta))?, protocol, model_size, cfg.data.depth_size))
        .collect::<Result<Vec<_>>>()?;
    let keys: Vec<String> = jobs.iter().map(|(dir, meta)| format!("{}/{}", dir.display(), meta.key)).collect();
    ensure!(!episodes.is_empty(), "no episodes to train on in {:?} with init states {}", args.data, cfg.data.init_states);
    let samples = episodes.iter().enumerate().flat_map(|(e, ep)| (0..ep.steps()).map(move |t| (e, t))).collect();
    Ok(TrainData { episodes, samples, keys })
}

/// A seeded generator per (seed, sample number, purpose): what a sample gets never depends
/// on the batch it falls in or on where a run was resumed.
fn rng_for(seed: u64, sample: u64, purpose: u64) -> rand::rngs::StdRng {
    let mut x = seed ^ sample.wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ purpose.wrapping_mul(0xD1B5_4A32_D192_ED03);
    x ^= x >> 31;
    rand::rngs::StdRng::seed_from_u64(x)
}

/// Sample number `g`'s (episode, frame): epoch `g / N` is a seeded permutation of all samples.
fn sample_at(seed: u64, n: usize, g: u64, cache: &mut Option<(u64, Vec<usize>)>) -> usize {
    let epoch = g / n as u64;
    if cache.as_ref().is_none_or(|(e, _)| *e != epoch) {
        let mut perm: Vec<usize> = (0..n).collect();
        let mut rng = rng_for(seed, epoch, 1);
        for i in (1..n).rev() {
            perm.swap(i, rng.random_range(0..=i));
        }
        *cache = Some((epoch, perm));
    }
    cache.as_ref().unwrap().1[(g % n as u64) as usize]
}

/// Random crop (side `crop_scale`) resized back bilinearly, then brightness, contrast and
/// saturation, on one `size x size` RGB image.
fn augment(img: &[u8], size: usize, crop: bool, a: &AugmentConfig, rng: &mut impl Rng) -> Vec<u8> {
    let mut f: Vec<f32> = img.iter().map(|&b| b as f32).collect();
    if crop && a.crop_scale < 1.0 {
        let side = (size as f32 * a.crop_scale).max(1.0);
        let (y0, x0) = (rng.random_range(0.0..=(size as f32 - side)), rng.random_range(0.0..=(size as f32 - side)));
        let src = f.clone();
        let at = |y: usize, x: usize, c: usize| src[(y * size + x) * 3 + c];
        for y in 0..size {
            let sy = (y0 + (y as f32 + 0.5) * side / size as f32 - 0.5).clamp(0.0, (size - 1) as f32);
            let (ya, fy) = (sy.floor() as usize, sy - sy.floor());
            let yb = (ya + 1).min(size - 1);
            for x in 0..size {
                let sx = (x0 + (x as f32 + 0.5) * side / size as f32 - 0.5).clamp(0.0, (size - 1) as f32);
                let (xa, fx) = (sx.floor() as usize, sx - sx.floor());
                let xb = (xa + 1).min(size - 1);
                for c in 0..3 {
                    let top = at(ya, xa, c) * (1.0 - fx) + at(ya, xb, c) * fx;
                    let bot = at(yb, xa, c) * (1.0 - fx) + at(yb, xb, c) * fx;
                    f[(y * size + x) * 3 + c] = top * (1.0 - fy) + bot * fy;
                }
            }
        }
    }
    let mut factor = |x: f32| if x > 0.0 { rng.random_range(1.0 - x..=1.0 + x) } else { 1.0 };
    let (b, c, s) = (factor(a.brightness), factor(a.contrast), factor(a.saturation));
    let mean = f.iter().sum::<f32>() / f.len() as f32;
    for px in f.chunks_exact_mut(3) {
        for v in px.iter_mut() {
            *v = ((*v * b) - mean * b) * c + mean * b;
        }
        let gray = 0.299 * px[0] + 0.587 * px[1] + 0.114 * px[2];
        for v in px.iter_mut() {
            *v = gray + (*v - gray) * s;
        }
    }
    f.into_iter().map(|v| v.round().clamp(0.0, 255.0) as u8).collect()
}

/// What a batch needs besides the samples.
struct BatchContext<'a> {
    cfg: &'a TrainConfig,
    model: &'a Config,
    norm: &'a NormStats,
    tokenizer: &'a Tokenizer,
    replan_steps: usize,
    dev: &'a Device,
}

/// The batch of samples `first_sample..first_sample + b` (sample numbers count from the
/// run's start; a shard is a slice of its step's).
fn build_batch(cx: &BatchContext, data: &TrainData, first_sample: u64, b: usize, perm: &mut Option<(u64, Vec<usize>)>) -> Result<TrainBatch> {
    let (m, cfg) = (cx.model, cx.cfg);
    let (h, d) = (m.action_horizon, m.action_dim);
    let size = m.vision.image_size;
    let mut obs = Vec::with_capacity(b);
    let (mut actions, mut noise, mut time) = (Vec::new(), Vec::new(), Vec::new());
    let mut valid: Vec<f32> = Vec::new();
    let (mut tracks, mut depth) = (Vec::new(), Vec::new());
    for i in 0..b as u64 {
        let g = first_sample + i;
        let (e, t) = data.samples[sample_at(cfg.seed, data.samples.len(), g, perm)];
        let ep = &data.episodes[e];
        let n = ep.steps();
        let mut aug_rng = rng_for(cfg.seed, g, 2);
        let images = ep
            .cameras
            .iter()
            .map(|c| PolicyImage { key: c.key.clone(), height: size, width: size, rgb: augment(&c.images[t], size, !c.key.contains("wrist"), &cfg.augment, &mut aug_rng) })
            .collect();
        // The keypoints at the episode's earlier policy calls, as an evaluation collects them.
        let history: Vec<Vec<[f32; 3]>> = (1..=t / cx.replan_steps).rev().map(|k| ep.keypoints[t - k * cx.replan_steps].clone()).collect();
        obs.push(PolicyObservation {
            images,
            state: ep.state[t].clone(),
            prompt: ep.prompt.clone(),
            keypoints: ep.keypoints[t].clone(),
            keypoint_history: history,
            cameras: Vec::new(),
            noise_seed: 0,
        });
        for k in 0..h {
            let (a, ok) = if t + k < n { (ep.actions[t + k], 1.0) } else { (ep.actions[n - 1], 0.0) };
            let mut a = a.to_vec();
            cx.norm.actions.normalize(&mut a);
            a.resize(d, 0.0);
            actions.extend(a);
            valid.push(ok);
        }
        let mut rng = rng_for(cfg.seed, g, 3);
        noise.extend((0..h * d).map(|_| -> f32 { StandardNormal.sample(&mut rng) }));
        time.push(sample_time(&mut rng));
        if let Some(geo) = &m.geopredict {
            let mut track_valid = Vec::with_capacity(h + 1);
            for tau in 0..=h {
                track_valid.push(if t + tau < n { 1.0f32 } else { 0.0 });
            }
            for kp in 0..geo.num_keypoints {
                for tau in 0..=h {
                    tracks.extend_from_slice(&ep.keypoints[(t + tau).min(n - 1)][kp]);
                }
            }
            let mut views = Vec::new();
            let depth_steps = if geo.depth == DepthSource::None { &[][..] } else { &cfg.data.depth_steps[..] };
            for &tau in depth_steps.iter().filter(|&&tau| tau <= h && t + tau < n) {
                for c in &ep.cameras {
                    let pose = c.cam_to_world[t + tau];
                    views.push(DepthTarget { tau, camera: Camera { world_to_cam: world_to_cam(&pose), ..c.camera.clone() }, cam_to_world: pose, depth: c.depth[t + tau].clone() });
                }
            }
            depth.push((views, track_valid));
        }
    }
    let inputs = model_inputs(m, Some(cx.norm), Some(cx.tokenizer), &obs, cx.dev)?;
    let geo = match &m.geopredict {
        Some(g) => {
            let track_valid: Vec<f32> = depth.iter().flat_map(|(_, v)| v.iter().copied()).collect();
            Some(GeoTargets {
                tracks: Tensor::from_vec(tracks, (b, g.num_keypoints, h + 1, 3), cx.dev)?,
                track_valid: Some(Tensor::from_vec(track_valid, (b, h + 1), cx.dev)?),
                depth: depth.into_iter().map(|(c, _)| c).collect(),
            })
        }
        None => None,
    };
    Ok(TrainBatch {
        inputs,
        actions: Tensor::from_vec(actions, (b, h, d), cx.dev)?,
        action_valid: Tensor::from_vec(valid, (b, h), cx.dev)?,
        noise: Tensor::from_vec(noise, (b, h, d), cx.dev)?,
        time,
        geo,
    })
}

/// `train.json`: what a checkpoint was trained on and how far it got.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct TrainRecord {
    pub format: String,
    /// sha256 of the config's canonical JSON: a resumed run must use the same config.
    pub config_sha256: String,
    pub data: Vec<String>,
    /// Every episode trained on (dataset folder / key): a resumed run must see the same data.
    pub episodes: Vec<String>,
    pub init_states: String,
    pub samples: usize,
    pub num_params: usize,
    pub step: u64,
    /// Training wall time over every resumed part.
    pub wall_s: f64,
    pub samples_per_s: f64,
    /// Where the last run (since its start or resume) spent its steps' time.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub phase_seconds: Option<PhaseSeconds>,
    pub peak_rss_mb: f64,
    pub last: Option<StepReport>,
    /// Running means of the last 100 steps' losses.
    pub final_losses: Option<[f32; 4]>,
    pub harness: String,
}

const RECORD_FORMAT: &str = "geopredict-train/1";
const CSV_HEADER: &str = "step,lr,loss_total,loss_action,loss_track,loss_depth,grad_norm,samples_per_s,wall_s";

fn config_sha(cfg: &TrainConfig) -> Result<String> {
    use sha2::{Digest, Sha256};
    let json = serde_json::to_string(&serde_json::to_value(cfg)?)?;
    Ok(format!("{:x}", Sha256::digest(json.as_bytes())))
}

fn peak_rss_mb() -> f64 {
    let status = std::fs::read_to_string("/proc/self/status").unwrap_or_default();
    status.lines().find_map(|l| l.strip_prefix("VmHWM:")).and_then(|v| v.trim().trim_end_matches("kB").trim().parse::<f64>().ok()).map_or(0.0, |kb| kb / 1024.0)
}

/// Trains (or resumes) as `args` says; returns the record written to `train.json`.
pub fn run(args: &TrainArgs) -> Result<TrainRecord> {
    let cfg = TrainConfig::load(&args.config)?;
    ensure!(
        (1..=cfg.batch_size).contains(&cfg.shards),
        "{}: shards = {} must be between 1 and batch_size ({})",
        args.config.display(),
        cfg.shards,
        cfg.batch_size
    );
    if cfg.shards > 1 {
        geopredict_policy::train::single_threaded_ops();
    }
    let protocol = Protocol::load(&cfg.data.protocol)?;
    let sha = config_sha(&cfg)?;
    let out = &args.out;
    let record_path = out.join("train.json");
    let previous: Option<TrainRecord> = if record_path.exists() {
        let text = std::fs::read_to_string(&record_path)?;
        let r: TrainRecord = serde_json::from_str(&text).with_context(|| format!("{} is corrupt; delete {} to start over", record_path.display(), out.display()))?;
        ensure!(r.format == RECORD_FORMAT, "{} is format {}, this harness writes {RECORD_FORMAT}", record_path.display(), r.format);
        ensure!(r.config_sha256 == sha, "{} was trained with another config (sha256 {}); use a new --out or the same --config", out.display(), &r.config_sha256[..12]);
        Some(r)
    } else if out.exists() && std::fs::read_dir(out)?.next().is_some() {
        bail!("{} exists and is not a training checkpoint (no train.json); choose a new --out (nothing was written)", out.display());
    } else {
        None
    };
    let total_steps = args.steps.unwrap_or(cfg.steps);
    let dev = Device::Cpu;
    let model_size = cfg.model_json(1)?.get("vision").and_then(|v| v.get("image_size")).and_then(|v| v.as_u64()).context("the model config's vision section needs image_size")? as usize;

    eprintln!("train: loading {:?} (init states {})", args.data, cfg.data.init_states);
    let data = load_data(args, &cfg, &protocol, model_size)?;
    if let Some(r) = &previous {
        ensure!(r.episodes == data.keys, "{} was trained on other episodes ({} then, {} now); use a new --out or the same --data", out.display(), r.episodes.len(), data.keys.len());
    }
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;

    // Tokenizer and norm stats come from the data once and are kept with the checkpoint.
    let tok_path = out.join("tokenizer.model");
    let ns_path = out.join("norm_stats.json");
    if previous.is_none() {
        match &cfg.init {
            Some(init) => {
                let src = TOKENIZER_FILES.iter().map(|f| init.join(f)).find(|p| p.exists()).with_context(|| format!("the init checkpoint {} has no tokenizer ({TOKENIZER_FILES:?})", init.display()))?;
                std::fs::copy(&src, &tok_path).with_context(|| format!("copying {}", src.display()))?;
            }
            None => {
                let prompts: Vec<String> = data.episodes.iter().map(|e| e.prompt.clone()).collect();
                std::fs::write(&tok_path, vocabulary_model(&prompts))?;
            }
        }
        let states: Vec<Vec<f32>> = data.episodes.iter().flat_map(|e| e.state.iter().cloned()).collect();
        let actions: Vec<Vec<f32>> = data.episodes.iter().flat_map(|e| e.actions.iter().map(|a| a.to_vec())).collect();
        let mut stats = NormStats::compute(&states, &actions)?;
        if let Some(floor) = &cfg.data.state_std_floor {
            floor_state_std(&mut stats, floor)?;
        }
        stats.write(&ns_path)?;
        // The config as trained (with any `base` merged in).
        std::fs::write(out.join("train.toml"), toml::to_string(&cfg)?)?;
    }
    let tokenizer = Tokenizer::from_file(&tok_path)?;
    let norm = NormStats::from_file(&ns_path)?;
    let model_json = cfg.model_json(tokenizer.vocab_size())?;
    let model_cfg: Config = serde_json::from_value(model_json.clone()).context("the config's [model] section")?;
    model_cfg.validate()?;

    let mut trainer = match &previous {
        Some(_) => Trainer::resume(out, &model_cfg, cfg.optim, &dev)?,
        None => {
            let weights = match &cfg.init {
                Some(init) => Weights::load(&safetensors_files(init)?, &dev)?,
                None => Default::default(),
            };
            Trainer::new(Trainable::new(&model_cfg, weights, cfg.seed, &dev)?, cfg.optim)?
        }
    };
    let start = trainer.step();
    eprintln!(
        "train: {} episodes, {} samples, {:.2} M parameters, batch {}, step {start} of {total_steps}",
        data.episodes.len(),
        data.samples.len(),
        trainer.num_params() as f64 / 1e6,
        cfg.batch_size
    );

    // losses.csv: keep the rows before the resumed step (a crash may have logged past the save).
    let csv_path = out.join("losses.csv");
    let mut rows: Vec<String> = match std::fs::read_to_string(&csv_path) {
        Ok(text) => text.lines().skip(1).filter(|l| l.split(',').next().and_then(|s| s.parse::<u64>().ok()).is_some_and(|s| s < start)).map(str::to_string).collect(),
        Err(_) => Vec::new(),
    };
    let mut csv = std::fs::File::create(&csv_path)?;
    writeln!(csv, "{CSV_HEADER}")?;
    for r in &rows {
        writeln!(csv, "{r}")?;
    }

    let cx = BatchContext { cfg: &cfg, model: &model_cfg, norm: &norm, tokenizer: &tokenizer, replan_steps: protocol.replan_steps, dev: &dev };
    let bar = indicatif::ProgressBar::new(total_steps);
    bar.set_style(indicatif::ProgressStyle::with_template("{bar:30} {pos}/{len} steps {msg} [{elapsed} < {eta}]").expect("template"));
    bar.set_position(start);
    let mut perm = None;
    let wall_before = previous.as_ref().map_or(0.0, |r| r.wall_s);
    let segment = std::time::Instant::now();
    let mut last = previous.as_ref().and_then(|r| r.last);
    let mut record = previous.clone();
    let write_record = |trainer: &Trainer, last: Option<StepReport>, rows: &[String], wall: f64, done: u64| -> Result<TrainRecord> {
        let means = final_means(rows);
        let rec = TrainRecord {
            format: RECORD_FORMAT.into(),
            config_sha256: sha.clone(),
            data: args.data.iter().map(|d| d.display().to_string()).collect(),
            episodes: data.keys.clone(),
            init_states: cfg.data.init_states.clone(),
            samples: data.samples.len(),
            num_params: trainer.num_params(),
            step: trainer.step(),
            wall_s: wall,
            samples_per_s: if done > 0 { (done * cfg.batch_size as u64) as f64 / segment.elapsed().as_secs_f64() } else { previous.as_ref().map_or(0.0, |r| r.samples_per_s) },
            phase_seconds: (done > 0).then_some(trainer.seconds),
            peak_rss_mb: peak_rss_mb(),
            last,
            final_losses: means,
            harness: format!("geopredict-eval {} ({})", env!("CARGO_PKG_VERSION"), crate::results::stamp::git_revision()),
        };
        let tmp = record_path.with_extension("json.tmp");
        std::fs::write(&tmp, serde_json::to_string_pretty(&rec)?)?;
        std::fs::rename(&tmp, &record_path)?;
        Ok(rec)
    };
    if previous.is_none() {
        // A new folder is a complete step-0 checkpoint from the start: an interrupted first
        // save-interval resumes instead of leaving a folder that is neither new nor resumable.
        trainer.save(out, &model_json)?;
        record = Some(write_record(&trainer, None, &rows, 0.0, 0)?);
    }
    for step in start..total_steps {
        let data_start = std::time::Instant::now();
        let shards = (0..cfg.shards)
            .map(|i| {
                let (from, to) = (i * cfg.batch_size / cfg.shards, (i + 1) * cfg.batch_size / cfg.shards);
                build_batch(&cx, &data, step * cfg.batch_size as u64 + from as u64, to - from, &mut perm)
            })
            .collect::<Result<Vec<_>>>()?;
        trainer.seconds.data += data_start.elapsed().as_secs_f64();
        let rep = trainer.train_step_sharded(&shards).map_err(|e| anyhow::anyhow!("training step {step}: {e}"))?;
        let elapsed = segment.elapsed().as_secs_f64();
        let sps = ((step + 1 - start) * cfg.batch_size as u64) as f64 / elapsed;
        let row = format!("{},{:e},{},{},{},{},{},{:.2},{:.1}", rep.step, rep.lr, rep.total, rep.action, rep.track, rep.depth, rep.grad_norm, sps, wall_before + elapsed);
        writeln!(csv, "{row}")?;
        rows.push(row);
        last = Some(rep);
        bar.set_message(format!("loss {:.4} (action {:.4} track {:.4} depth {:.4}) {sps:.1} samples/s", rep.total, rep.action, rep.track, rep.depth));
        bar.inc(1);
        let done = step + 1;
        if done % cfg.save_every == 0 || done == total_steps {
            csv.flush()?;
            trainer.save(out, &model_json)?;
            record = Some(write_record(&trainer, last, &rows, wall_before + segment.elapsed().as_secs_f64(), done - start)?);
            plot(&csv_path, &out.join("losses.png"));
            if cfg.keep_every.is_some_and(|k| done % k == 0) {
                keep_snapshot(out, done)?;
            }
        }
    }
    bar.finish();
    if start < total_steps {
        let p = trainer.seconds;
        eprintln!(
            "train: steps {start}-{total_steps} took {:.0} s: data {:.1} s, forward {:.1} s, backward {:.1} s (rasterizer {:.1} s of both), optimizer {:.1} s ({} shard(s); forward and backward are thread-seconds)",
            segment.elapsed().as_secs_f64(),
            p.data,
            p.forward,
            p.backward,
            p.rasterizer,
            p.optimizer,
            cfg.shards
        );
    }
    if start >= total_steps {
        eprintln!("train: {} is already at step {start}; nothing to do", out.display());
    }
    let record = match record {
        Some(r) => r,
        None => write_record(&trainer, last, &rows, wall_before, 0)?,
    };
    write_model_card(out, &cfg, &record, &model_cfg, &args.config)?;
    Ok(record)
}

/// The files of `out` that make a loadable checkpoint, copied into `out/step-<step>/`.
fn keep_snapshot(out: &Path, step: u64) -> Result<()> {
    let dir = out.join(format!("step-{step}"));
    let tmp = out.join(format!("step-{step}.tmp"));
    let _ = std::fs::remove_dir_all(&tmp);
    std::fs::create_dir_all(&tmp)?;
    for f in ["model.safetensors", "config.json", "norm_stats.json", "tokenizer.model", "train.toml"] {
        std::fs::copy(out.join(f), tmp.join(f)).with_context(|| format!("keeping {} of step {step}", f))?;
    }
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::rename(&tmp, &dir)?;
    Ok(())
}

/// Running means of the last 100 rows: total, action, track, depth.
fn final_means(rows: &[String]) -> Option<[f32; 4]> {
    let tail = &rows[rows.len().saturating_sub(100)..];
    if tail.is_empty() {
        return None;
    }
    let mut acc = [0f32; 4];
    for r in tail {
        let v: Vec<f32> = r.split(',').skip(2).take(4).filter_map(|x| x.parse().ok()).collect();
        for (a, x) in acc.iter_mut().zip(v) {
            *a += x;
        }
    }
    Some(acc.map(|a| a / tail.len() as f32))
}

/// losses.png through matplotlib in the pinned Python env; a plot that cannot be drawn is
/// reported and skipped (the CSV holds the numbers).
fn plot(csv: &Path, png: &Path) {
    let result = (|| -> Result<()> {
        let env = geopredict_envs::pyenv::ensure(geopredict_envs::pyenv::Stack::Reference)?;
        let script = geopredict_envs::pyenv::project_root().join("envs/python/tools/plot_losses.py");
        let out = std::process::Command::new(env.python()).arg(script).arg(csv).arg(png).output()?;
        ensure!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr).lines().last().unwrap_or(""));
        Ok(())
    })();
    if let Err(e) = result {
        eprintln!("train: losses.png not drawn ({e:#}); losses.csv has the numbers");
    }
}

fn write_model_card(out: &Path, cfg: &TrainConfig, r: &TrainRecord, m: &Config, config_path: &Path) -> Result<()> {
    let f = m.flops_per_chunk();
    let losses = r.final_losses.map_or("-".to_string(), |l| format!("total {:.4}, action {:.4}, track {:.4}, depth {:.4}", l[0], l[1], l[2], l[3]));
    let geo = match &m.geopredict {
        Some(g) => format!("GeoPredict: {} keypoints, history {}, {} spatial tokens ({:?} coarse voxels of {} m / {}), depth supervised at τ ∈ {:?} on {}x{} targets", g.num_keypoints, g.history_len, g.num_spatial_tokens(), g.coarse_dims(), g.voxel_size, g.downsample, cfg.data.depth_steps, cfg.data.depth_size, cfg.data.depth_size),
        None => "pi0 only (no GeoPredict heads)".to_string(),
    };
    let card = format!(
        "# Model card: {name}\n\n{desc}\n\n\
         | | |\n|---|---|\n\
         | model | pi0 in candle: SigLIP {vw}x{vd} (patch {p}, {img} px), LM {lw}x{ld}, action expert {ew}x{ed}, horizon {h}; {geo} |\n\
         | parameters | {params:.2} M |\n\
         | cost | {gf:.2} GFLOP per action chunk ({steps} denoising steps) |\n\
         | data | {n_eps} episodes, {samples} samples, init states {init}, from {data} |\n\
         | training | {step} steps of batch {bs} (seed {seed}), AdamW peak lr {lr:e}, warm-up {wu}, cosine to {end_lr:e} at {ds}, clip {clip}{ema} |\n\
         | wall time | {wall:.0} s ({sps:.1} samples/s, peak RSS {rss:.0} MB) on this harness's machine |\n\
         | final losses | {losses} (mean of the last 100 steps) |\n\
         | harness | {harness} |\n\n\
         Trained by `geopredict-eval train --config {cfgfile} --data ... --out ...`; `train.json`\n\
         lists every episode, `losses.csv`/`losses.png` the curves. Evaluate with\n\
         `geopredict-eval --policy {policy} --checkpoint <this folder>` on init states the data\n\
         did not use.\n",
        name = out.file_name().map_or("checkpoint".into(), |n| n.to_string_lossy().to_string()),
        desc = cfg.description,
        vw = m.vision.width,
        vd = m.vision.depth,
        p = m.vision.patch_size,
        img = m.vision.image_size,
        lw = m.paligemma_lm.width,
        ld = m.paligemma_lm.depth,
        ew = m.action_expert.width,
        ed = m.action_expert.depth,
        h = m.action_horizon,
        params = r.num_params as f64 / 1e6,
        gf = f.total() / 1e9,
        steps = m.num_denoising_steps,
        n_eps = r.episodes.len(),
        samples = r.samples,
        init = r.init_states,
        data = r.data.join(", "),
        step = r.step,
        bs = cfg.batch_size,
        seed = cfg.seed,
        lr = cfg.optim.schedule.peak_lr,
        wu = cfg.optim.schedule.warmup_steps,
        end_lr = cfg.optim.schedule.end_lr,
        ds = cfg.optim.schedule.decay_steps,
        clip = cfg.optim.clip_grad_norm,
        ema = cfg.optim.ema_decay.map_or(String::new(), |d| format!("; the weights are their moving average (EMA decay {d})")),
        wall = r.wall_s,
        sps = r.samples_per_s,
        rss = r.peak_rss_mb,
        harness = r.harness,
        cfgfile = config_path.display(),
        policy = if m.geopredict.is_some() { "geopredict" } else { "pi0" },
    );
    std::fs::write(out.join("model_card.md"), card)?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tasks_train(name: &str) -> PathBuf {
        geopredict_envs::pyenv::project_root().join("tasks/train").join(name)
    }

    #[test]
    fn shipped_configs_load_and_the_ablations_are_table_3s_columns() {
        let small = TrainConfig::load(&tasks_train("small.toml")).unwrap();
        let m: Config = serde_json::from_value(small.model_json(300).unwrap()).unwrap();
        m.validate().unwrap();
        assert_eq!(m.paligemma_lm.vocab_size, 300);
        // What the checkpoint will say it was trained with: JAX's time-embedding arithmetic.
        assert_eq!(small.model_json(300).unwrap()["time_posemb"]["periods"], "jax");
        // (history, future tracks, depth) per column; None: pi0.
        let columns = [
            ("pi0", None),
            ("history", Some((true, false, DepthSource::None))),
            ("future", Some((true, true, DepthSource::None))),
            ("depth_only", Some((false, false, DepthSource::Init))),
            ("tracks_depth", Some((true, true, DepthSource::Init))),
            ("full", Some((true, true, DepthSource::Total))),
        ];
        for (name, want) in columns {
            // The full model is the small config itself: the default's recipe is Table 3's last column.
            let file = if name == "full" { "small.toml".to_string() } else { format!("ablation/{name}.toml") };
            let cfg = TrainConfig::load(&tasks_train(&file)).unwrap();
            // The same budget and data as the small config; only the model differs.
            assert_eq!((cfg.steps, cfg.batch_size, cfg.seed, &cfg.data.init_states, cfg.optim), (small.steps, small.batch_size, small.seed, &small.data.init_states, small.optim), "{name}");
            let m: Config = serde_json::from_value(cfg.model_json(300).unwrap()).unwrap();
            m.validate().unwrap();
            assert_eq!(m.vision, serde_json::from_value::<Config>(small.model_json(300).unwrap()).unwrap().vision);
            assert_eq!(m.geopredict.as_ref().map(|g| (g.history, g.future_tracks, g.depth)), want, "{name}");
        }
        // The multitask pair: small's model on more data, two shards; the baseline is the
        // same budget without GeoPredict's parts.
        let multi = TrainConfig::load(&tasks_train("multitask/object.toml")).unwrap();
        let base = TrainConfig::load(&tasks_train("multitask/object-pi0.toml")).unwrap();
        assert_eq!((multi.shards, multi.batch_size, multi.steps, multi.keep_every, multi.data.init_states.as_str()), (2, 32, 6000, Some(1000), "0-19"));
        assert_eq!(multi.model_json(300).unwrap(), small.model_json(300).unwrap());
        assert_eq!((base.steps, base.batch_size, base.shards, base.seed, base.optim, &base.data.init_states, base.augment), (multi.steps, multi.batch_size, multi.shards, multi.seed, multi.optim, &multi.data.init_states, multi.augment));
        let m: Config = serde_json::from_value(base.model_json(300).unwrap()).unwrap();
        assert!(m.geopredict.is_none() && base.data.depth_steps.is_empty());
        // The paper's config starts from an init checkpoint (its model section is that one's).
        let paper = TrainConfig::load(&tasks_train("paper.toml")).unwrap();
        assert_eq!((paper.steps, paper.batch_size, paper.optim.schedule.peak_lr, paper.data.depth_steps.len()), (40_000, 32, 2.5e-5, 51));
        assert!(paper.model.is_none() && paper.init.as_ref().unwrap().starts_with(tasks_train("")));
        assert!(paper.model_json(0).unwrap_err().to_string().contains("init checkpoint"));
        // Stage 2 continues the shipped checkpoint with small's model on a fresh schedule.
        let stage2 = TrainConfig::load(&tasks_train("small-stage2.toml")).unwrap();
        let shipped = geopredict_envs::pyenv::project_root().join("checkpoints/geopredict-small-libero-object");
        assert_eq!(stage2.init.as_deref().map(|p| p.canonicalize().unwrap()), Some(shipped.canonicalize().unwrap()));
        assert_eq!((stage2.steps, stage2.seed, stage2.model_json(300).unwrap()), (1800, 1, small.model_json(300).unwrap()));
        // The fine-tune (a DAgger round, or its control): small's model, data and augmentation
        // from the default checkpoint, 1000 steps on a fresh warm-up and cosine to 1e-5.
        let finetune = TrainConfig::load(&tasks_train("small-finetune.toml")).unwrap();
        let default = geopredict_envs::pyenv::project_root().join("checkpoints/geopredict-small-libero-object-3seeds");
        assert_eq!(finetune.init.as_deref().map(|p| p.canonicalize().unwrap()), Some(default.canonicalize().unwrap()));
        let s = finetune.optim.schedule;
        assert_eq!((finetune.steps, s.warmup_steps, s.peak_lr, s.decay_steps, s.end_lr), (1000, 50, 3e-4, 1000, 1e-5));
        assert_eq!((finetune.batch_size, &finetune.data, finetune.augment, finetune.model_json(300).unwrap()), (small.batch_size, &small.data, small.augment, small.model_json(300).unwrap()));
        // The DAgger recipe: small without its crop, then a round from that checkpoint.
        let smooth = TrainConfig::load(&tasks_train("small-smooth.toml")).unwrap();
        assert_eq!((smooth.augment.crop_scale, smooth.steps, smooth.model_json(300).unwrap()), (1.0, small.steps, small.model_json(300).unwrap()));
        let dagger = TrainConfig::load(&tasks_train("small-dagger.toml")).unwrap();
        assert!(dagger.init.as_ref().unwrap().ends_with("results/checkpoints/small-object0-g03"), "{:?}", dagger.init);
        assert_eq!((dagger.augment, dagger.steps, dagger.optim.schedule.decay_steps), (smooth.augment, 1500, 1500));
        let h10 = TrainConfig::load(&tasks_train("small-h10.toml")).unwrap();
        let m: Config = serde_json::from_value(h10.model_json(300).unwrap()).unwrap();
        assert_eq!((m.action_horizon, h10.data.depth_steps.clone(), h10.augment), (10, vec![0, 10], smooth.augment));
        // EMA: small's recipe with only the moving average added; small itself has none, so its
        // config hash (and the resumability of runs made before the field) is unchanged.
        let ema = TrainConfig::load(&tasks_train("small-ema.toml")).unwrap();
        assert_eq!(ema.optim.ema_decay, Some(0.99));
        assert_eq!(small.optim.ema_decay, None);
        assert!(!serde_json::to_string(&small.optim).unwrap().contains("ema"));
        assert_eq!((ema.steps, ema.seed, &ema.data, ema.augment, ema.model_json(300).unwrap()), (small.steps, small.seed, &small.data, small.augment, small.model_json(300).unwrap()));
        assert_eq!(geopredict_policy::train::trainer::OptimConfig { ema_decay: None, ..ema.optim }, small.optim);
        // Five seeds: small's recipe for 3400 steps, its cosine stretched to the end of the run.
        let five = TrainConfig::load(&tasks_train("small-5seeds.toml")).unwrap();
        assert_eq!((five.steps, five.optim.schedule.decay_steps), (3400, 3400));
        let mut schedule = five.optim.schedule;
        schedule.decay_steps = small.optim.schedule.decay_steps;
        assert_eq!(geopredict_policy::train::trainer::OptimConfig { schedule, ..five.optim }, small.optim);
        assert_eq!((five.seed, five.batch_size, &five.data, five.augment, five.model_json(300).unwrap()), (small.seed, small.batch_size, &small.data, small.augment, small.model_json(300).unwrap()));
        // Other training seeds: small's recipe with only the seed changed.
        for seed in [1, 2] {
            let other = TrainConfig::load(&tasks_train(&format!("small-seed{seed}.toml"))).unwrap();
            assert_eq!(other.seed, seed);
            assert_eq!((other.steps, other.batch_size, &other.data, other.augment, other.optim, other.model_json(300).unwrap()), (small.steps, small.batch_size, &small.data, small.augment, small.optim, small.model_json(300).unwrap()));
        }
        // Single levers at training seeds 0 and 1: small's recipe with only these model keys (and
        // the seed) changed. 64 px cameras; 192 wide in every tower (head_dim stays 32).
        let wide: Vec<(&str, &str, u64)> = ["vision", "paligemma_lm", "action_expert"]
            .into_iter()
            .flat_map(|t| [(t, "width", 192), (t, "mlp_dim", 384), (t, "num_heads", 6)])
            .collect();
        let levers = [("small-64px", vec![("vision", "image_size", 64)]), ("small-w192", wide)];
        let base = small.model_json(300).unwrap();
        for (name, changed) in &levers {
            for (file, seed) in [(format!("{name}.toml"), 0), (format!("{name}-seed1.toml"), 1)] {
                let lever = TrainConfig::load(&tasks_train(&file)).unwrap();
                let mut m = lever.model_json(300).unwrap();
                assert_eq!(lever.seed, seed, "{file}");
                for &(tower, key, value) in changed {
                    assert_eq!(m[tower][key].as_u64(), Some(value), "{file} {tower}.{key}");
                    m[tower][key] = base[tower][key].clone();
                }
                assert_eq!((lever.steps, lever.batch_size, &lever.data, lever.augment, lever.optim, m), (small.steps, small.batch_size, &small.data, small.augment, small.optim, base.clone()), "{file}");
            }
        }
        // The norm-stats floor: small's recipe with only data.state_std_floor set (orientation
        // 0.1 rad, fingers 1 cm); small itself has none, so its config (and hash) is unchanged.
        assert!(small.data.state_std_floor.is_none() && !toml::to_string(&small.data).unwrap().contains("floor"));
        for (file, seed) in [("small-statefloor.toml", 0), ("small-statefloor-seed1.toml", 1)] {
            let floored = TrainConfig::load(&tasks_train(file)).unwrap();
            assert_eq!((floored.seed, floored.data.state_std_floor.clone()), (seed, Some(vec![0.0, 0.0, 0.0, 0.1, 0.1, 0.1, 0.01, 0.01])), "{file}");
            let data = DataConfig { state_std_floor: None, ..floored.data.clone() };
            assert_eq!((floored.steps, &data, floored.augment, floored.optim, floored.model_json(300).unwrap()), (small.steps, &small.data, small.augment, small.optim, small.model_json(300).unwrap()), "{file}");
        }
        // A drop of a key the base lacks is an error, not a silent no-op.
        let dir = tempfile::tempdir().unwrap();
        let bad = dir.path().join("bad.toml");
        std::fs::write(&bad, format!("base = {:?}\ndrop = [\"model.nothing\"]\n", tasks_train("small.toml").display().to_string())).unwrap();
        assert!(TrainConfig::load(&bad).unwrap_err().to_string().contains("no such key"));
    }

    #[test]
    fn state_std_floor_raises_only_the_narrow_dimensions() {
        let states = vec![vec![0.0, 3.14, 0.04], vec![1.0, 3.16, 0.04]];
        let mut stats = NormStats::compute(&states, &[vec![0.0]]).unwrap();
        let mean = stats.state.mean.clone();
        floor_state_std(&mut stats, &[0.0, 0.1, 0.01]).unwrap();
        assert_eq!(stats.state.std, vec![0.5, 0.1, 0.01]);
        // The mean and the actions' stats are the data's.
        assert_eq!((&stats.state.mean, &stats.actions.std), (&mean, &vec![0.0]));
        let err = floor_state_std(&mut stats, &[0.1]).unwrap_err().to_string();
        assert!(err.contains("1 values for a 3-D state"), "{err}");
    }

    #[test]
    fn sample_order_is_a_seeded_permutation_per_epoch() {
        let mut cache = None;
        let n = 10;
        let epoch0: Vec<usize> = (0..10).map(|g| sample_at(5, n, g, &mut cache)).collect();
        let epoch1: Vec<usize> = (10..20).map(|g| sample_at(5, n, g, &mut cache)).collect();
        let mut sorted = epoch0.clone();
        sorted.sort();
        assert_eq!(sorted, (0..10).collect::<Vec<_>>());
        assert_ne!(epoch0, epoch1);
        // The same sample number gives the same sample, whatever came before.
        let mut fresh = None;
        assert_eq!(sample_at(5, n, 13, &mut fresh), epoch1[3]);
        assert_ne!((0..10).map(|g| sample_at(6, n, g, &mut None)).collect::<Vec<_>>(), epoch0);
    }

    #[test]
    fn depth_targets_keep_the_camera_geometry() {
        // A 128 px camera sampled to 32: pixel (r, c) reads input (4r + 2, 4c + 2).
        let k = [[154.5, 0.0, 64.0], [0.0, 154.5, 64.0], [0.0, 0.0, 1.0]];
        let (cam, fy, fx) = depth_camera(k, 128, 128, 32).unwrap();
        assert_eq!((fy, fx), (4, 4));
        for r in [0usize, 7, 31] {
            // The input pixel's ray equals the output pixel's ray.
            let u_in = (4 * r + 2) as f64;
            let ray_in = (u_in - k[0][2]) / k[0][0];
            let ray_out = (r as f64 - cam.intrinsics[0][2] as f64) / cam.intrinsics[0][0] as f64;
            assert!((ray_in - ray_out).abs() < 1e-6, "{ray_in} vs {ray_out}");
        }
        assert!(depth_camera(k, 128, 128, 48).is_err());
    }

    #[test]
    fn augmentation_is_seeded_and_identity_when_off() {
        let img: Vec<u8> = (0..8 * 8 * 3).map(|i| (i * 5 % 256) as u8).collect();
        let off = AugmentConfig { crop_scale: 1.0, brightness: 0.0, contrast: 0.0, saturation: 0.0 };
        assert_eq!(augment(&img, 8, true, &off, &mut rng_for(0, 0, 2)), img);
        let on = AugmentConfig::default();
        let a = augment(&img, 8, true, &on, &mut rng_for(0, 7, 2));
        assert_eq!(a, augment(&img, 8, true, &on, &mut rng_for(0, 7, 2)));
        assert_ne!(a, img);
        assert_ne!(a, augment(&img, 8, true, &on, &mut rng_for(0, 8, 2)));
    }
}
