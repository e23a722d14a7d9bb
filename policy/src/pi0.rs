//! pi0: SigLIP + projector and text embeddings form the prefix, state + noisy actions + time
//! form the suffix, the joint Gemma runs over both, and `action_out_proj` reads the velocity.
//!
//! * [`Pi0::embed_prefix`] / [`Pi0::embed_suffix`] build tokens and masks as openpi does.
//! * [`Pi0::prepare`] runs the prefix once and keeps its per-layer K/V ([`PrefixState`]);
//!   [`Pi0::velocity`] runs only the expert on the 51 suffix tokens against that cache, and
//!   [`Pi0::denoise`] is the 10-step Euler sampler from t = 1 (noise) to t = 0 (actions).
//! * [`Pi0::compute_loss`] is the flow-matching training loss (prefix + suffix in one pass).

use crate::config::Config;
use crate::gemma::{JointGemma, KvCache, Rope};
use crate::layers::Lin;
use crate::masks::{attn_bias, positions};
use crate::siglip::VisionModel;
use candle_core::{Device, Module, Result, Tensor, D};
use candle_nn::VarBuilder;

/// Model inputs for a batch of B, already preprocessed.
#[derive(Debug, Clone)]
pub struct Pi0Inputs {
    /// Per camera (in `Config::image_keys` order): `[B, H, W, 3]` f32 in [-1, 1] (NHWC).
    pub images: Vec<Tensor>,
    /// Per camera: `[B]`, false for a missing camera.
    pub image_masks: Vec<Vec<bool>>,
    /// `[B, max_token_len]` u32 token ids, right-padded with 0.
    pub tokens: Tensor,
    /// `[B][max_token_len]`, true for real tokens.
    pub token_mask: Vec<Vec<bool>>,
    /// `[B, action_dim]` normalised, zero-padded state.
    pub state: Tensor,
}

/// Prefix tokens and masks.
#[derive(Debug, Clone)]
pub struct Prefix {
    /// Per camera `[B, patches, W_lm]` (SigLIP + projector).
    pub img_tokens: Vec<Tensor>,
    /// `[B, Lp, W_lm]`: image tokens then text embeddings * sqrt(W_lm).
    pub embs: Tensor,
    /// `[B][Lp]` pad mask.
    pub valid: Vec<Vec<bool>>,
    /// `[Lp]` autoregressive mask (all false).
    pub ar: Vec<bool>,
}

impl Prefix {
    /// Keeps only valid tokens, left-aligned; examples with fewer are padded with invalid copies
    /// of their first token. Only valid for an all-false (bidirectional) prefix ar mask.
    pub fn compact(&self) -> Result<Prefix> {
        assert!(self.ar.iter().all(|&a| !a), "compaction needs a bidirectional prefix");
        let keep: Vec<Vec<u32>> =
            self.valid.iter().map(|row| (0..row.len() as u32).filter(|&i| row[i as usize]).collect()).collect();
        let n = keep.iter().map(|k| k.len()).max().unwrap_or(0).max(1);
        let mut rows = Vec::with_capacity(keep.len());
        let mut valid = Vec::with_capacity(keep.len());
        for (b, k) in keep.iter().enumerate() {
            let mut idx = k.clone();
            idx.resize(n, k.first().copied().unwrap_or(0));
            let idx = Tensor::from_vec(idx, n, self.embs.device())?;
            rows.push(self.embs.get(b)?.index_select(&idx, 0)?);
            valid.push((0..n).map(|i| i < k.len()).collect());
        }
        Ok(Prefix { img_tokens: self.img_tokens.clone(), embs: Tensor::stack(&rows, 0)?, valid, ar: vec![false; n] })
    }
}

/// What the denoising steps reuse: the prefix K/V cache and the suffix masks/RoPE.
pub struct PrefixState {
    pub prefix_out: Tensor,
    pub cache: KvCache,
    state: Tensor,
    suffix_rope: Rope,
    suffix_bias: Option<Tensor>,
}

pub struct LossOutput {
    pub v_t: Tensor,
    /// `(v_t - u_t)^2`, `[B, H, action_dim]`.
    pub elementwise: Tensor,
    /// Mean over the action dim, `[B, H]` (what openpi's `compute_loss` returns).
    pub loss: Tensor,
}

pub struct Pi0 {
    pub cfg: Config,
    vision: VisionModel,
    projector: Lin,
    gemma: JointGemma,
    state_proj: Lin,
    action_in_proj: Lin,
    action_time_mlp_in: Lin,
    action_time_mlp_out: Lin,
    action_out_proj: Lin,
    device: Device,
}

