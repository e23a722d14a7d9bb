//! Checks the model against a golden directory of the `pi0_tiny` format: `config.json`,
//! `pi0_tiny.safetensors` (weights) and `pi0_tiny_io.safetensors` (inputs and the outputs of the
//! original JAX pi0). Dims come from the directory's `config.json`, so a golden set of any size
//! with the same tensor names is checked the same way.
//!
//! The model also runs in f64 from the same weights and inputs: `|f32 - f64|` is our port's own
//! rounding, and the f64 model's error against the reference (`--dtype f64`) is mostly the
//! reference's (JAX in float32), so a large error can be placed on one side.
//!
//! [`self_check`] runs the same computations on cases of our own (any dims, random weights and
//! inputs) against the model in f64: our rounding at dims no reference set covers.

use crate::io::checkpoint::Weights;
use crate::config::Config;
use crate::model::pi0::{Pi0, Pi0Inputs};
use anyhow::{anyhow, Context};
use candle_core::{DType, Device, Tensor};
use safetensors::{Dtype, SafeTensors};
use std::fmt;
use std::path::Path;

/// Absolute tolerance of every output (see the golden README: float32 port vs JAX).
pub const TOLERANCE: f32 = 1e-4;

#[derive(Debug, Clone)]
pub struct GoldenLine {
    pub name: String,
    pub max_abs_err: f32,
    /// Largest |reference value| over the compared elements: `max_abs_err / ref_max_abs` is
    /// the error relative to the output's scale (an absolute 1e-4 means little on values of 40).
    pub ref_max_abs: f32,
    /// Max |our f32 - our f64| over the same elements: our own rounding (None: not computed).
    pub f32_vs_f64: Option<f32>,
}

impl GoldenLine {
    pub fn rel_err(&self) -> f32 {
        if self.ref_max_abs > 0.0 {
            self.max_abs_err / self.ref_max_abs
        } else {
            self.max_abs_err
        }
    }
}

#[derive(Debug, Clone)]
pub struct GoldenReport {
    pub lines: Vec<GoldenLine>,
}

impl GoldenReport {
    pub fn all_within(&self) -> bool {
        self.lines.iter().all(|l| l.max_abs_err <= TOLERANCE)
    }

    pub fn get(&self, name: &str) -> Option<f32> {
        self.lines.iter().find(|l| l.name == name).map(|l| l.max_abs_err)
    }
}

impl fmt::Display for GoldenReport {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let width = self.lines.iter().map(|l| l.name.len()).max().unwrap_or(0);
        for l in &self.lines {
            let flag = if l.max_abs_err <= TOLERANCE { "" } else { "  OVER" };
            let own = l.f32_vs_f64.map_or(String::new(), |e| format!("  f32-vs-f64={e:.3e}"));
            writeln!(f, "{:width$}  max_abs_err={:.3e}  rel={:.3e} (of max |ref| {:.3e}){own}{flag}", l.name, l.max_abs_err, l.rel_err(), l.ref_max_abs)?;
        }
        let ok = self.lines.iter().filter(|l| l.max_abs_err <= TOLERANCE).count();
        write!(f, "golden: {ok} of {} outputs within {TOLERANCE:e}", self.lines.len())
    }
}

/// Typed access to `pi0_tiny_io.safetensors` (bool and i32 tensors included, which candle's
/// loader does not read).
struct Io<'a> {
    st: SafeTensors<'a>,
    dev: &'a Device,
    /// The model's dtype, for [`Io::input`].
    dtype: DType,
}

