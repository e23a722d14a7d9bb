//! pi0: SigLIP + projector and text embeddings form the prefix, state + noisy actions + time
//! form the suffix, the joint Gemma runs over both, and `action_out_proj` reads the velocity.
//!
//! * [`Pi0::embed_prefix`] / [`Pi0::embed_suffix`] build tokens and masks as openpi does.
//! * [`Pi0::prepare`] runs the prefix and the state token once and keeps their per-layer K/V
//!   ([`PrefixState`]); [`Pi0::velocity`] runs only the expert on the H action tokens against
//!   that cache, and [`Pi0::denoise`] is the 10-step Euler sampler from t = 1 (noise) to t = 0.
//!   The state token sees only the prefix and itself, so caching it changes no result.
//! * [`Pi0::compute_loss`] is the flow-matching training loss (prefix + suffix in one pass).
//! * With `Config::geopredict` set the model is GeoPredict: [`GeoHeads`] add history tokens
//!   and future track + spatial queries as blocks 2 and 3 of the prefix, and
//!   [`Pi0::geo_loss`] adds L_track and L_depth. Without it the model is exactly pi0.

use crate::config::{Config, PeriodArithmetic, TimePosembConfig};
use crate::model::gemma::{JointGemma, KvCache, Rope};
use crate::geopredict::{total_loss, GeoHeads, GeoLayout, GeoLoss, GeoTargets};
use crate::nn::layers::Lin;
use crate::nn::masks::{attn_bias, attn_mask, positions};
use crate::model::siglip::VisionModel;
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
    /// GeoPredict only: `[B, K, history_len, 3]` past keypoint positions (world metres,
    /// oldest first).
    pub keypoint_history: Option<Tensor>,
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
    /// `[Lp]` autoregressive mask: true opens a new block (pi0: all false).
    pub ar: Vec<bool>,
    /// GeoPredict's tokens, when appended.
    pub geo: Option<GeoLayout>,
}

impl Prefix {
    /// Keeps only valid tokens, left-aligned; examples with fewer are padded with invalid copies
    /// of their first token. Only valid for an all-false (bidirectional) prefix ar mask.
    pub fn compact(&self) -> Result<Prefix> {
        assert!(self.ar.iter().all(|&a| !a) && self.geo.is_none(), "compaction needs a bidirectional prefix");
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
        Ok(Prefix { img_tokens: self.img_tokens.clone(), embs: Tensor::stack(&rows, 0)?, valid, ar: vec![false; n], geo: None })
    }

    /// Appends a block of always-valid tokens `[B, n, W]` (its first token opens the block).
    fn push_block(&mut self, tokens: &Tensor) -> Result<()> {
        let n = tokens.dim(1)?;
        self.embs = Tensor::cat(&[&self.embs, tokens], 1)?;
        for row in &mut self.valid {
            row.extend(std::iter::repeat_n(true, n));
        }
        self.ar.push(true);
        self.ar.extend(std::iter::repeat_n(false, n - 1));
        Ok(())
    }
}

/// What the denoising steps reuse: the K/V cache of the prefix and the state token, and the
/// action tokens' masks/RoPE.
pub struct PrefixState {
    /// Final-normed prefix-stream output `[B, Lp, W_lm]`.
    pub prefix_out: Tensor,
    pub cache: KvCache,
    action_rope: Rope,
    action_bias: Option<Tensor>,
    pub geo: Option<GeoLayout>,
}

pub struct LossOutput {
    pub v_t: Tensor,
    /// `(v_t - u_t)^2`, `[B, H, action_dim]`.
    pub elementwise: Tensor,
    /// Mean over the action dim, `[B, H]` (what openpi's `compute_loss` returns).
    pub loss: Tensor,
    /// Final-normed prefix-stream output (GeoPredict's heads read it).
    pub prefix_out: Tensor,
    pub geo: Option<GeoLayout>,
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
    pub geo: Option<GeoHeads>,
    device: Device,
}

