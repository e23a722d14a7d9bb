//! One training step (masked L_total, global-norm clipping, AdamW at the scheduled rate) and
//! the checkpoint it writes: `model.safetensors` + `config.json` load as any pi0/GeoPredict
//! checkpoint; `train_state.safetensors` holds the optimiser's moments and step, so a resumed
//! run continues exactly where the uninterrupted one would be. With `ema_decay` (openpi's
//! `TrainConfig.ema_decay`) `model.safetensors` holds the exponential moving average of the
//! weights, what openpi evaluates, and `train_state.safetensors` the raw weights as well.

use super::adamw::{AdamW, AdamWConfig};
use super::schedule::Schedule;
use super::Trainable;
use crate::io::checkpoint::Weights;
use crate::config::Config;
use crate::geopredict::{total_loss, GeoLoss, GeoNorm, GeoTargets};
use crate::model::pi0::{Pi0, Pi0Inputs};
use anyhow::Context;
use candle_core::{DType, Device, Result, Tensor, Var};
use safetensors::tensor::{Dtype, TensorView};
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::path::{Path, PathBuf};

/// Optimiser settings of a training config.
#[derive(Debug, Clone, Copy, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct OptimConfig {
    #[serde(default)]
    pub adamw: AdamWConfig,
    pub schedule: Schedule,
    /// Global gradient-norm clip (openpi: 1.0).
    #[serde(default = "default_clip")]
    pub clip_grad_norm: f64,
    /// Decay of the weights' exponential moving average, updated after every step from the
    /// initial weights (openpi: `ema = d · ema + (1 - d) · params`, its default 0.99); absent: none,
    /// and the checkpoint holds the last step's weights.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub ema_decay: Option<f64>,
}

fn default_clip() -> f64 {
    1.0
}

/// One batch, built by the caller (the harness builds it from recorded episodes).
pub struct TrainBatch {
    pub inputs: Pi0Inputs,
    /// `[B, H, action_dim]`: normalised, zero-padded target actions.
    pub actions: Tensor,
    /// `[B, H]`: 1 for actions inside the episode, 0 for the padding past its end.
    pub action_valid: Tensor,
    /// `[B, H, action_dim]` flow-matching noise and the time of each example.
    pub noise: Tensor,
    pub time: Vec<f32>,
    /// GeoPredict's targets (absent for a pi0 model).
    pub geo: Option<GeoTargets>,
}

/// What one step reports.
#[derive(Debug, Clone, Copy, Serialize, Deserialize, PartialEq)]
pub struct StepReport {
    pub step: u64,
    pub lr: f64,
    pub action: f32,
    pub track: f32,
    pub depth: f32,
    pub total: f32,
    /// Before clipping.
    pub grad_norm: f32,
}

/// openpi's flow-matching time: `t = 0.999 · Beta(1.5, 1) + 0.001`.
pub fn sample_time(rng: &mut impl rand::Rng) -> f32 {
    use rand_distr::Distribution;
    let beta = rand_distr::Beta::new(1.5f32, 1.0).expect("valid Beta");
    beta.sample(rng) * 0.999 + 0.001
}

/// The denominators of a batch's three losses: real action steps, then [`GeoNorm`]'s
/// counts (absent for a pi0 model). A batch split into shards sums its shards' counts.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct LossNorm {
    pub actions: f32,
    pub geo: GeoNorm,
}

impl LossNorm {
    pub fn of(model: &Pi0, batch: &TrainBatch) -> Result<Self> {
        let actions = batch.action_valid.sum_all()?.to_scalar::<f32>()?;
        let geo = match (&model.geo, &batch.geo) {
            (Some(heads), Some(targets)) => heads.norm(targets)?,
            _ => GeoNorm::default(),
        };
        Ok(Self { actions, geo })
    }

    fn add(self, o: Self) -> Self {
        Self { actions: self.actions + o.actions, geo: GeoNorm { track: self.geo.track + o.geo.track, depth: self.geo.depth + o.geo.depth } }
    }
}