impl Io<'_> {
    fn view(&self, name: &str) -> anyhow::Result<safetensors::tensor::TensorView<'_>> {
        self.st.tensor(name).map_err(|e| anyhow!("golden io tensor `{name}`: {e}"))
    }

    fn f32(&self, name: &str) -> anyhow::Result<Tensor> {
        let v = self.view(name)?;
        anyhow::ensure!(v.dtype() == Dtype::F32, "golden `{name}` is {:?}, expected F32", v.dtype());
        let data: Vec<f32> = v.data().chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect();
        Ok(Tensor::from_vec(data, v.shape(), self.dev)?)
    }

    /// A float input, in the model's dtype.
    fn input(&self, name: &str) -> anyhow::Result<Tensor> {
        Ok(self.f32(name)?.to_dtype(self.dtype)?)
    }

    fn bools(&self, name: &str) -> anyhow::Result<Vec<bool>> {
        let v = self.view(name)?;
        anyhow::ensure!(v.dtype() == Dtype::BOOL, "golden `{name}` is {:?}, expected BOOL", v.dtype());
        Ok(v.data().iter().map(|&b| b != 0).collect())
    }

    fn rows(&self, name: &str) -> anyhow::Result<Vec<Vec<bool>>> {
        let cols = *self.view(name)?.shape().last().unwrap_or(&1);
        Ok(self.bools(name)?.chunks(cols).map(|c| c.to_vec()).collect())
    }

    fn tokens(&self, name: &str) -> anyhow::Result<Tensor> {
        let v = self.view(name)?;
        anyhow::ensure!(v.dtype() == Dtype::I32, "golden `{name}` is {:?}, expected I32", v.dtype());
        let data: Vec<u32> = v.data().chunks_exact(4).map(|c| i32::from_le_bytes([c[0], c[1], c[2], c[3]]) as u32).collect();
        Ok(Tensor::from_vec(data, v.shape(), self.dev)?)
    }
}

/// One compared output: ours, the reference, and the `[B, L]` rows compared (`None`: all).
struct Output {
    name: String,
    ours: Tensor,
    reference: Tensor,
    valid: Option<Vec<Vec<bool>>>,
}

/// Max abs difference of `a` and `b` (in f64) and `b`'s max |value|, over `valid`'s rows.
fn max_abs(a: &Tensor, b: &Tensor, valid: Option<&[Vec<bool>]>) -> anyhow::Result<(f32, f32)> {
    anyhow::ensure!(a.dims() == b.dims(), "shape {:?} vs golden {:?}", a.dims(), b.dims());
    let (a, b) = (a.to_dtype(DType::F64)?, b.to_dtype(DType::F64)?);
    let Some(valid) = valid else {
        let err = (&a - &b)?.abs()?.flatten_all()?.max(0)?.to_scalar::<f64>()?;
        return Ok((err as f32, b.abs()?.flatten_all()?.max(0)?.to_scalar::<f64>()? as f32));
    };
    let (bs, l) = (a.dim(0)?, a.dim(1)?);
    let rows = |t: &Tensor| -> anyhow::Result<Vec<Vec<f64>>> { Ok(t.abs()?.reshape((bs, l, ()))?.max(2)?.to_vec2::<f64>()?) };
    let (per_row, ref_rows) = (rows(&(&a - &b)?)?, rows(&b)?);
    let (mut m, mut r) = (0f64, 0f64);
    for ((row, refs), v) in per_row.iter().zip(&ref_rows).zip(valid) {
        for ((e, x), &ok) in row.iter().zip(refs).zip(v) {
            if ok {
                m = m.max(*e);
                r = r.max(*x);
            }
        }
    }
    Ok((m as f32, r as f32))
}

/// The f32 model against the reference, each line with our own rounding (f32 vs f64) beside it.
pub fn run(dir: &Path) -> anyhow::Result<GoldenReport> {
    let (ours, exact) = (outputs(dir, DType::F32)?, outputs(dir, DType::F64)?);
    let mut lines = Vec::new();
    for (o, x) in ours.iter().zip(&exact) {
        let (err, scale) = max_abs(&o.ours, &o.reference, o.valid.as_deref())?;
        let (own, _) = max_abs(&o.ours, &x.ours, o.valid.as_deref())?;
        lines.push(GoldenLine { name: o.name.clone(), max_abs_err: err, ref_max_abs: scale, f32_vs_f64: Some(own) });
    }
    Ok(GoldenReport { lines })
}

