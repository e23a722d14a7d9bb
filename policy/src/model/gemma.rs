//! The joint two-expert Gemma of pi0 ("mixture of experts" over token groups).
//!
//! Group 0 (prefix: images + text) runs through the PaliGemma LM weights, group 1 (suffix:
//! state + noisy actions) through the action-expert weights. In each layer every group applies
//! its own input norm and q/k/v projection, the q/k/v of all groups are concatenated over the
//! sequence and ONE attention runs (with the big_vision mask given as an additive bias), then the
//! output is split back and each group applies its own o_proj, residual, post-attention norm,
//! GeGLU MLP and residual. A final norm per group closes the stack.
//!
//! RoPE uses explicit per-token positions ([`Rope`]), because openpi's positions are
//! `cumsum(valid) - 1` and a masked camera shifts every later position. Keys/values can be
//! returned as a [`KvCache`] (after RoPE) and fed back so the denoising steps run the expert
//! alone against the cached prefix.

use crate::config::GemmaConfig;
use crate::nn::layers::{attention, split_last, Lin, RmsNorm};
use candle_core::{Device, Module, Result, Tensor};
use candle_nn::{Embedding, VarBuilder};

/// RoPE cos/sin tables `[B, L, head_dim/2]` for explicit positions, built once per chunk.
#[derive(Debug, Clone)]
pub struct Rope {
    cos: Tensor,
    sin: Tensor,
}

impl Rope {
    /// `positions[b][i]` is the RoPE position of token `i` of example `b`. Computed as openpi
    /// does in float32: `pos / max_wavelength^(2i/head_dim)`.
    pub fn new(positions: &[Vec<i64>], head_dim: usize, max_wavelength: f64, dev: &Device) -> Result<Self> {
        let half = head_dim / 2;
        let timescale: Vec<f32> = (0..half)
            .map(|i| {
                let exponent = (2.0f32 / head_dim as f32) * i as f32;
                max_wavelength.powf(exponent as f64) as f32
            })
            .collect();
        let (b, l) = (positions.len(), positions.first().map_or(0, |p| p.len()));
        let mut cos = Vec::with_capacity(b * l * half);
        let mut sin = Vec::with_capacity(b * l * half);
        for row in positions {
            assert_eq!(row.len(), l, "ragged positions");
            for &p in row {
                for ts in &timescale {
                    let r = (p as f32 / ts) as f64;
                    cos.push(r.cos() as f32);
                    sin.push(r.sin() as f32);
                }
            }
        }
        Ok(Self {
            cos: Tensor::from_vec(cos, (b, l, half), dev)?,
            sin: Tensor::from_vec(sin, (b, l, half), dev)?,
        })
    }

    /// `x`: `[B, L, H, D]`, rotate-half layout (first half pairs with second half).
    pub fn apply(&self, x: &Tensor) -> Result<Tensor> {
        // candle's rope_thd records no backward, and wants cos/sin in x's dtype (f32 here).
        if x.track_op() || x.dtype() != self.cos.dtype() {
            return self.apply_differentiable(x);
        }
        candle_nn::rotary_emb::rope_thd(&x.contiguous()?, &self.cos, &self.sin)
    }

    /// The same rotation as tensor ops (candle's `rope_thd` records no backward).
    fn apply_differentiable(&self, x: &Tensor) -> Result<Tensor> {
        let half = x.dim(3)? / 2;
        let (x1, x2) = (x.narrow(3, 0, half)?, x.narrow(3, half, half)?);
        let cos = self.cos.to_dtype(x.dtype())?.unsqueeze(2)?;
        let sin = self.sin.to_dtype(x.dtype())?.unsqueeze(2)?;
        let r1 = (x1.broadcast_mul(&cos)? - x2.broadcast_mul(&sin)?)?;
        let r2 = (x1.broadcast_mul(&sin)? + x2.broadcast_mul(&cos)?)?;
        Tensor::cat(&[r1, r2], 3)
    }
}

/// Per-layer keys and values `[B, L, kv_heads, head_dim]`, keys after RoPE.
#[derive(Debug, Clone)]
pub struct KvCache {
    pub k: Vec<Tensor>,
    pub v: Vec<Tensor>,
}

