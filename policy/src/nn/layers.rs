//! Small building blocks shared by the SigLIP tower and the Gemma experts: a linear layer that
//! keeps its weight pre-transposed, Gemma's RMSNorm, and one attention kernel.
//!
//! Why not `candle_nn::Linear`: it broadcasts the weight over the batch and runs one small GEMM
//! per batch element; flattening to `[rows, in] x [in, out]` gives the `gemm` crate one large,
//! well-shaped product. Fused projections (q|k|v, gate|up) are built by [`Lin::fused`].

use candle_core::{DType, Module, Result, Tensor, D};
use candle_nn::VarBuilder;

/// `y = x W^T + b` with `W^T` stored contiguous as `[in, out]`.
#[derive(Debug, Clone)]
pub struct Lin {
    w_t: Tensor,
    b: Option<Tensor>,
}

impl Lin {
    /// Loads `weight [out, in]` (and `bias [out]` when `bias`) from `vb`.
    pub fn new(in_dim: usize, out_dim: usize, bias: bool, vb: VarBuilder) -> Result<Self> {
        Self::fused(in_dim, &[out_dim], bias, &[vb])
    }

    /// Concatenates several checkpoint linears along the output dim, so one GEMM computes them
    /// all; `outs[i]` is the output size of `vbs[i]`.
    pub fn fused(in_dim: usize, outs: &[usize], bias: bool, vbs: &[VarBuilder]) -> Result<Self> {
        let mut ws = Vec::with_capacity(vbs.len());
        let mut bs = Vec::with_capacity(vbs.len());
        for (vb, &out) in vbs.iter().zip(outs) {
            ws.push(vb.get((out, in_dim), "weight")?);
            if bias {
                bs.push(vb.get(out, "bias")?);
            }
        }
        let w_t = Tensor::cat(&ws, 0)?.t()?.contiguous()?;
        let b = if bias { Some(Tensor::cat(&bs, 0)?) } else { None };
        Ok(Self { w_t, b })
    }

    /// From a weight already in PyTorch `[out, in]` layout.
    pub fn from_parts(w: &Tensor, b: Option<Tensor>) -> Result<Self> {
        Ok(Self { w_t: w.t()?.contiguous()?, b })
    }

    pub fn out_dim(&self) -> usize {
        self.w_t.dims()[1]
    }
}

impl Module for Lin {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let dims = x.dims().to_vec();
        let in_dim = dims[dims.len() - 1];
        let rows = x.elem_count() / in_dim;
        let y = x.reshape((rows, in_dim))?.matmul(&self.w_t)?;
        let y = match &self.b {
            Some(b) => y.broadcast_add(b)?,
            None => y,
        };
        let mut out = dims;
        *out.last_mut().unwrap() = self.w_t.dims()[1];
        y.reshape(out)
    }
}

/// Gemma RMSNorm `x * rsqrt(mean(x^2) + eps) * (1 + w)`; `1 + w` is folded in at load time.
#[derive(Debug, Clone)]
pub struct RmsNorm {
    scale: Tensor,
    eps: f32,
}

impl RmsNorm {
    pub fn new(dim: usize, eps: f64, vb: VarBuilder) -> Result<Self> {
        let scale = (vb.get(dim, "weight")? + 1.0)?;
        Ok(Self { scale, eps: eps as f32 })
    }
}

impl Module for RmsNorm {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        // candle's fused rms_norm records no backward and has no f64 kernel: those take the slow one.
        if x.track_op() || self.scale.track_op() || x.dtype() == DType::F64 {
            return candle_nn::ops::rms_norm_slow(x, &self.scale, self.eps);
        }
        candle_nn::ops::rms_norm(&x.contiguous()?, &self.scale, self.eps)
    }
}

/// LayerNorm with weight and bias (SigLIP). Own type because `candle_nn::LayerNorm` takes
/// the fused kernel, which records no backward, even when a gradient is needed.
#[derive(Debug, Clone)]
pub struct LayerNorm {
    weight: Tensor,
    bias: Tensor,
    eps: f32,
}

impl LayerNorm {
    pub fn new(dim: usize, eps: f64, vb: VarBuilder) -> Result<Self> {
        Ok(Self { weight: vb.get(dim, "weight")?, bias: vb.get(dim, "bias")?, eps: eps as f32 })
    }
}