/// `[sin(2πt/period), cos(2πt/period)]`, period = min·(max/min)^linspace(0,1,dim/2), in float32
/// with openpi's order of operations (`t * (1/period * 2 * π)`).
pub fn posemb_sincos(t: &[f32], dim: usize, min_period: f64, max_period: f64) -> Vec<f32> {
    let half = dim / 2;
    let step = 1.0f32 / (half.max(2) - 1) as f32;
    let inv: Vec<f32> = (0..half)
        .map(|i| {
            let frac = if i + 1 == half { 1.0f32 } else { i as f32 * step };
            let period = (min_period * (max_period / min_period).powf(frac as f64)) as f32;
            1.0f32 / period * 2.0 * std::f32::consts::PI
        })
        .collect();
    let mut out = Vec::with_capacity(t.len() * dim);
    for &ti in t {
        out.extend(inv.iter().map(|&w| ((ti * w) as f64).sin() as f32));
        out.extend(inv.iter().map(|&w| ((ti * w) as f64).cos() as f32));
    }
    out
}

impl Pi0 {
    pub fn new(cfg: &Config, vb: VarBuilder) -> Result<Self> {
        let pg = vb.pp("paligemma_with_expert").pp("paligemma").pp("model");
        let vision = VisionModel::new(&cfg.vision, pg.pp("vision_tower").pp("vision_model"))?;
        let (wl, we, ad) = (cfg.paligemma_lm.width, cfg.action_expert.width, cfg.action_dim);
        let projector = Lin::new(cfg.vision.width, wl, true, pg.pp("multi_modal_projector").pp("linear"))?;
        let gemma = JointGemma::new(
            &cfg.paligemma_lm,
            &cfg.action_expert,
            pg.pp("language_model"),
            vb.pp("paligemma_with_expert").pp("gemma_expert").pp("model"),
        )?;
        Ok(Self {
            cfg: cfg.clone(),
            vision,
            projector,
            gemma,
            state_proj: Lin::new(ad, we, true, vb.pp("state_proj"))?,
            action_in_proj: Lin::new(ad, we, true, vb.pp("action_in_proj"))?,
            action_time_mlp_in: Lin::new(2 * we, we, true, vb.pp("action_time_mlp_in"))?,
            action_time_mlp_out: Lin::new(we, we, true, vb.pp("action_time_mlp_out"))?,
            action_out_proj: Lin::new(we, ad, true, vb.pp("action_out_proj"))?,
            device: vb.device().clone(),
        })
    }

    pub fn device(&self) -> &Device {
        &self.device
    }

    /// SigLIP + projector on all cameras at once (cameras stacked on the batch axis).
    pub fn embed_images(&self, images: &[Tensor]) -> Result<Vec<Tensor>> {
        use rayon::prelude::*;
        let b = images[0].dim(0)?;
        let all = Tensor::cat(images, 0)?;
        // One tower pass per image, in parallel: candle runs its element-wise ops on one
        // thread, so two images side by side keep both cores busy between GEMMs.
        let per_image: Vec<Tensor> = (0..all.dim(0)?)
            .into_par_iter()
            .map(|i| self.projector.forward(&self.vision.forward(&all.narrow(0, i, 1)?)?))
            .collect::<Result<_>>()?;
        let tokens = Tensor::cat(&per_image, 0)?;
        (0..images.len()).map(|c| tokens.narrow(0, c * b, b)).collect()
    }

    pub fn embed_prefix(&self, inp: &Pi0Inputs) -> Result<Prefix> {
        self.embed_prefix_with(inp, false)
    }