#[derive(Debug, Clone)]
struct DecoderLayer {
    input_layernorm: RmsNorm,
    qkv: Lin,
    o_proj: Lin,
    post_attention_layernorm: RmsNorm,
    gate_up: Lin,
    down_proj: Lin,
    q_dim: usize,
    kv_dim: usize,
    mlp_dim: usize,
}

impl DecoderLayer {
    fn new(cfg: &GemmaConfig, vb: VarBuilder) -> Result<Self> {
        let (w, eps) = (cfg.width, cfg.rms_norm_eps);
        let q_dim = cfg.num_heads * cfg.head_dim;
        let kv_dim = cfg.num_kv_heads * cfg.head_dim;
        let att = vb.pp("self_attn");
        let mlp = vb.pp("mlp");
        Ok(Self {
            input_layernorm: RmsNorm::new(w, eps, vb.pp("input_layernorm"))?,
            qkv: Lin::fused(w, &[q_dim, kv_dim, kv_dim], false, &[att.pp("q_proj"), att.pp("k_proj"), att.pp("v_proj")])?,
            o_proj: Lin::new(q_dim, w, false, att.pp("o_proj"))?,
            post_attention_layernorm: RmsNorm::new(w, eps, vb.pp("post_attention_layernorm"))?,
            gate_up: Lin::fused(w, &[cfg.mlp_dim, cfg.mlp_dim], false, &[mlp.pp("gate_proj"), mlp.pp("up_proj")])?,
            down_proj: Lin::new(cfg.mlp_dim, w, false, mlp.pp("down_proj"))?,
            q_dim,
            kv_dim,
            mlp_dim: cfg.mlp_dim,
        })
    }

    /// Input norm and q/k/v projection: `[B, L, q_dim]`, `[B, L, kv_dim]` x2.
    fn qkv(&self, x: &Tensor) -> Result<Vec<Tensor>> {
        let h = self.qkv.forward(&self.input_layernorm.forward(x)?)?;
        split_last(&h, &[self.q_dim, self.kv_dim, self.kv_dim])
    }

    /// Everything after attention: o_proj, residual, post norm, GeGLU MLP, residual.
    fn finish(&self, x: &Tensor, attn: &Tensor) -> Result<Tensor> {
        let x = (x + self.o_proj.forward(attn)?)?;
        let h = self.gate_up.forward(&self.post_attention_layernorm.forward(&x)?)?;
        let gu = split_last(&h, &[self.mlp_dim, self.mlp_dim])?;
        let h = (crate::nn::fastmath::gelu_tanh(&gu[0])? * &gu[1])?; // gelu is the tanh approximation, as in Gemma
        x + self.down_proj.forward(&h)?
    }
}

/// One Gemma stack's weights: layers + final norm (+ token embedding for the LM).
#[derive(Debug, Clone)]
pub struct GemmaStack {
    layers: Vec<DecoderLayer>,
    norm: RmsNorm,
    embed_tokens: Option<Embedding>,
    width: usize,
}

impl GemmaStack {
    /// `vb` points at `...language_model` or `...gemma_expert.model`.
    pub fn new(cfg: &GemmaConfig, with_embedding: bool, vb: VarBuilder) -> Result<Self> {
        let vbl = vb.pp("layers");
        let layers = (0..cfg.depth).map(|i| DecoderLayer::new(cfg, vbl.pp(i))).collect::<Result<_>>()?;
        let norm = RmsNorm::new(cfg.width, cfg.rms_norm_eps, vb.pp("norm"))?;
        let embed_tokens = if with_embedding {
            let table = vb.pp("embed_tokens").get((cfg.vocab_size, cfg.width), "weight")?;
            Some(Embedding::new(table, cfg.width))
        } else {
            None
        };
        Ok(Self { layers, norm, embed_tokens, width: cfg.width })
    }

    /// Token embeddings scaled by sqrt(width), as Gemma's embedder does.
    pub fn embed(&self, tokens: &Tensor) -> Result<Tensor> {
        let emb = self.embed_tokens.as_ref().ok_or_else(|| candle_core::Error::Msg("stack has no embed_tokens".into()))?;
        emb.forward(tokens)? * (self.width as f64).sqrt()
    }
}

/// Both stacks plus the shared head layout.
#[derive(Debug, Clone)]
pub struct JointGemma {
    pub lm: GemmaStack,
    pub expert: GemmaStack,
    heads: usize,
    kv_heads: usize,
    head_dim: usize,
}