/// `L_total` with the padding past each episode's end left out of `L_action` and `L_track`,
/// each loss divided by its count in `norm` (the batch's own, or that of the whole batch
/// `batch` is a shard of: the shards' losses then sum to the whole batch's).
pub fn masked_loss(model: &Pi0, batch: &TrainBatch, norm: &LossNorm) -> Result<GeoLoss> {
    let out = model.compute_loss(&batch.inputs, &batch.noise, &batch.actions, &batch.time)?;
    let action = ((&out.loss * &batch.action_valid)?.sum_all()? / norm.actions.max(1.0) as f64)?;
    match (&model.geo, &batch.geo, &out.geo) {
        (Some(heads), Some(targets), Some(layout)) => {
            let (track, depth) = heads.losses(&out.prefix_out, layout, targets, &norm.geo)?;
            total_loss(&heads.cfg.loss_weights, action, track, depth)
        }
        (Some(_), None, _) => Err(candle_core::Error::Msg("a GeoPredict model needs GeoPredict targets in its batch".into())),
        _ => {
            let zero = Tensor::zeros((), DType::F32, action.device())?;
            Ok(GeoLoss { total: action.clone(), action, track: zero.clone(), depth: zero })
        }
    }
}

/// Where training steps spent their time, in seconds: forward and backward summed over the
/// shards' threads (so with shards they can add up to more than the wall time), the
/// rasterizer's share of both, and the optimiser (norm, clipping, AdamW, EMA) on the calling thread.
#[derive(Debug, Clone, Copy, Default, Serialize, Deserialize, PartialEq)]
pub struct PhaseSeconds {
    /// Building batches from the data (the caller's to add: the trainer gets them built).
    pub data: f64,
    pub forward: f64,
    pub backward: f64,
    pub rasterizer: f64,
    pub optimizer: f64,
}

/// One shard's losses (as shares of the whole batch's), the gradients of every var, and the
/// seconds of its forward and backward.
type ShardResult = ([f32; 4], Vec<Option<Tensor>>, [f64; 2]);

fn shard_gradients(model: &Pi0, vars: &[Var], batch: &TrainBatch, norm: &LossNorm) -> Result<ShardResult> {
    let t = std::time::Instant::now();
    let loss = masked_loss(model, batch, norm)?;
    let forward = t.elapsed().as_secs_f64();
    let grads = loss.total.backward()?;
    let s = |t: &Tensor| t.to_scalar::<f32>();
    let losses = [s(&loss.total)?, s(&loss.action)?, s(&loss.track)?, s(&loss.depth)?];
    Ok((losses, vars.iter().map(|v| grads.get(v.as_tensor()).cloned()).collect(), [forward, t.elapsed().as_secs_f64() - forward]))
}

pub struct Trainer {
    pub trainable: Trainable,
    pub opt: AdamW,
    pub cfg: OptimConfig,
    names: Vec<String>,
    vars: Vec<Var>,
    /// The moving average of `vars`, in their order (with `cfg.ema_decay`).
    ema: Option<Vec<Tensor>>,
    /// Time spent by the steps of this process so far.
    pub seconds: PhaseSeconds,
}

use crate::io::checkpoint::TRAIN_STATE_FILE as STATE_FILE;
const MODEL_FILE: &str = "model.safetensors";

impl Trainer {
    pub fn new(trainable: Trainable, cfg: OptimConfig) -> Result<Self> {
        let (names, vars): (Vec<String>, Vec<Var>) = trainable.named_vars().into_iter().unzip();
        let opt = AdamW::new(cfg.adamw, &vars)?;
        if let Some(d) = cfg.ema_decay {
            if !(0.0..1.0).contains(&d) {
                return Err(candle_core::Error::Msg(format!("optim.ema_decay is {d}: it must be in [0, 1)")));
            }
        }
        let ema = cfg.ema_decay.map(|_| vars.iter().map(|v| Ok(v.as_tensor().copy()?.detach())).collect::<Result<Vec<_>>>()).transpose()?;
        Ok(Self { trainable, opt, cfg, names, vars, ema, seconds: PhaseSeconds::default() })
    }

    /// The weights a checkpoint holds for evaluation, by name: the moving average with
    /// `ema_decay`, else the current weights.
    pub fn eval_weights(&self) -> Vec<(String, Tensor)> {
        let tensors: Vec<Tensor> = match &self.ema {
            Some(ema) => ema.clone(),
            None => self.vars.iter().map(|v| v.as_tensor().clone()).collect(),
        };
        self.names.iter().cloned().zip(tensors).collect()
    }

    /// Updates done so far.
    pub fn step(&self) -> u64 {
        self.opt.step
    }

    pub fn num_params(&self) -> usize {
        self.vars.iter().map(|v| v.elem_count()).sum()
    }

