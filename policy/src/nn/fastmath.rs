//! Fused CPU kernels for pi0's hot spots: GELU (tanh approximation), softmax, and attention.
//!
//! Why: candle's `gelu` calls libm `tanhf` per element and its softmax libm `expf` (~30 % of a
//! chunk in perf: `__expm1f`, `__tanhf`, `__expf`), and attention as two GEMMs with a
//! 16-long inner dimension (the Gemma experts' head dim) ran at ~10 GFLOP/s. Here all use one
//! polynomial `exp` that LLVM vectorises (AVX2 when present), on rayon chunks. GELU is
//! differentiable (its backward is fused too: training spent ~20 % of a step in candle's);
//! softmax and attention record no gradient, so training falls back to candle's. The polynomial's
//! relative error is below 2e-7 (about 1 ulp), far inside the golden 1e-4 tolerance.

use candle_core::{CpuStorage, CustomOp1, CustomOp2, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

/// Elements per rayon task: large enough that scheduling costs nothing.
const CHUNK: usize = 16 * 1024;

/// `e^x` for f32, Cephes' `expf` made branch-free so LLVM vectorises it: x = n ln2 + r with
/// ln2 split in two (the high part exact in a few bits, so `n * C1` is exact), a degree-7
/// minimax-style polynomial on |r| <= ln2/2, 2^n built from bits. 0 below -87, +inf above 88.5.
#[inline(always)]
pub fn exp(x: f32) -> f32 {
    const LOG2E: f32 = std::f32::consts::LOG2_E;
    const C1: f32 = 355.0 / 512.0; // 0.693359375: few mantissa bits, so n * C1 is exact
    const C2: f32 = -2.121_944_4e-4;
    // Adding and subtracting 1.5 * 2^23 rounds to the nearest integer without a libm call.
    const ROUND: f32 = 12_582_912.0;
    let xc = x.clamp(-87.0, 88.5);
    let t = xc * LOG2E + ROUND;
    let n = t - ROUND;
    // n as an integer, read from t's mantissa: `n as i32` would be a saturating (scalar) cast.
    let ni = t.to_bits().wrapping_sub(ROUND.to_bits()) as i32;
    let r = (xc - n * C1) - n * C2;
    let p = 1.987_569_1e-4;
    let p = p * r + 1.398_199_9e-3;
    let p = p * r + 8.333_452e-3;
    let p = p * r + 4.166_579_6e-2;
    let p = p * r + 1.666_666_5e-1;
    let p = p * r + 0.5;
    let y = (p * r * r + r) + 1.0;
    let y = y * f32::from_bits(((ni + 127) as u32) << 23);
    if x < -87.0 {
        0.0
    } else if x > 88.5 {
        f32::INFINITY
    } else {
        y
    }
}

/// GELU, tanh approximation: `0.5 x (1 + tanh(u)) = x / (1 + e^(-2u))`,
/// `u = sqrt(2/pi) x (1 + 0.044715 x^2)`. Written as `x - x s` for x >= 0 and `x s` below, with
/// `s = a / (1 + a)`, `a = e^(-2|u|) <= 1`: the correction `x s` is small where `x` is large, so
/// its rounding stays small, and the result rounds once more, where `x / (1 + a)` rounds `1 + a`
/// to 1 ulp of 1 and divides (max error on N(0, 4) inputs: 2.4e-7, against candle's libm `tanhf`
/// path 4.3e-7 and `x / (1 + a)` 5.2e-7).
#[inline(always)]
fn gelu_one(x: f32) -> f32 {
    const K: f32 = 0.797_884_6; // sqrt(2 / pi)
    let u = K * x * 0.044_715f32.mul_add(x * x, 1.0);
    let a = exp(-2.0 * u.abs());
    let s = a / (1.0 + a);
    if x >= 0.0 { x - x * s } else { x * s }
}

/// `simd!(kernel(args))` runs `kernel` compiled for AVX2 (8 lanes instead of SSE2's 4), with
/// FMA where the CPU has both, else as built. Kernels are `#[inline(always)]`, so each call site
/// gets its own copy. Only explicit `mul_add` becomes a fused multiply-add (Rust never contracts
/// `a * b + c`), and `mul_add` rounds once on every CPU (without FMA hardware it is a libm call):
/// results do not depend on the machine, only speed does.
macro_rules! simd {
    ($kernel:ident($($arg:expr),* $(,)?)) => {{
        #[cfg(target_arch = "x86_64")]
        {
            #[target_feature(enable = "avx2,fma")]
            unsafe fn avx2_fma<A, R>(f: impl FnOnce(A) -> R, a: A) -> R {
                f(a)
            }
            #[target_feature(enable = "avx2")]
            unsafe fn avx2<A, R>(f: impl FnOnce(A) -> R, a: A) -> R {
                f(a)
            }
            if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") {
                // SAFETY: the CPU supports AVX2 and FMA, checked just above.
                unsafe { avx2_fma(#[inline(always)] |()| $kernel($($arg),*), ()) }
            } else if std::arch::is_x86_feature_detected!("avx2") {
                // SAFETY: the CPU supports AVX2, checked just above.
                unsafe { avx2(#[inline(always)] |()| $kernel($($arg),*), ()) }
            } else {
                $kernel($($arg),*)
            }
        }
        #[cfg(not(target_arch = "x86_64"))]
        {
            $kernel($($arg),*)
        }
    }};
}

#[inline(always)]
fn gelu_slice(src: &[f32], dst: &mut [f32]) {
    for (o, &x) in dst.iter_mut().zip(src) {
        *o = gelu_one(x);
    }
}

/// GELU's derivative: with `s = sigmoid(2u)` (GELU is `x s`) and `a = e^(-2|u|)`,
/// `s (1 - s) = a / (1 + a)^2` on both sides of 0, so
/// `d/dx = s + 2 x u' a / (1 + a)^2`, `u' = sqrt(2/pi) (1 + 3 * 0.044715 x^2)`.
#[inline(always)]
fn gelu_grad_one(x: f32) -> f32 {
    const K: f32 = 0.797_884_6; // sqrt(2 / pi)
    let u = K * x * 0.044_715f32.mul_add(x * x, 1.0);
    let du = K * (3.0 * 0.044_715f32).mul_add(x * x, 1.0);
    let a = exp(-2.0 * u.abs());
    let inv = 1.0 / (1.0 + a);
    let s = if u >= 0.0 { inv } else { a * inv };
    s + 2.0 * x * du * a * inv * inv
}

#[inline(always)]
fn gelu_backward_slice(x: &[f32], grad: &[f32], dst: &mut [f32]) {
    for ((o, &x), &g) in dst.iter_mut().zip(x).zip(grad) {
        *o = g * gelu_grad_one(x);
    }
}

/// Lanes of the hand-split reductions: float reductions are only vectorised when the
/// summation order is spelled out.
const LANES: usize = 8;

#[inline(always)]
fn softmax_row(s: &[f32], o: &mut [f32]) {
    let mut m = [f32::NEG_INFINITY; LANES];
    let mut chunks = s.chunks_exact(LANES);
    for c in &mut chunks {
        for i in 0..LANES {
            m[i] = if c[i] > m[i] { c[i] } else { m[i] };
        }
    }
    let max = chunks.remainder().iter().chain(m.iter()).copied().fold(f32::NEG_INFINITY, f32::max);
    for (o, &x) in o.iter_mut().zip(s) {
        *o = exp(x - max);
    }
    // f64 partial sums: the row's total is as exact as the reference's, whatever its length.
    let mut acc = [0f64; LANES];
    let mut chunks = o.chunks_exact(LANES);
    for c in &mut chunks {
        for i in 0..LANES {
            acc[i] += c[i] as f64;
        }
    }
    let sum: f64 = acc.iter().sum::<f64>() + chunks.remainder().iter().map(|&v| v as f64).sum::<f64>();
    let inv = (1.0 / sum) as f32;
    o.iter_mut().for_each(|v| *v *= inv);
}

#[inline(always)]
fn softmax_rows(src: &[f32], dst: &mut [f32], n: usize) {
    for (o, s) in dst.chunks_exact_mut(n).zip(src.chunks_exact(n)) {
        softmax_row(s, o);
    }
}

pub(crate) fn contiguous_f32<'a>(storage: &'a CpuStorage, layout: &Layout, op: &str) -> Result<&'a [f32]> {
    let CpuStorage::F32(data) = storage else {
        candle_core::bail!("{op}: f32 only")
    };
    match layout.contiguous_offsets() {
        Some((start, end)) => Ok(&data[start..end]),
        None => candle_core::bail!("{op}: input must be contiguous"),
    }
}

struct GeluTanh;

impl CustomOp1 for GeluTanh {
    fn name(&self) -> &'static str {
        "fast-gelu-tanh"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> Result<(CpuStorage, Shape)> {
        let src = contiguous_f32(storage, layout, self.name())?;
        let mut out = vec![0f32; src.len()];
        out.par_chunks_mut(CHUNK).zip(src.par_chunks(CHUNK)).for_each(|(o, s)| simd!(gelu_slice(s, o)));
        Ok((CpuStorage::F32(out), layout.shape().clone()))
    }

    /// `grad_res * GELU'(arg)` in one pass, instead of candle's GELU backward: a cube by
    /// `powf`, libm `tanhf` and eight elementwise ops (~20 % of a training step in perf).
    fn bwd(&self, arg: &Tensor, _res: &Tensor, grad_res: &Tensor) -> Result<Option<Tensor>> {
        Ok(Some(arg.apply_op2_no_bwd(&grad_res.contiguous()?, &GeluTanhGrad)?))
    }
}

/// `(x, grad) -> grad * GELU'(x)`.
struct GeluTanhGrad;

impl CustomOp2 for GeluTanhGrad {
    fn name(&self) -> &'static str {
        "fast-gelu-tanh-grad"
    }

    fn cpu_fwd(&self, x: &CpuStorage, xl: &Layout, g: &CpuStorage, gl: &Layout) -> Result<(CpuStorage, Shape)> {
        let (x, g) = (contiguous_f32(x, xl, self.name())?, contiguous_f32(g, gl, self.name())?);
        if x.len() != g.len() {
            candle_core::bail!("{}: {} inputs against {} gradients", self.name(), x.len(), g.len());
        }
        let mut out = vec![0f32; x.len()];
        out.par_chunks_mut(CHUNK).zip(x.par_chunks(CHUNK).zip(g.par_chunks(CHUNK))).for_each(|(o, (x, g))| simd!(gelu_backward_slice(x, g, o)));
        Ok((CpuStorage::F32(out), xl.shape().clone()))
    }
}

struct SoftmaxLastDim;

impl CustomOp1 for SoftmaxLastDim {
    fn name(&self) -> &'static str {
        "fast-softmax-last-dim"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> Result<(CpuStorage, Shape)> {
        let src = contiguous_f32(storage, layout, self.name())?;
        let n = *layout.shape().dims().last().unwrap_or(&1);
        let mut out = vec![0f32; src.len()];
        let rows_per_task = (CHUNK / n.max(1)).max(1);
        out.par_chunks_mut(rows_per_task * n).zip(src.par_chunks(rows_per_task * n)).for_each(|(o, s)| {
            simd!(softmax_rows(s, o, n))
        });
        Ok((CpuStorage::F32(out), layout.shape().clone()))
    }
}

/// GELU (tanh approximation) of an f32 tensor, differentiable ([`GeluTanh`]'s backward); other
/// devices use candle's.
pub fn gelu_tanh(x: &Tensor) -> Result<Tensor> {
    if !(x.device().is_cpu() && x.dtype() == candle_core::DType::F32) {
        x.gelu()
    } else if x.track_op() {
        x.contiguous()?.apply_op1(GeluTanh)
    } else {
        x.contiguous()?.apply_op1_no_bwd(&GeluTanh)
    }
}

/// Softmax over the last dim of an f32 tensor; other devices fall back to candle's, and
/// tensors that need a gradient to candle's differentiable softmax.
pub fn softmax_last_dim(x: &Tensor) -> Result<Tensor> {
    if x.track_op() {
        candle_nn::ops::softmax(x, candle_core::D::Minus1)
    } else if x.device().is_cpu() && x.dtype() == candle_core::DType::F32 {
        x.contiguous()?.apply_op1_no_bwd(&SoftmaxLastDim)
    } else {
        candle_nn::ops::softmax_last_dim(x)
    }
}

/// Fused scaled-dot-product attention, the CPU path of [`crate::nn::layers::attention`] (same
/// arguments and result). One rayon task per query token; per head: logits against all keys,
/// the additive bias, softmax, and the value sum. Keys and values are stored transposed
/// (`[d, Lk]`), so both sums run along keys, 32 at a time in registers.
pub fn attention(q: &Tensor, k: &Tensor, v: &Tensor, bias: Option<&Tensor>) -> Result<Tensor> {
    let (b, lq, h, d) = q.dims4()?;
    let (_, lk, g, _) = k.dims4()?;
    let qd = q.flatten_all()?.to_vec1::<f32>()?;
    // [b, g, d, lk]: keys and values transposed per kv head.
    let kt = k.permute((0, 2, 3, 1))?.flatten_all()?.to_vec1::<f32>()?;
    let vt = v.permute((0, 2, 3, 1))?.flatten_all()?.to_vec1::<f32>()?;
    let bd = match bias {
        Some(t) => Some(t.flatten_all()?.to_vec1::<f32>()?), // [b, lq, lk]
        None => None,
    };
    let per_batch = g * d * lk;
    let mut out = vec![0f32; b * lq * h * d];
    out.par_chunks_mut(h * d).enumerate().for_each(|(row, o)| {
        let bias_row = bd.as_ref().map(|bias| &bias[row * lk..(row + 1) * lk]);
        let qrow = &qd[row * h * d..(row + 1) * h * d];
        let bi = row / lq;
        let (kt_b, vt_b) = (&kt[bi * per_batch..(bi + 1) * per_batch], &vt[bi * per_batch..(bi + 1) * per_batch]);
        simd!(attend_row(h / g, d, lk, qrow, kt_b, vt_b, bias_row, o));
    });
    Tensor::from_vec(out, (b, lq, h * d), q.device())
}

/// Keys per register block: four 8-lane accumulators, enough to hide the add latency.
const BLOCK: usize = 32;

/// One query token, all heads: `q` `[h, d]`, `kt`/`vt` `[g, d, lk]`, `out` `[h, d]`; query head
/// `n` uses kv head `n / hg`.
#[allow(clippy::too_many_arguments)]
#[inline(always)]
fn attend_row(hg: usize, d: usize, lk: usize, q: &[f32], kt: &[f32], vt: &[f32], bias: Option<&[f32]>, out: &mut [f32]) {
    let mut logits = vec![0f32; lk];
    let mut probs = vec![0f32; lk];
    let full = lk / BLOCK * BLOCK;
    for (n, (qh, oh)) in q.chunks_exact(d).zip(out.chunks_exact_mut(d)).enumerate() {
        let kt_g = &kt[n / hg * d * lk..(n / hg + 1) * d * lk];
        let vt_g = &vt[n / hg * d * lk..(n / hg + 1) * d * lk];
        for j0 in (0..full).step_by(BLOCK) {
            let mut acc = [0f32; BLOCK];
            for (&qv, kr) in qh.iter().zip(kt_g.chunks_exact(lk)) {
                let kr: &[f32; BLOCK] = kr[j0..j0 + BLOCK].try_into().unwrap();
                for t in 0..BLOCK {
                    acc[t] = qv.mul_add(kr[t], acc[t]);
                }
            }
            logits[j0..j0 + BLOCK].copy_from_slice(&acc);
        }
        for (j, l) in logits.iter_mut().enumerate().skip(full) {
            *l = 0.0;
            for (&qv, kr) in qh.iter().zip(kt_g.chunks_exact(lk)) {
                *l = qv.mul_add(kr[j], *l);
            }
        }
        if let Some(bias) = bias {
            for (l, &b) in logits.iter_mut().zip(bias) {
                *l += b;
            }
        }
        softmax_row(&logits, &mut probs);
        for (o, vr) in oh.iter_mut().zip(vt_g.chunks_exact(lk)) {
            let mut acc = [0f32; BLOCK];
            for (p, v) in probs[..full].chunks_exact(BLOCK).zip(vr[..full].chunks_exact(BLOCK)) {
                for t in 0..BLOCK {
                    acc[t] = p[t].mul_add(v[t], acc[t]);
                }
            }
            let tail = probs[full..].iter().zip(&vr[full..]).fold(0f32, |s, (p, v)| p.mul_add(*v, s));
            *o = acc.iter().sum::<f32>() + tail;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    #[test]
    fn exp_is_accurate_over_the_f32_range() {
        let mut worst = 0f64;
        let mut x = -87.0f32;
        while x < 88.0 {
            let want = (x as f64).exp();
            worst = worst.max(((exp(x) as f64 - want) / want).abs());
            x += 0.0137;
        }
        assert!(worst < 2e-7, "max relative error {worst}"); // about 1 ulp
        assert_eq!(exp(-1e30), 0.0);
        assert_eq!(exp(0.0), 1.0);
        assert!(exp(100.0).is_infinite());
    }

    #[test]
    fn gelu_and_softmax_match_candle() {
        let dev = Device::Cpu;
        let x = (Tensor::randn(0f32, 3.0, (7, 301), &dev).unwrap()).contiguous().unwrap();
        let err = (gelu_tanh(&x).unwrap() - x.gelu().unwrap()).unwrap().abs().unwrap().max_all().unwrap();
        assert!(err.to_scalar::<f32>().unwrap() < 1e-6);
        let mut logits = x.to_vec2::<f32>().unwrap();
        logits[3].iter_mut().for_each(|v| *v = crate::nn::layers::BIG_NEG); // a fully masked row
        logits[4][..100].iter_mut().for_each(|v| *v = crate::nn::layers::BIG_NEG);
        let l = Tensor::new(logits, &dev).unwrap();
        let got = softmax_last_dim(&l).unwrap();
        let want = candle_nn::ops::softmax_last_dim(&l).unwrap();
        let err = (got - want).unwrap().abs().unwrap().max_all().unwrap();
        assert!(err.to_scalar::<f32>().unwrap() < 1e-6);
    }
}