/// The model in `dtype` (f32 or f64) against the reference.
pub fn run_as(dir: &Path, dtype: DType) -> anyhow::Result<GoldenReport> {
    let mut lines = Vec::new();
    for o in outputs(dir, dtype)? {
        let (err, scale) = max_abs(&o.ours, &o.reference, o.valid.as_deref())?;
        lines.push(GoldenLine { name: o.name, max_abs_err: err, ref_max_abs: scale, f32_vs_f64: None });
    }
    Ok(GoldenReport { lines })
}

/// Every reference computation with the model in `dtype`, in report order.
fn outputs(dir: &Path, dtype: DType) -> anyhow::Result<Vec<Output>> {
    let dev = Device::Cpu;
    let cfg = Config::from_file(&dir.join("config.json"))?;
    let weights = Weights::load(&[dir.join("pi0_tiny.safetensors")], &dev)?;
    let model = Pi0::new(&cfg, weights.into_var_builder_as(&dev, dtype)).context("building pi0 from the golden weights")?;
    let bytes = std::fs::read(dir.join("pi0_tiny_io.safetensors")).context("reading pi0_tiny_io.safetensors")?;
    let io = Io { st: SafeTensors::deserialize(&bytes)?, dev: &dev, dtype };

    let case = Case {
        inputs: Pi0Inputs {
            images: cfg.image_keys.iter().map(|k| io.input(&format!("image.{k}"))).collect::<anyhow::Result<_>>()?,
            image_masks: cfg.image_keys.iter().map(|k| io.bools(&format!("image_mask.{k}"))).collect::<anyhow::Result<_>>()?,
            tokens: io.tokens("tokenized_prompt")?,
            token_mask: io.rows("tokenized_prompt_mask")?,
            state: io.input("state")?,
            keypoint_history: None,
        },
        noise: io.input("noise")?,
        actions: io.input("actions")?,
        time: io.f32("time")?.to_vec1()?,
    };
    let computed = computations(&model, &case)?;
    anyhow::ensure!(io.rows("prefix_pad_mask")? == computed.prefix_valid, "prefix pad mask differs from golden `prefix_pad_mask`");
    anyhow::ensure!(io.bools("prefix_ar_mask")? == computed.prefix_ar, "prefix ar mask differs from golden");
    anyhow::ensure!(io.bools("suffix_ar_mask")? == model.suffix_ar(), "suffix ar mask differs from golden");
    let mut out = Vec::new();
    for (name, ours, valid) in computed.outputs {
        // The compact-prefix fast path must sample the golden set's actions.
        // A per-layer line compares one layer of the reference's cache.
        let (base, layer) = match name.split_once(".layer") {
            Some((base, l)) => (base, Some(l.parse::<usize>()?)),
            None => (name.as_str(), None),
        };
        let reference = io.f32(if base == "sampled_actions.compact_prefix" { "sampled_actions" } else { base })?;
        let reference = if base.starts_with("kv_cache_") { reference.permute((1, 2, 0, 3, 4))? } else { reference };
        let reference = match layer {
            Some(l) => reference.narrow(2, l, 1)?,
            None => reference,
        };
        out.push(Output { name, ours, reference, valid });
    }
    Ok(out)
}

/// The inputs of one golden-style case, in the model's dtype.
pub struct Case {
    pub inputs: Pi0Inputs,
    /// `[B, horizon, action_dim]`: the sampler's starting noise and the loss's noise.
    pub noise: Tensor,
    /// `[B, horizon, action_dim]`: the loss's target actions.
    pub actions: Tensor,
    /// `[B]`: the loss's flow times.
    pub time: Vec<f32>,
}

/// What a golden set compares, in report order: (name, tensor, rows compared), and the masks.
struct Computed {
    outputs: Vec<(String, Tensor, Option<Vec<Vec<bool>>>)>,
    prefix_valid: Vec<Vec<bool>>,
    prefix_ar: Vec<bool>,
}