    /// `skip_masked`: a camera masked in every example of the batch gets zero tokens instead of
    /// a SigLIP pass; its tokens are never attended, so nothing downstream changes.
    fn embed_prefix_with(&self, inp: &Pi0Inputs, skip_masked: bool) -> Result<Prefix> {
        let used: Vec<usize> = (0..inp.images.len())
            .filter(|&c| !skip_masked || inp.image_masks[c].iter().any(|&m| m))
            .collect();
        let imgs: Vec<Tensor> = used.iter().map(|&c| inp.images[c].clone()).collect();
        let mut done = if imgs.is_empty() { Vec::new() } else { self.embed_images(&imgs)? }.into_iter();
        let b = inp.token_mask.len();
        let zeros = Tensor::zeros((b, self.cfg.num_patches(), self.cfg.paligemma_lm.width), candle_core::DType::F32, &self.device)?;
        let img_tokens: Vec<Tensor> = (0..inp.images.len())
            .map(|c| if used.contains(&c) { done.next().unwrap() } else { zeros.clone() })
            .collect();
        let text = self.gemma.lm.embed(&inp.tokens)?;
        let mut parts = img_tokens.clone();
        parts.push(text);
        let embs = Tensor::cat(&parts, 1)?;
        let b = inp.token_mask.len();
        let n = self.cfg.num_patches();
        let valid: Vec<Vec<bool>> = (0..b)
            .map(|i| {
                let mut row: Vec<bool> = inp.image_masks.iter().flat_map(|m| std::iter::repeat_n(m[i], n)).collect();
                row.extend_from_slice(&inp.token_mask[i]);
                row
            })
            .collect();
        let ar = vec![false; embs.dim(1)?];
        Ok(Prefix { img_tokens, embs, valid, ar })
    }

    /// Inference-only fast path of [`Pi0::prepare`]: skips SigLIP on cameras missing from the
    /// whole batch and drops invalid prefix tokens (masked cameras, text padding) before the LM.
    /// Masked keys get exactly zero attention weight and positions are `cumsum(valid) - 1`, so
    /// the valid tokens' positions and all outputs are unchanged, at a fraction of the cost.
    pub fn prepare_compact(&self, inp: &Pi0Inputs) -> Result<PrefixState> {
        let prefix = self.embed_prefix_with(inp, true)?.compact()?;
        self.prepare_from_prefix(&prefix, &inp.state)
    }

    /// Suffix tokens `[B, 1 + H, W_ex]`: state token, then action tokens mixed with the time
    /// embedding. `t` holds one time per example.
    pub fn embed_suffix(&self, state: &Tensor, x_t: &Tensor, t: &[f32]) -> Result<Tensor> {
        let we = self.cfg.action_expert.width;
        let (b, h, _) = x_t.dims3()?;
        let state_tok = self.state_proj.forward(state)?.unsqueeze(1)?;
        let tp = &self.cfg.time_posemb;
        let temb = posemb_sincos(t, we, tp.min_period, tp.max_period);
        let temb = Tensor::from_vec(temb, (b, 1, we), &self.device)?.broadcast_as((b, h, we))?;
        let act = self.action_in_proj.forward(x_t)?;
        let mixed = Tensor::cat(&[&act, &temb], D::Minus1)?;
        let mixed = self.action_time_mlp_in.forward(&mixed)?.silu()?;
        let mixed = self.action_time_mlp_out.forward(&mixed)?;
        Tensor::cat(&[&state_tok, &mixed], 1)
    }

    /// Suffix ar mask: the state token and the first action token each open a new block.
    pub fn suffix_ar(&self) -> Vec<bool> {
        let mut ar = vec![false; self.cfg.suffix_len()];
        ar[0] = true;
        ar[1] = true;
        ar
    }

    fn full_masks(&self, prefix: &Prefix) -> (Vec<Vec<bool>>, Vec<bool>) {
        let ls = self.cfg.suffix_len();
        let valid = prefix.valid.iter().map(|row| row.iter().copied().chain(std::iter::repeat_n(true, ls)).collect()).collect();
        let ar = prefix.ar.iter().copied().chain(self.suffix_ar()).collect();
        (valid, ar)
    }

    fn rope(&self, positions: &[Vec<i64>]) -> Result<Rope> {
        let g = &self.cfg.paligemma_lm;
        Rope::new(positions, g.head_dim, g.rope_max_wavelength, &self.device)
    }

    /// Prefix-only pass through the LM: final-normed output and the per-layer K/V cache.
    pub fn prefix_forward(&self, prefix: &Prefix) -> Result<(Tensor, KvCache)> {
        let lp = prefix.embs.dim(1)?;
        let rope = self.rope(&positions(&prefix.valid))?;
        let bias = attn_bias(&prefix.valid, &prefix.ar, 0..lp, &self.device)?;
        let out = self.gemma.forward(Some(&prefix.embs), None, &rope, bias.as_ref(), None, true)?;
        Ok((out.prefix.expect("prefix output"), out.cache.expect("kv cache")))
    }

    /// Embeds and runs the prefix once, and builds the suffix RoPE/mask used by every step.
    pub fn prepare(&self, inp: &Pi0Inputs) -> Result<PrefixState> {
        let prefix = self.embed_prefix(inp)?;
        self.prepare_from_prefix(&prefix, &inp.state)
    }