    /// Forward, backward, clip, update, on one batch.
    pub fn train_step(&mut self, batch: &TrainBatch) -> Result<StepReport> {
        self.train_step_sharded(std::slice::from_ref(batch))
    }

    /// [`Trainer::train_step`] on a batch given as shards (consecutive slices of its
    /// examples): each shard's forward and backward run on its own rayon thread, and the
    /// gradients add up, in shard order, to the whole batch's. This model's ops are too small
    /// to gain from splitting each across cores (candle's threads spend the time waiting on
    /// each other), so whole shards run in parallel instead, each op single-threaded
    /// ([`super::single_threaded_ops`]). Splitting changes only the order of floating-point sums.
    pub fn train_step_sharded(&mut self, shards: &[TrainBatch]) -> Result<StepReport> {
        use rayon::prelude::*;
        let model = self.trainable.model()?;
        let mut counts = LossNorm::default();
        for b in shards {
            counts = counts.add(LossNorm::of(&model, b)?);
        }
        let vars = &self.vars;
        let raster_before = crate::geopredict::render_op::raster_seconds();
        let parts: Vec<ShardResult> = if shards.len() == 1 {
            vec![shard_gradients(&model, vars, &shards[0], &counts)?]
        } else {
            shards.par_iter().map(|b| shard_gradients(&model, vars, b, &counts)).collect::<Result<_>>()?
        };
        let optimizer_start = std::time::Instant::now();
        self.seconds.rasterizer += crate::geopredict::render_op::raster_seconds() - raster_before;
        let mut losses = [0f32; 4];
        let mut grads: Vec<Option<Tensor>> = vec![None; vars.len()];
        for (l, g, [forward, backward]) in parts {
            self.seconds.forward += forward;
            self.seconds.backward += backward;
            for (acc, x) in losses.iter_mut().zip(l) {
                *acc += x;
            }
            for (acc, x) in grads.iter_mut().zip(g) {
                *acc = match (acc.take(), x) {
                    (Some(a), Some(x)) => Some((a + x)?),
                    (a, x) => a.or(x),
                };
            }
        }
        let mut sq = 0f64;
        for g in grads.iter().flatten() {
            sq += g.sqr()?.sum_all()?.to_scalar::<f32>()? as f64;
        }
        let norm = sq.sqrt();
        let grads = if norm > self.cfg.clip_grad_norm && norm.is_finite() {
            let s = self.cfg.clip_grad_norm / norm;
            grads.into_iter().map(|g| g.map(|g| g * s).transpose()).collect::<Result<Vec<_>>>()?
        } else {
            grads
        };
        if !norm.is_finite() {
            return Err(candle_core::Error::Msg(format!("gradient norm is {norm} at step {}: the loss diverged", self.opt.step)));
        }
        let step = self.opt.step;
        let lr = self.cfg.schedule.lr(step);
        self.opt.update(&self.vars, &grads, lr)?;
        if let (Some(ema), Some(d)) = (&mut self.ema, self.cfg.ema_decay) {
            for (e, v) in ema.iter_mut().zip(&self.vars) {
                // Detached: an op on a Var records its inputs, so each average would keep the
                // previous one alive and memory would grow by the model's size every step.
                *e = ((&*e * d)? + (v.as_tensor() * (1.0 - d))?)?.detach();
            }
        }
        self.seconds.optimizer += optimizer_start.elapsed().as_secs_f64();
        let [total, action, track, depth] = losses;
        Ok(StepReport { step, lr, action, track, depth, total, grad_norm: norm as f32 })
    }

    /// Writes `dir/model.safetensors` ([`Trainer::eval_weights`]), `dir/config.json` and
    /// `dir/train_state.safetensors` (moments, and with EMA the raw weights as `p.*`);
    /// each file goes through `*.tmp` + rename, and both tensor files carry the step so that
    /// a pair torn by a crash between the renames is refused on resume.
    pub fn save(&self, dir: &Path, config_json: &serde_json::Value) -> anyhow::Result<()> {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        let step = self.opt.step.to_string();
        let meta = HashMap::from([("step".to_string(), step)]);
        let weights = self.eval_weights();
        let mut state = Vec::with_capacity(3 * weights.len());
        for ((name, mo), var) in self.names.iter().zip(&self.opt.moments).zip(&self.vars) {
            state.push((format!("m.{name}"), mo.m.clone()));
            state.push((format!("v.{name}"), mo.v.clone()));
            if self.ema.is_some() {
                state.push((format!("p.{name}"), var.as_tensor().clone()));
            }
        }
        write_atomic(&dir.join(STATE_FILE), &state, &meta)?;
        write_atomic(&dir.join(MODEL_FILE), &weights, &meta)?;
        let tmp = dir.join("config.json.tmp");
        std::fs::write(&tmp, serde_json::to_string_pretty(config_json)?)?;
        std::fs::rename(&tmp, dir.join("config.json"))?;
        Ok(())
    }