/// Runs every stage a golden set checks: image tokens, prefix, prefix pass and KV cache,
/// suffix, velocity, the sampler (joint and compact prefix) and the loss.
fn computations(model: &Pi0, case: &Case) -> anyhow::Result<Computed> {
    let (inputs, noise) = (&case.inputs, &case.noise);
    let b = noise.dim(0)?;
    let mut out = Vec::new();
    let prefix = model.embed_prefix(inputs)?;
    for (k, tok) in model.cfg.image_keys.iter().zip(&prefix.img_tokens) {
        out.push((format!("img_tokens.{k}"), tok.clone(), None));
    }
    out.push(("prefix_embs".into(), prefix.embs.clone(), None));
    let valid = Some(prefix.valid.clone());
    let st = model.prepare_from_prefix(&prefix, &inputs.state)?;
    out.push(("prefix_out".into(), st.prefix_out.clone(), valid.clone()));
    // Our cache holds the state token's K/V after the prefix's; openpi's holds the prefix only.
    // Pad tokens' K/V are not compared: a pad query attends nothing, so its row averages over
    // every key of its pass (which here includes the state token), and no valid token reads it.
    let lp = prefix.embs.dim(1)?;
    let by_token = |kv: &[Tensor]| -> anyhow::Result<Tensor> {
        // [layers, B, L, kv, d] -> [B, L, layers, kv, d]
        Ok(Tensor::stack(&kv.iter().map(|t| t.narrow(1, 0, lp)).collect::<candle_core::Result<Vec<_>>>()?, 0)?.permute((1, 2, 0, 3, 4))?)
    };
    let (k, v) = (by_token(&st.cache.k)?, by_token(&st.cache.v)?);
    out.push(("kv_cache_k".into(), k.clone(), valid.clone()));
    out.push(("kv_cache_v".into(), v.clone(), valid.clone()));
    // Per layer: layer l's keys and values are projections of the hidden state entering it, so
    // these lines show where in the prefix pass the error grows (layer 0: the embeddings').
    for l in 0..st.cache.k.len() {
        out.push((format!("kv_cache_k.layer{l}"), k.narrow(2, l, 1)?, valid.clone()));
        out.push((format!("kv_cache_v.layer{l}"), v.narrow(2, l, 1)?, valid.clone()));
    }
    out.push(("suffix_embs_t1".into(), model.embed_suffix(&inputs.state, noise, &vec![1.0; b])?, None));
    out.push(("v_t_at_t1".into(), model.velocity(&st, noise, 1.0)?, None));
    out.push(("sampled_actions".into(), model.denoise(&st, noise)?, None));
    // The inference fast path (masked cameras skipped, invalid prefix tokens dropped).
    let fast = model.prepare_compact(inputs)?;
    out.push(("sampled_actions.compact_prefix".into(), model.denoise(&fast, noise)?, None));
    let loss = model.compute_loss(inputs, noise, &case.actions, &case.time)?;
    out.push(("loss_v_t".into(), loss.v_t, None));
    out.push(("loss_elementwise".into(), loss.elementwise, None));
    out.push(("loss".into(), loss.loss, None));
    Ok(Computed { outputs: out, prefix_valid: prefix.valid, prefix_ar: prefix.ar })
}