/// `[sin(2πt/period), cos(2πt/period)]`, period = min·(max/min)^linspace(0,1,dim/2), rounded
/// as `tp.periods` says (JAX's float32 by default), then openpi's `t * (1/period * 2 * π)`.
pub fn posemb_sincos(t: &[f32], dim: usize, tp: &TimePosembConfig) -> Vec<f32> {
    let half = dim / 2;
    let div = (half.max(2) - 1) as f32;
    let step = 1.0f32 / div;
    let (min_p, ratio) = (tp.min_period as f32, (tp.max_period / tp.min_period) as f32);
    let inv: Vec<f32> = (0..half)
        .map(|i| {
            // XLA's linspace, whose last element is `stop` itself.
            let frac = if i + 1 == half { 1.0 } else { i as f32 * step };
            let period = match tp.periods {
                PeriodArithmetic::Jax => min_p * ratio.powf(frac),
                PeriodArithmetic::F32Div => min_p * ratio.powf(i as f32 / div),
                PeriodArithmetic::F64 => (tp.min_period * (tp.max_period / tp.min_period).powf(frac as f64)) as f32,
            };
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
            geo: match &cfg.geopredict {
                Some(g) => Some(GeoHeads::new(g, wl, cfg.paligemma_lm.num_heads, cfg.action_horizon, vb.pp("geopredict"))?),
                None => None,
            },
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

    /// All prefix-stream tokens: images + text, then GeoPredict's blocks 2 and 3 if enabled.
    pub fn embed_prefix(&self, inp: &Pi0Inputs) -> Result<Prefix> {
        self.with_geo_blocks(self.embed_prefix_with(inp, false)?, inp)
    }

    fn with_geo_blocks(&self, mut prefix: Prefix, inp: &Pi0Inputs) -> Result<Prefix> {
        let Some(geo) = &self.geo else { return Ok(prefix) };
        let history = inp
            .keypoint_history
            .as_ref()
            .ok_or_else(|| candle_core::Error::Msg("GeoPredict needs keypoint_history in its inputs".into()))?;
        let (hist, queries) = geo.blocks(history)?;
        let start = prefix.embs.dim(1)?;
        for block in [hist, queries].into_iter().flatten() {
            prefix.push_block(&block)?;
        }
        prefix.geo = Some(GeoLayout::of(&geo.cfg, start));
        Ok(prefix)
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
        let text = self.gemma.lm.embed(&inp.tokens)?;
        let zeros = Tensor::zeros((b, self.cfg.num_patches(), self.cfg.paligemma_lm.width), text.dtype(), &self.device)?;
        let img_tokens: Vec<Tensor> = (0..inp.images.len())
            .map(|c| if used.contains(&c) { done.next().unwrap() } else { zeros.clone() })
            .collect();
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
        Ok(Prefix { img_tokens, embs, valid, ar, geo: None })
    }

    /// Inference-only fast path of [`Pi0::prepare`]: skips SigLIP on cameras missing from the
    /// whole batch and drops invalid prefix tokens (masked cameras, text padding) before the LM.
    /// Masked keys get exactly zero attention weight and positions are `cumsum(valid) - 1`, so
    /// the valid tokens' positions and all outputs are unchanged, at a fraction of the cost.
    pub fn prepare_compact(&self, inp: &Pi0Inputs) -> Result<PrefixState> {
        let prefix = self.with_geo_blocks(self.embed_prefix_with(inp, true)?.compact()?, inp)?;
        self.prepare_from_prefix(&prefix, &inp.state)
    }

    /// Suffix tokens `[B, 1 + H, W_ex]`: state token, then action tokens mixed with the time
    /// embedding. `t` holds one time per example.
    pub fn embed_suffix(&self, state: &Tensor, x_t: &Tensor, t: &[f32]) -> Result<Tensor> {
        Tensor::cat(&[&self.state_token(state)?, &self.embed_actions(x_t, t)?], 1)
    }

    /// `[B, 1, W_ex]`.
    fn state_token(&self, state: &Tensor) -> Result<Tensor> {
        self.state_proj.forward(state)?.unsqueeze(1)
    }

    /// Action tokens `[B, H, W_ex]`: noisy actions mixed with the time embedding.
    fn embed_actions(&self, x_t: &Tensor, t: &[f32]) -> Result<Tensor> {
        let we = self.cfg.action_expert.width;
        let (b, h, _) = x_t.dims3()?;
        let tp = &self.cfg.time_posemb;
        let temb = posemb_sincos(t, we, tp);
        let temb = Tensor::from_vec(temb, (b, 1, we), &self.device)?.to_dtype(x_t.dtype())?.broadcast_as((b, h, we))?;
        let act = self.action_in_proj.forward(x_t)?;
        let mixed = Tensor::cat(&[&act, &temb], D::Minus1)?;
        let mixed = self.action_time_mlp_in.forward(&mixed)?.silu()?;
        self.action_time_mlp_out.forward(&mixed)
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

    /// The attention mask over the whole sequence (prefix stream, state, actions), `[B][L][L]`:
    /// the rule every pass (cached or joint) slices its bias from.
    pub fn sequence_mask(&self, prefix: &Prefix) -> Vec<Vec<Vec<bool>>> {
        let (valid, ar) = self.full_masks(prefix);
        attn_mask(&valid, &ar, 0..valid[0].len())
    }

    fn rope(&self, positions: &[Vec<i64>]) -> Result<Rope> {
        let g = &self.cfg.paligemma_lm;
        Rope::new(positions, g.head_dim, g.rope_max_wavelength, &self.device)
    }

    /// Embeds and runs the prefix once, and builds the suffix RoPE/mask used by every step.
    pub fn prepare(&self, inp: &Pi0Inputs) -> Result<PrefixState> {
        let prefix = self.embed_prefix(inp)?;
        self.prepare_from_prefix(&prefix, &inp.state)
    }

    /// One pass over the prefix stream and the state token (blocks 1-4), keeping their K/V for
    /// the denoising steps, which then run the H action tokens alone.
    pub fn prepare_from_prefix(&self, prefix: &Prefix, state: &Tensor) -> Result<PrefixState> {
        let lp = prefix.embs.dim(1)?;
        let (valid, ar) = self.full_masks(prefix);
        let pos = positions(&valid);
        let head: Vec<Vec<i64>> = pos.iter().map(|p| p[..=lp].to_vec()).collect();
        let tail: Vec<Vec<i64>> = pos.iter().map(|p| p[lp + 1..].to_vec()).collect();
        let bias = attn_bias(&valid, &ar, 0..lp + 1, &self.device)?;
        let state_tok = self.state_token(state)?;
        let out = self.gemma.forward(Some(&prefix.embs), Some(&state_tok), &self.rope(&head)?, bias.as_ref(), None, true)?;
        Ok(PrefixState {
            prefix_out: out.prefix.expect("prefix output"),
            cache: out.cache.expect("kv cache"),
            action_rope: self.rope(&tail)?,
            action_bias: attn_bias(&valid, &ar, lp + 1..lp + self.cfg.suffix_len(), &self.device)?,
            geo: prefix.geo,
        })
    }

    /// One expert pass at time `t` against the cache: velocity `[B, H, action_dim]`.
    pub fn velocity(&self, st: &PrefixState, x_t: &Tensor, t: f32) -> Result<Tensor> {
        let b = x_t.dim(0)?;
        let actions = self.embed_actions(x_t, &vec![t; b])?;
        let out = self.gemma.forward(None, Some(&actions), &st.action_rope, st.action_bias.as_ref(), Some(&st.cache), false)?;
        self.action_head(&out.suffix.expect("suffix output"))
    }

    /// GeoPredict's predicted keypoint tracks `[B, K, H+1, 3]` from a prepared chunk (cheap:
    /// one small MLP); `None` for plain pi0.
    pub fn predicted_tracks(&self, st: &PrefixState) -> Result<Option<Tensor>> {
        match (&self.geo, &st.geo) {
            (Some(geo), Some(layout)) => geo.tracks(&st.prefix_out, layout),
            _ => Ok(None),
        }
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
        let t = Tensor::from_slice(time, (b, 1, 1), &self.device)?.to_dtype(noise.dtype())?;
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
        Ok(LossOutput { v_t, elementwise, loss, prefix_out: out.prefix.expect("prefix output"), geo: prefix.geo })
    }

    /// GeoPredict's `L_total`: the flow-matching loss (mean over batch, horizon and action
    /// dims) plus `L_track` and `L_depth` from the same joint pass.
    pub fn geo_loss(&self, inp: &Pi0Inputs, noise: &Tensor, actions: &Tensor, time: &[f32], targets: &GeoTargets) -> Result<GeoLoss> {
        let geo = self.geo.as_ref().ok_or_else(|| candle_core::Error::Msg("geo_loss needs a GeoPredict config".into()))?;
        let out = self.compute_loss(inp, noise, actions, time)?;
        let layout = out.geo.expect("GeoPredict prefix");
        let (track, depth) = geo.losses(&out.prefix_out, &layout, targets, &geo.norm(targets)?)?;
        total_loss(&geo.cfg.loss_weights, out.loss.mean_all()?, track, depth)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::{GemmaConfig, GeoConfig, VisionConfig};
    use candle_core::DType;
    use candle_nn::VarMap;

    /// 4 image patches, 3 text tokens, K = 2 keypoints, 2 spatial tokens, H = 2.
    fn tiny_geo() -> Config {
        let gemma = |width| GemmaConfig { width, depth: 2, mlp_dim: 16, num_heads: 2, num_kv_heads: 1, head_dim: 4, vocab_size: 10, rms_norm_eps: 1e-6, rope_max_wavelength: 10_000.0 };
        Config {
            vision: VisionConfig { width: 8, depth: 1, num_heads: 2, mlp_dim: 16, patch_size: 4, image_size: 8, layer_norm_eps: 1e-6 },
            paligemma_lm: gemma(12),
            action_expert: gemma(8),
            action_dim: 4,
            action_horizon: 2,
            max_token_len: 3,
            num_denoising_steps: 2,
            time_posemb: Default::default(),
            image_keys: vec!["base_0_rgb".into()],
            geopredict: Some(GeoConfig {
                num_keypoints: 2,
                history_len: 3,
                track_hidden: 8,
                workspace_size: [1.6, 0.8, 0.8],
                voxel_size: 0.2,
                decoder_dim: 4,
                refine_gaussians: 2,
                ..GeoConfig::paper()
            }),
        }
    }

    fn random_model(cfg: &Config) -> Pi0 {
        let dev = Device::Cpu;
        let vm = VarMap::new();
        let vb = VarBuilder::from_varmap(&vm, DType::F32, &dev);
        Pi0::new(cfg, vb.clone()).unwrap();
        for var in vm.all_vars() {
            var.set(&Tensor::randn(0f32, 0.3, var.shape(), &dev).unwrap()).unwrap();
        }
        // Loaded, not trained: plain tensors, so the fast inference kernels run.
        let tensors: std::collections::HashMap<String, Tensor> =
            vm.data().lock().unwrap().iter().map(|(n, v)| (n.clone(), v.as_tensor().detach())).collect();
        Pi0::new(cfg, VarBuilder::from_tensors(tensors, DType::F32, &dev)).unwrap()
    }

    fn inputs(cfg: &Config) -> Pi0Inputs {
        let dev = Device::Cpu;
        Pi0Inputs {
            images: vec![Tensor::randn(0f32, 0.5, (1, 8, 8, 3), &dev).unwrap()],
            image_masks: vec![vec![true]],
            tokens: Tensor::new(&[[3u32, 5, 0]], &dev).unwrap(),
            token_mask: vec![vec![true, true, false]],
            state: Tensor::randn(0f32, 1., (1, cfg.action_dim), &dev).unwrap(),
            keypoint_history: Some((Tensor::randn(0f32, 0.2, (1, 2, 3, 3), &dev).unwrap() + 1.0).unwrap()),
        }
    }

    #[test]
    fn five_block_mask_is_bidirectional_inside_blocks_and_causal_across() {
        let cfg = tiny_geo();
        assert_eq!(cfg.geopredict.as_ref().unwrap().num_spatial_tokens(), 2);
        let model = random_model(&cfg);
        let prefix = model.embed_prefix(&inputs(&cfg)).unwrap();
        // images 4 + text 3 | history 2 | future 2 + spatial 2 | state | actions 2
        let block: Vec<usize> = [(0, 7), (1, 2), (2, 4), (3, 1), (4, 2)].iter().flat_map(|&(b, n)| std::iter::repeat_n(b, n)).collect();
        let mut valid = vec![true; block.len()];
        valid[6] = false; // the padded text token
        let mask = &model.sequence_mask(&prefix)[0];
        assert_eq!(mask.len(), 16);
        for i in 0..16 {
            for j in 0..16 {
                let want = valid[i] && valid[j] && block[j] <= block[i];
                assert_eq!(mask[i][j], want, "query {i} (block {}) key {j} (block {})", block[i], block[j]);
            }
        }
        assert_eq!(prefix.geo, Some(GeoLayout { start: 7, history: 2, future: 2, spatial: 2 }));
    }

    #[test]
    fn cached_chunk_equals_the_joint_pass_with_geopredict_tokens() {
        let cfg = tiny_geo();
        let model = random_model(&cfg);
        let inp = inputs(&cfg);
        let dev = Device::Cpu;
        let noise = Tensor::randn(0f32, 1., (1, 2, 4), &dev).unwrap();
        let actions = Tensor::randn(0f32, 1., (1, 2, 4), &dev).unwrap();
        let t = 0.3f32;
        let joint = model.compute_loss(&inp, &noise, &actions, &[t]).unwrap();
        let x_t = ((&noise * t as f64).unwrap() + (&actions * (1.0 - t) as f64).unwrap()).unwrap();
        for st in [model.prepare(&inp).unwrap(), model.prepare_compact(&inp).unwrap()] {
            let v = model.velocity(&st, &x_t, t).unwrap();
            let err = (v - &joint.v_t).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
            assert!(err < 1e-5, "cached velocity differs from the joint pass by {err}");
            let tracks = model.predicted_tracks(&st).unwrap().unwrap();
            assert_eq!(tracks.dims(), &[1, 2, 3, 3]);
        }
        // The history changes the actions: it is read.
        let mut moved = inp.clone();
        moved.keypoint_history = Some((inp.keypoint_history.as_ref().unwrap() + 0.5).unwrap());
        let v2 = model.velocity(&model.prepare(&moved).unwrap(), &x_t, t).unwrap();
        let d = (v2 - &joint.v_t).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
        assert!(d > 1e-4);
    }

    #[test]
    fn time_embedding_is_sin_then_cos_with_log_spaced_periods() {
        let e = posemb_sincos(&[0.0, 1.0], 8, &TimePosembConfig::default());
        assert_eq!(&e[..4], &[0.0; 4]);
        assert_eq!(&e[4..8], &[1.0; 4]);
        // t = 1, slowest frequency: period 4 → sin(2π/4) = 1.
        assert!((e[8 + 3] - 1.0).abs() < 1e-6);
        assert!(e[8 + 7].abs() < 1e-6);
    }

    #[test]
    fn the_time_embedding_is_jaxs_at_a_width_whose_linspace_rounds_differently() {
        // openpi's posemb_sincos in JAX 0.5.3 on CPU, dim 48, t = 0.999: (index, sin, cos) at
        // the six of 24 frequencies where `i / 23` and JAX's `i * (1/23)` round apart.
        let jax = [
            (5, -0.7412375807762146f32, -0.6712427735328674f32),
            (7, -0.07149679213762283, -0.9974408149719238),
            (10, 0.6254284977912903, -0.7802814841270447),
            (14, -0.9900296926498413, -0.1408587396144867),
            (19, -0.875342071056366, 0.48350414633750916),
            (20, -0.6608754992485046, -0.7504955530166626),
        ];
        let ours = posemb_sincos(&[0.999], 48, &TimePosembConfig::default());
        let div = TimePosembConfig { periods: PeriodArithmetic::F32Div, ..TimePosembConfig::default() };
        let old = posemb_sincos(&[0.999], 48, &div);
        let mut old_err = 0f32;
        for (i, s, c) in jax {
            // XLA's sin/cos are within an ulp of the correctly rounded ones computed here.
            assert!((ours[i] - s).abs() <= 1.2e-7 && (ours[24 + i] - c).abs() <= 1.2e-7, "{i}: {} {}", ours[i], ours[24 + i]);
            old_err = old_err.max((old[i] - s).abs()).max((old[24 + i] - c).abs());
        }
        assert!(old_err > 1e-5, "i/(n-1) gives {old_err}: the case no longer tells the two apart");
    }

    #[test]
    fn older_period_arithmetic_gives_the_old_trainers_time_embedding() {
        let legacy = TimePosembConfig { periods: PeriodArithmetic::F64, ..TimePosembConfig::default() };
        let (t, dim) = (0.7f32, 64);
        let old = posemb_sincos(&[t], dim, &legacy);
        // The pre-894f8aa formula: fraction i * (1/31) in f32, the period in f64.
        for i in [0usize, 5, 17, 30, 31] {
            let frac = if i == 31 { 1.0 } else { (i as f32 * (1.0f32 / 31.0)) as f64 };
            let w = 1.0f32 / (4e-3 * 1000f64.powf(frac)) as f32 * 2.0 * std::f32::consts::PI;
            assert_eq!(old[i], ((t * w) as f64).sin() as f32, "{i}");
        }
        // 894f8aa..now: i / 31 and a float32 pow.
        let div = TimePosembConfig { periods: PeriodArithmetic::F32Div, ..TimePosembConfig::default() };
        let f32_div = posemb_sincos(&[t], dim, &div);
        for i in [0usize, 5, 17, 30, 31] {
            let w = 1.0f32 / (4e-3f32 * 1000f32.powf(i as f32 / 31.0)) * 2.0 * std::f32::consts::PI;
            assert_eq!(f32_div[i], ((t * w) as f64).sin() as f32, "{i}");
        }
        // They differ from JAX's only by the frequencies' rounding.
        let jax = posemb_sincos(&[t], dim, &TimePosembConfig::default());
        for other in [&old, &f32_div] {
            let diff = jax.iter().zip(other.iter()).map(|(a, b)| (a - b).abs()).fold(0f32, f32::max);
            assert!(diff > 0.0 && diff < 1e-3, "{diff}");
        }
    }
}