    /// Resumes from a directory [`Trainer::save`] wrote.
    pub fn resume(dir: &Path, cfg: &Config, optim: OptimConfig, dev: &Device) -> anyhow::Result<Self> {
        let model_path = dir.join(MODEL_FILE);
        let state_path = dir.join(STATE_FILE);
        let model_step = saved_step(&model_path)?;
        let state_step = saved_step(&state_path)?;
        anyhow::ensure!(
            model_step == state_step,
            "{} is at step {model_step} but {} at step {state_step}: the checkpoint was torn by a crash while saving; delete the folder to start over",
            model_path.display(),
            state_path.display()
        );
        let weights = Weights::load(&[model_path.clone()], dev)?;
        let trainable = Trainable::new(cfg, weights, 0, dev)?;
        let mut this = Self::new(trainable, optim)?;
        anyhow::ensure!(
            this.num_params() == saved_params(&model_path)?,
            "{} does not hold exactly this config's tensors: it was trained with another model config",
            model_path.display()
        );
        let state = candle_core::safetensors::load(&state_path, dev).with_context(|| format!("reading {}", state_path.display()))?;
        // With EMA the model file holds the average (the Vars were loaded from it, so `new`
        // started the average there) and the state the raw weights, which training continues from.
        let ema_lacking = |k: &str| format!("{} lacks {k}: it was saved without optim.ema_decay; resume with the config it was trained with", state_path.display());
        for (i, name) in this.names.iter().enumerate() {
            let get = |k: String| state.get(&k).cloned().with_context(|| format!("{} lacks {k}", state_path.display()));
            this.opt.moments[i].m = get(format!("m.{name}"))?;
            this.opt.moments[i].v = get(format!("v.{name}"))?;
            if this.ema.is_some() {
                let key = format!("p.{name}");
                let raw = state.get(&key).with_context(|| ema_lacking(&key))?;
                this.vars[i].set(raw)?;
            }
        }
        this.opt.step = model_step;
        Ok(this)
    }
}

fn saved_step(path: &Path) -> anyhow::Result<u64> {
    let bytes = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
    let (_, meta) = safetensors::SafeTensors::read_metadata(&bytes).with_context(|| format!("{} is not a safetensors file", path.display()))?;
    let step = meta.metadata().as_ref().and_then(|m| m.get("step").cloned());
    step.and_then(|s| s.parse().ok()).with_context(|| format!("{} has no training step: not written by `geopredict-eval train`", path.display()))
}

fn saved_params(path: &Path) -> anyhow::Result<usize> {
    let bytes = std::fs::read(path)?;
    let st = safetensors::SafeTensors::deserialize(&bytes)?;
    Ok(st.tensors().iter().map(|(_, t)| t.shape().iter().product::<usize>()).sum())
}

/// f32 tensors to `path` via `path.tmp` and a rename, with `meta` in the header.
fn write_atomic(path: &Path, tensors: &[(String, Tensor)], meta: &HashMap<String, String>) -> anyhow::Result<()> {
    let mut bytes: Vec<(String, Vec<usize>, Vec<u8>)> = Vec::with_capacity(tensors.len());
    for (name, t) in tensors {
        let v: Vec<f32> = t.flatten_all()?.to_dtype(DType::F32)?.to_vec1()?;
        bytes.push((name.clone(), t.dims().to_vec(), v.iter().flat_map(|x| x.to_le_bytes()).collect()));
    }
    let views = bytes.iter().map(|(n, s, b)| Ok((n.as_str(), TensorView::new(Dtype::F32, s.clone(), b)?))).collect::<anyhow::Result<Vec<_>>>()?;
    let tmp: PathBuf = path.with_extension("safetensors.tmp");
    safetensors::serialize_to_file(views, Some(meta.clone()), &tmp).with_context(|| format!("writing {}", tmp.display()))?;
    std::fs::rename(&tmp, path).with_context(|| format!("moving {} into place", tmp.display()))?;
    Ok(())
}