/// A golden-style case of our own, for dims no JAX reference set covers: pi0 with `cfg`'s
/// dims and weights drawn as the trainer draws them from `seed`, on seeded inputs of batch 2
/// whose second sample has its last camera masked and a shorter prompt. The reference is the
/// same model in f64, so each line's error is our float32 rounding at these dims (the golden
/// set's f32-vs-f64 column).
pub fn self_check(cfg: &Config, seed: u64) -> anyhow::Result<GoldenReport> {
    use rand::{Rng, SeedableRng};
    use rand_distr::{Distribution, Normal};
    anyhow::ensure!(cfg.geopredict.is_none(), "the self-check covers pi0's computations: give a config without a geopredict section");
    let dev = Device::Cpu;
    let trainable = crate::train::Trainable::new(cfg, Weights::default(), seed, &dev)?;
    let tensors: std::collections::HashMap<String, Tensor> = trainable.named_vars().into_iter().map(|(n, v)| (n, v.as_tensor().clone())).collect();
    let mut rng = rand::rngs::StdRng::seed_from_u64(seed ^ 0x5eed);
    let b = 2;
    let normal = Normal::new(0.0f32, 1.0).expect("unit normal");
    let mut randn = |shape: &[usize]| -> anyhow::Result<Tensor> {
        let n = shape.iter().product();
        Ok(Tensor::from_vec((0..n).map(|_| normal.sample(&mut rng)).collect::<Vec<f32>>(), shape, &dev)?)
    };
    let s = cfg.vision.image_size;
    let images = cfg.image_keys.iter().map(|_| Ok(randn(&[b, s, s, 3])?.tanh()?)).collect::<anyhow::Result<Vec<_>>>()?;
    let cams = cfg.image_keys.len();
    let image_masks: Vec<Vec<bool>> = (0..cams).map(|c| vec![true, c + 1 < cams || cams == 1]).collect();
    let lens = [cfg.max_token_len, (cfg.max_token_len / 3).max(1)];
    let (noise, actions) = (randn(&[b, cfg.action_horizon, cfg.action_dim])?, randn(&[b, cfg.action_horizon, cfg.action_dim])?);
    let state = randn(&[b, cfg.action_dim])?;
    let mut rng = rand::rngs::StdRng::seed_from_u64(seed ^ 0x70c5);
    let vocab = cfg.paligemma_lm.vocab_size as u32;
    let mut ids = vec![0u32; b * cfg.max_token_len];
    for (i, &len) in lens.iter().enumerate() {
        for id in &mut ids[i * cfg.max_token_len..i * cfg.max_token_len + len] {
            *id = rng.random_range(1..vocab);
        }
    }
    let token_mask: Vec<Vec<bool>> = (0..b).map(|i| (0..cfg.max_token_len).map(|j| j < lens[i]).collect()).collect();
    let tokens = Tensor::from_vec(ids, (b, cfg.max_token_len), &dev)?;
    let time = vec![0.3f32, 0.9];
    let case_as = |dtype: DType| -> anyhow::Result<(Pi0, Case)> {
        let model = Pi0::new(cfg, Weights::from_raw(tensors.clone())?.into_var_builder_as(&dev, dtype))?;
        let case = Case {
            inputs: Pi0Inputs {
                images: images.iter().map(|t| t.to_dtype(dtype)).collect::<candle_core::Result<_>>()?,
                image_masks: image_masks.clone(),
                tokens: tokens.clone(),
                token_mask: token_mask.clone(),
                state: state.to_dtype(dtype)?,
                keypoint_history: None,
            },
            noise: noise.to_dtype(dtype)?,
            actions: actions.to_dtype(dtype)?,
            time: time.clone(),
        };
        Ok((model, case))
    };
    let ((m32, c32), (m64, c64)) = (case_as(DType::F32)?, case_as(DType::F64)?);
    let (ours, exact) = (computations(&m32, &c32)?, computations(&m64, &c64)?);
    let mut lines = Vec::new();
    for ((name, o, valid), (_, x, _)) in ours.outputs.iter().zip(&exact.outputs) {
        let (err, scale) = max_abs(o, x, valid.as_deref())?;
        lines.push(GoldenLine { name: name.clone(), max_abs_err: err, ref_max_abs: scale, f32_vs_f64: None });
    }
    Ok(GoldenReport { lines })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn report_counts_outputs_within_tolerance() {
        let r = GoldenReport {
            lines: vec![
                GoldenLine { name: "a".into(), max_abs_err: 1e-6, ref_max_abs: 0.5, f32_vs_f64: Some(3e-7) },
                GoldenLine { name: "bb".into(), max_abs_err: 2e-3, ref_max_abs: 0.0, f32_vs_f64: None },
            ],
        };
        assert!(!r.all_within());
        let text = r.to_string();
        assert!(text.lines().next().unwrap().starts_with("a   max_abs_err=1.000e-6  rel=2.000e-6 (of max |ref| 5.000e-1)  f32-vs-f64=3.000e-7"), "{text}");
        assert!(text.lines().nth(1).unwrap().ends_with("(of max |ref| 0.000e0)  OVER"), "{text}");
        assert!(text.ends_with("golden: 1 of 2 outputs within 1e-4"), "{text}");
    }
}