/// Output of [`JointGemma::forward`]: final-normed hidden states per group, and the cache
/// (when asked for) holding only the keys/values of this call's tokens.
pub struct JointOutput {
    pub prefix: Option<Tensor>,
    pub suffix: Option<Tensor>,
    pub cache: Option<KvCache>,
}

impl JointGemma {
    pub fn new(lm_cfg: &GemmaConfig, ex_cfg: &GemmaConfig, lm_vb: VarBuilder, ex_vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            lm: GemmaStack::new(lm_cfg, true, lm_vb)?,
            expert: GemmaStack::new(ex_cfg, false, ex_vb)?,
            heads: lm_cfg.num_heads,
            kv_heads: lm_cfg.num_kv_heads,
            head_dim: lm_cfg.head_dim,
        })
    }

    /// Runs the joint layers. `prefix`/`suffix`: `[B, Lp, W_lm]` / `[B, Ls, W_ex]` (either may be
    /// absent). `rope` covers the query tokens (prefix then suffix), `bias` is
    /// `[B, 1, Lq, 1, Lk]` (None: nothing masked) over keys `[cache | prefix | suffix]`.
    pub fn forward(
        &self,
        prefix: Option<&Tensor>,
        suffix: Option<&Tensor>,
        rope: &Rope,
        bias: Option<&Tensor>,
        cache: Option<&KvCache>,
        keep_kv: bool,
    ) -> Result<JointOutput> {
        let stacks = [&self.lm, &self.expert];
        let mut xs: Vec<Option<Tensor>> = vec![prefix.cloned(), suffix.cloned()];
        let lens: Vec<usize> = xs.iter().map(|x| x.as_ref().map_or(0, |x| x.dim(1).unwrap_or(0))).collect();
        let b = xs.iter().flatten().next().ok_or_else(|| candle_core::Error::Msg("no tokens".into()))?.dim(0)?;
        let lq: usize = lens.iter().sum();
        let (h, g, d) = (self.heads, self.kv_heads, self.head_dim);
        let scale = (d as f64).powf(-0.5);
        let mut kept = KvCache { k: Vec::new(), v: Vec::new() };

        for l in 0..self.lm.layers.len() {
            let (mut qs, mut ks, mut vs) = (Vec::new(), Vec::new(), Vec::new());
            for (i, x) in xs.iter().enumerate() {
                if let Some(x) = x {
                    let p = stacks[i].layers[l].qkv(x)?;
                    qs.push(p[0].clone());
                    ks.push(p[1].clone());
                    vs.push(p[2].clone());
                }
            }
            let q = Tensor::cat(&qs, 1)?.reshape((b, lq, h, d))?;
            let q = (rope.apply(&q)? * scale)?;
            let k = rope.apply(&Tensor::cat(&ks, 1)?.reshape((b, lq, g, d))?)?;
            let v = Tensor::cat(&vs, 1)?.contiguous()?.reshape((b, lq, g, d))?;
            if keep_kv {
                kept.k.push(k.clone());
                kept.v.push(v.clone());
            }
            let (k, v) = match cache {
                Some(c) => (Tensor::cat(&[&c.k[l], &k], 1)?, Tensor::cat(&[&c.v[l], &v], 1)?),
                None => (k, v),
            };
            let attn = attention(&q, &k, &v, bias)?;
            let mut start = 0;
            for (i, x) in xs.iter_mut().enumerate() {
                if let Some(xi) = x.as_ref() {
                    let a = attn.narrow(1, start, lens[i])?;
                    *x = Some(stacks[i].layers[l].finish(xi, &a)?);
                    start += lens[i];
                }
            }
        }
        let mut outs = xs.into_iter().enumerate().map(|(i, x)| x.map(|x| stacks[i].norm.forward(&x)).transpose());
        Ok(JointOutput {
            prefix: outs.next().unwrap()?,
            suffix: outs.next().unwrap()?,
            cache: keep_kv.then_some(kept),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nn::masks::{attn_bias, positions};
    use candle_core::DType;
    use candle_nn::VarMap;

    fn tiny() -> GemmaConfig {
        GemmaConfig { width: 16, depth: 2, mlp_dim: 32, num_heads: 4, num_kv_heads: 1, head_dim: 8, vocab_size: 20, rms_norm_eps: 1e-6, rope_max_wavelength: 10_000.0 }
    }

    #[test]
    fn cached_suffix_pass_equals_the_joint_pass() {
        // The KV-cache path of sampling must give the same suffix output as one joint forward.
        let dev = Device::Cpu;
        let vm = VarMap::new();
        let vb = VarBuilder::from_varmap(&vm, DType::F32, &dev);
        let (lm, mut ex) = (tiny(), tiny());
        ex.width = 12;
        ex.mlp_dim = 24;
        let model = JointGemma::new(&lm, &ex, vb.pp("lm"), vb.pp("ex")).unwrap();
        let (b, lp, ls) = (2, 6, 3);
        let pre = Tensor::randn(0f32, 1., (b, lp, 16), &dev).unwrap();
        let suf = Tensor::randn(0f32, 1., (b, ls, 12), &dev).unwrap();
        let mut valid = vec![vec![true; lp + ls]; b];
        valid[1][2] = false;
        let mut ar = vec![false; lp + ls];
        ar[lp] = true;
        ar[lp + 1] = true;
        let pos = positions(&valid);
        let full_rope = Rope::new(&pos, 8, 10_000.0, &dev).unwrap();
        let full_bias = attn_bias(&valid, &ar, 0..lp + ls, &dev).unwrap();
        let joint = model.forward(Some(&pre), Some(&suf), &full_rope, full_bias.as_ref(), None, false).unwrap();

        let pre_valid: Vec<Vec<bool>> = valid.iter().map(|v| v[..lp].to_vec()).collect();
        let pre_rope = Rope::new(&positions(&pre_valid), 8, 10_000.0, &dev).unwrap();
        let pre_bias = attn_bias(&pre_valid, &ar[..lp], 0..lp, &dev).unwrap();
        let p = model.forward(Some(&pre), None, &pre_rope, pre_bias.as_ref(), None, true).unwrap();
        let suf_pos: Vec<Vec<i64>> = pos.iter().map(|p| p[lp..].to_vec()).collect();
        let suf_rope = Rope::new(&suf_pos, 8, 10_000.0, &dev).unwrap();
        let suf_bias = attn_bias(&valid, &ar, lp..lp + ls, &dev).unwrap();
        let s = model.forward(None, Some(&suf), &suf_rope, suf_bias.as_ref(), p.cache.as_ref(), false).unwrap();

        let err = (s.suffix.unwrap() - joint.suffix.unwrap()).unwrap().abs().unwrap().max_all().unwrap();
        assert!(err.to_scalar::<f32>().unwrap() < 1e-5);
        let err = (p.prefix.unwrap() - joint.prefix.unwrap()).unwrap().abs().unwrap().max_all().unwrap();
        assert!(err.to_scalar::<f32>().unwrap() < 1e-5);
        assert_eq!(p.cache.unwrap().k[0].dims(), &[b, lp, 1, 8]);
    }

    #[test]
    fn differentiable_rope_equals_the_fused_kernel() {
        let dev = Device::Cpu;
        let rope = Rope::new(&[vec![0, 3, 7], vec![1, 2, 40]], 8, 10_000.0, &dev).unwrap();
        let x = Tensor::randn(0f32, 1., (2, 3, 2, 8), &dev).unwrap();
        let err = (rope.apply(&x).unwrap() - rope.apply_differentiable(&x).unwrap()).unwrap().abs().unwrap().max_all().unwrap();
        assert!(err.to_scalar::<f32>().unwrap() < 1e-6);
    }

    #[test]
    fn rope_at_position_zero_is_identity() {
        let dev = Device::Cpu;
        let rope = Rope::new(&[vec![0, 3]], 8, 10_000.0, &dev).unwrap();
        let x = Tensor::randn(0f32, 1., (1, 2, 2, 8), &dev).unwrap();
        let y = rope.apply(&x).unwrap();
        let d0 = (y.narrow(1, 0, 1).unwrap() - x.narrow(1, 0, 1).unwrap()).unwrap().abs().unwrap().max_all().unwrap();
        assert!(d0.to_scalar::<f32>().unwrap() < 1e-7);
        let d1 = (y.narrow(1, 1, 1).unwrap() - x.narrow(1, 1, 1).unwrap()).unwrap().abs().unwrap().max_all().unwrap();
        assert!(d1.to_scalar::<f32>().unwrap() > 1e-3);
    }
}