    pub fn prepare_from_prefix(&self, prefix: &Prefix, state: &Tensor) -> Result<PrefixState> {
        let (prefix_out, cache) = self.prefix_forward(prefix)?;
        let lp = prefix.embs.dim(1)?;
        let (valid, ar) = self.full_masks(prefix);
        let pos: Vec<Vec<i64>> = positions(&valid).into_iter().map(|p| p[lp..].to_vec()).collect();
        Ok(PrefixState {
            prefix_out,
            cache,
            state: state.clone(),
            suffix_rope: self.rope(&pos)?,
            suffix_bias: attn_bias(&valid, &ar, lp..lp + self.cfg.suffix_len(), &self.device)?,
        })
    }

    /// One expert pass at time `t` against the cached prefix: velocity `[B, H, action_dim]`.
    pub fn velocity(&self, st: &PrefixState, x_t: &Tensor, t: f32) -> Result<Tensor> {
        let b = x_t.dim(0)?;
        let suffix = self.embed_suffix(&st.state, x_t, &vec![t; b])?;
        let out = self.gemma.forward(None, Some(&suffix), &st.suffix_rope, st.suffix_bias.as_ref(), Some(&st.cache), false)?;
        self.action_head(&out.suffix.expect("suffix output"))
    }

    fn action_head(&self, suffix_out: &Tensor) -> Result<Tensor> {
        let h = self.cfg.action_horizon;
        let acts = suffix_out.narrow(1, suffix_out.dim(1)? - h, h)?;
        self.action_out_proj.forward(&acts)
    }

    /// Euler integration from t = 1 (x = noise) to t = 0 with dt = -1/steps, time accumulated in
    /// float32 (`t += dt`) like openpi.
    pub fn denoise(&self, st: &PrefixState, noise: &Tensor) -> Result<Tensor> {
        let dt = -1.0f32 / self.cfg.num_denoising_steps as f32;
        let (mut x, mut t) = (noise.clone(), 1.0f32);
        while t >= -dt / 2.0 {
            let v = self.velocity(st, &x, t)?;
            x = (x + (v * dt as f64)?)?;
            t += dt;
        }
        Ok(x)
    }

    /// openpi `sample_actions(noise=noise)`: `[B, H, action_dim]` (normalised, padded).
    pub fn sample_actions(&self, inp: &Pi0Inputs, noise: &Tensor) -> Result<Tensor> {
        let st = self.prepare(inp)?;
        self.denoise(&st, noise)
    }

    /// openpi `compute_loss` with given noise and time `[B]`: one joint pass over prefix and
    /// suffix at `x_t = t·noise + (1-t)·actions`, target `u = noise - actions`.
    pub fn compute_loss(&self, inp: &Pi0Inputs, noise: &Tensor, actions: &Tensor, time: &[f32]) -> Result<LossOutput> {
        let b = noise.dim(0)?;
        let t = Tensor::from_slice(time, (b, 1, 1), &self.device)?;
        let x_t = (noise.broadcast_mul(&t)? + actions.broadcast_mul(&(1.0 - &t)?)?)?;
        let u_t = (noise - actions)?;
        let prefix = self.embed_prefix(inp)?;
        let suffix = self.embed_suffix(&inp.state, &x_t, time)?;
        let (valid, ar) = self.full_masks(&prefix);
        let rope = self.rope(&positions(&valid))?;
        let bias = attn_bias(&valid, &ar, 0..valid[0].len(), &self.device)?;
        let out = self.gemma.forward(Some(&prefix.embs), Some(&suffix), &rope, bias.as_ref(), None, false)?;
        let v_t = self.action_head(&out.suffix.expect("suffix output"))?;
        let elementwise = (&v_t - &u_t)?.sqr()?;
        let loss = elementwise.mean(D::Minus1)?;
        Ok(LossOutput { v_t, elementwise, loss })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn time_embedding_is_sin_then_cos_with_log_spaced_periods() {
        let e = posemb_sincos(&[0.0, 1.0], 8, 4e-3, 4.0);
        assert_eq!(&e[..4], &[0.0; 4]);
        assert_eq!(&e[4..8], &[1.0; 4]);
        // t = 1, slowest frequency: period 4 → sin(2π/4) = 1.
        assert!((e[8 + 3] - 1.0).abs() < 1e-6);
        assert!(e[8 + 7].abs() < 1e-6);
    }
}