impl Module for LayerNorm {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        if x.track_op() || self.weight.track_op() || x.dtype() == DType::F64 {
            return candle_nn::ops::layer_norm_slow(x, &self.weight, &self.bias, self.eps);
        }
        candle_nn::ops::layer_norm(&x.contiguous()?, &self.weight, &self.bias, self.eps)
    }
}

/// Value used by openpi for masked logits (finite, so fully masked rows become uniform).
pub const BIG_NEG: f32 = -2.381_976_3e38;

/// Largest head dim the fused CPU attention kernel is used for (measured: faster at 16, slower
/// at 64 than candle's GEMMs).
pub const FUSED_MAX_HEAD_DIM: usize = 32;

/// Scaled dot-product attention with grouped kv heads.
///
/// `q`: `[B, Lq, H, D]` already scaled; `k`, `v`: `[B, Lk, G, D]` with `H % G == 0` (query head
/// `n` uses kv head `n / (H/G)`); `bias`: additive `[B, 1, Lq, 1, Lk]` (0 or [`BIG_NEG`]).
/// Returns `[B, Lq, H*D]`. With one kv head (Gemma MQA) no transpose is needed at all: the
/// query heads are folded into the rows of one GEMM against the shared keys.
/// On CPU (f32) with head dims up to [`FUSED_MAX_HEAD_DIM`] this runs the fused kernel
/// [`crate::nn::fastmath::attention`]: GEMMs with a 16-long inner dimension (the tiny Gemma
/// experts) reach ~10 GFLOP/s, and the fused kernel is 1.7x faster there; from 64 up (SigLIP)
/// the GEMMs win. Elsewhere it runs [`attention_tensors`].
pub fn attention(q: &Tensor, k: &Tensor, v: &Tensor, bias: Option<&Tensor>) -> Result<Tensor> {
    let training = q.track_op() || k.track_op() || v.track_op();
    if !training && q.device().is_cpu() && q.dtype() == DType::F32 && q.dim(3)? <= FUSED_MAX_HEAD_DIM {
        return crate::nn::fastmath::attention(q, k, v, bias);
    }
    attention_tensors(q, k, v, bias)
}

/// [`attention`] as candle tensor ops (any device; the reference the fused kernel is tested
/// against; differentiable, so training passes use it).
pub fn attention_tensors(q: &Tensor, k: &Tensor, v: &Tensor, bias: Option<&Tensor>) -> Result<Tensor> {
    let (b, lq, h, d) = q.dims4()?;
    let (_, lk, g, _) = k.dims4()?;
    let hg = h / g;
    let (q, k, v) = if g == 1 {
        (q.reshape((b, lq * h, d))?, k.reshape((b, lk, d))?, v.reshape((b, lk, d))?)
    } else {
        let q = q.reshape((b, lq, g, hg, d))?.permute((0, 2, 1, 3, 4))?.contiguous()?;
        let k = k.transpose(1, 2)?.contiguous()?;
        let v = v.transpose(1, 2)?.contiguous()?;
        (q.reshape((b * g, lq * hg, d))?, k.reshape((b * g, lk, d))?, v.reshape((b * g, lk, d))?)
    };
    let logits = q.matmul(&k.t()?)?; // [B*G, Lq*Hg, Lk]
    let logits = logits.reshape((b, g, lq, hg, lk))?;
    let logits = match bias {
        Some(bias) => logits.broadcast_add(&bias.to_dtype(logits.dtype())?)?,
        None => logits,
    };
    let probs = crate::nn::fastmath::softmax_last_dim(&logits)?.reshape((b * g, lq * hg, lk))?;
    let out = probs.matmul(&v)?; // [B*G, Lq*Hg, D]
    if g == 1 {
        out.reshape((b, lq, h * d))
    } else {
        out.reshape((b, g, lq, hg, d))?.permute((0, 2, 1, 3, 4))?.contiguous()?.reshape((b, lq, h * d))
    }
}

/// Splits the last dim of `x` into consecutive pieces of the given sizes.
pub fn split_last(x: &Tensor, sizes: &[usize]) -> Result<Vec<Tensor>> {
    let mut out = Vec::with_capacity(sizes.len());
    let mut start = 0;
    for &s in sizes {
        out.push(x.narrow(D::Minus1, start, s)?);
        start += s;
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    /// Reference attention with explicit repeat of kv heads, one head at a time.
    fn naive(q: &Tensor, k: &Tensor, v: &Tensor, bias: &Tensor) -> Tensor {
        let (b, lq, h, _) = q.dims4().unwrap();
        let g = k.dim(2).unwrap();
        let mut heads = Vec::new();
        for n in 0..h {
            let qn = q.narrow(2, n, 1).unwrap().squeeze(2).unwrap();
            let kn = k.narrow(2, n / (h / g), 1).unwrap().squeeze(2).unwrap();
            let vn = v.narrow(2, n / (h / g), 1).unwrap().squeeze(2).unwrap();
            let l = qn.matmul(&kn.t().unwrap()).unwrap();
            let l = l.broadcast_add(&bias.reshape((b, lq, l.dim(2).unwrap())).unwrap()).unwrap();
            let p = candle_nn::ops::softmax_last_dim(&l).unwrap();
            heads.push(p.matmul(&vn).unwrap());
        }
        Tensor::cat(&heads, 2).unwrap()
    }

    #[test]
    fn attention_matches_naive_for_mqa_and_grouped_heads() {
        let dev = Device::Cpu;
        for g in [1usize, 2, 4] {
            let (b, lq, lk, h, d) = (2, 5, 37, 4, 3); // 37 keys: one full register block and a tail
            let q = Tensor::randn(0f32, 1., (b, lq, h, d), &dev).unwrap();
            let k = Tensor::randn(0f32, 1., (b, lk, g, d), &dev).unwrap();
            let v = Tensor::randn(0f32, 1., (b, lk, g, d), &dev).unwrap();
            let mask: Vec<f32> =
                (0..b * lq * lk).map(|i| if i % 3 == 0 { BIG_NEG } else { 0.0 }).collect();
            let bias = Tensor::from_vec(mask, (b, 1, lq, 1, lk), &dev).unwrap();
            let want = naive(&q, &k, &v, &bias);
            for got in [attention(&q, &k, &v, Some(&bias)).unwrap(), attention_tensors(&q, &k, &v, Some(&bias)).unwrap()] {
                let err = (got - &want).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
                assert!(err < 1e-5, "g={g} err={err}");
            }
            // No bias: every key attended.
            let zero = bias.zeros_like().unwrap();
            let got = attention(&q, &k, &v, None).unwrap();
            let err = (got - naive(&q, &k, &v, &zero)).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
            assert!(err < 1e-5, "g={g} no bias: err={err}");
        }
    }

    /// N(0, std²) from a seeded generator: the accuracy comparisons must not vary by run.
    fn seeded(seed: u64, shape: &[usize], std: f32) -> Tensor {
        use rand::SeedableRng;
        use rand_distr::{Distribution, Normal};
        let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
        let normal = Normal::new(0.0f32, std).unwrap();
        let n = shape.iter().product();
        Tensor::from_vec((0..n).map(|_| normal.sample(&mut rng)).collect::<Vec<f32>>(), shape, &Device::Cpu).unwrap()
    }

    /// Max |a - b| with both in f64.
    fn err64(a: &Tensor, b: &Tensor) -> f64 {
        (a.to_dtype(DType::F64).unwrap() - b.to_dtype(DType::F64).unwrap()).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f64>().unwrap()
    }

    /// Against candle's tensor ops in f64 (the exact answer up to f64 rounding), the fused f32
    /// kernel is at least as accurate as candle's f32 path (its GEMMs), at the head dims the
    /// models use (16, 32) and with long key rows: its dot products and value sums are fused
    /// multiply-adds, one rounding per term as in the GEMMs (with two, 1.33x candle's error at
    /// 300 keys).
    #[test]
    fn fused_attention_is_as_accurate_as_candles_ops() {
        let dev = Device::Cpu;
        for (seed, (d, lk, scale)) in [(16usize, 300usize, 1.0f32), (32, 97, 3.0), (8, 33, 6.0), (16, 300, 2.0)].into_iter().enumerate() {
            let (b, lq, h, g) = (2, 7, 4, 1);
            let seed = 10 * seed as u64;
            let q = seeded(seed, &[b, lq, h, d], scale);
            let k = seeded(seed + 1, &[b, lk, g, d], 1.0);
            let v = seeded(seed + 2, &[b, lk, g, d], 1.0);
            let mask: Vec<f32> = (0..b * lq * lk).map(|i| if i % 5 == 0 { BIG_NEG } else { 0.0 }).collect();
            let bias = Tensor::from_vec(mask, (b, 1, lq, 1, lk), &dev).unwrap();
            let f64s = |t: &Tensor| t.to_dtype(DType::F64).unwrap();
            let exact = attention_tensors(&f64s(&q), &f64s(&k), &f64s(&v), Some(&bias)).unwrap();
            let fused = err64(&attention(&q, &k, &v, Some(&bias)).unwrap(), &exact);
            let candle = err64(&attention_tensors(&q, &k, &v, Some(&bias)).unwrap(), &exact);
            println!("attention d={d} lk={lk}: fused {fused:.3e}, candle {candle:.3e}");
            assert!(fused <= candle * 1.05 + 1e-8, "d={d} lk={lk}: fused {fused:e} vs candle {candle:e}");
        }
    }

    #[test]
    fn fused_gelu_and_softmax_are_as_accurate_as_candles() {
        let x = seeded(7, &[32, 517], 4.0);
        let x64 = x.to_dtype(DType::F64).unwrap();
        let exact = x64.gelu().unwrap();
        let (fused, candle) = (err64(&crate::nn::fastmath::gelu_tanh(&x).unwrap(), &exact), err64(&x.gelu().unwrap(), &exact));
        println!("gelu: fused {fused:.3e}, candle {candle:.3e}");
        assert!(fused <= candle + 1e-9, "gelu: fused {fused:e} vs candle {candle:e}");
        let logits = (x * 5.0).unwrap();
        let exact = candle_nn::ops::softmax_last_dim(&logits.to_dtype(DType::F64).unwrap()).unwrap();
        let fused = err64(&crate::nn::fastmath::softmax_last_dim(&logits).unwrap(), &exact);
        let candle = err64(&candle_nn::ops::softmax_last_dim(&logits).unwrap(), &exact);
        println!("softmax: fused {fused:.3e}, candle {candle:.3e}");
        assert!(fused <= candle + 1e-9, "softmax: fused {fused:e} vs candle {candle:e}");
    }

    #[test]
    fn fused_gelu_gradient_is_as_accurate_as_candles() {
        // d/dx of sum(w * gelu(x)) is w * gelu'(x): against candle's backward in f64.
        let x = seeded(11, &[16, 301], 4.0);
        let w = seeded(12, &[16, 301], 1.0);
        let grad = |x: &Tensor, fused: bool| {
            let v = candle_core::Var::from_tensor(x).unwrap();
            let y = if fused { crate::nn::fastmath::gelu_tanh(v.as_tensor()) } else { v.as_tensor().gelu() }.unwrap();
            let loss = (y * w.to_dtype(x.dtype()).unwrap()).unwrap().sum_all().unwrap();
            loss.backward().unwrap().get(v.as_tensor()).unwrap().clone()
        };
        let exact = grad(&x.to_dtype(DType::F64).unwrap(), false);
        let (fused, candle) = (err64(&grad(&x, true), &exact), err64(&grad(&x, false), &exact));
        println!("gelu gradient: fused {fused:.3e}, candle {candle:.3e}");
        assert!(fused <= candle * 1.05 + 1e-9, "gelu gradient: fused {fused:e} vs candle {candle:e}");
    }

    #[test]
    fn fused_linear_is_the_concatenation_of_its_parts() {
        let dev = Device::Cpu;
        let mut map = std::collections::HashMap::new();
        map.insert("a.weight".to_string(), Tensor::randn(0f32, 1., (3, 4), &dev).unwrap());
        map.insert("a.bias".to_string(), Tensor::randn(0f32, 1., 3, &dev).unwrap());
        map.insert("b.weight".to_string(), Tensor::randn(0f32, 1., (2, 4), &dev).unwrap());
        map.insert("b.bias".to_string(), Tensor::randn(0f32, 1., 2, &dev).unwrap());
        let vb = VarBuilder::from_tensors(map.clone(), DType::F32, &dev);
        let fused = Lin::fused(4, &[3, 2], true, &[vb.pp("a"), vb.pp("b")]).unwrap();
        let x = Tensor::randn(0f32, 1., (2, 5, 4), &dev).unwrap();
        let y = fused.forward(&x).unwrap();
        assert_eq!(y.dims(), &[2, 5, 5]);
        let wa = &map["a.weight"];
        let ya = x.broadcast_matmul(&wa.t().unwrap()).unwrap().broadcast_add(&map["a.bias"]).unwrap();
        let err = (y.narrow(2, 0, 3).unwrap() - ya).unwrap().abs().unwrap().max_all().unwrap();
        assert!(err.to_scalar::<f32>().unwrap() < 1e-5);
    }
}
