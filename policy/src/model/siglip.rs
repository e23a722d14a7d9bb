//! SigLIP vision tower as PaliGemma uses it (big_vision ViT, learned position embedding,
//! pre-LayerNorm blocks, GELU-tanh MLP, final `post_layernorm`, no pooling head).
//!
//! Own code rather than `candle_transformers::models::siglip`: the patch convolution
//! (kernel = stride) is done as one GEMM over flattened patches straight from NHWC pixels (no
//! im2col, no NCHW transpose), q|k|v are one fused GEMM, and attention shares the kernel in
//! `nn/layers.rs`. Tensor names are the HF/lerobot ones: `embeddings.patch_embedding`,
//! `encoder.layers.{i}.self_attn.q_proj`, ...

use crate::config::VisionConfig;
use crate::nn::layers::{attention, split_last, LayerNorm, Lin};
use candle_core::{Module, Result, Tensor};
use candle_nn::VarBuilder;

fn layer_norm(dim: usize, eps: f64, vb: VarBuilder) -> Result<LayerNorm> {
    LayerNorm::new(dim, eps, vb)
}

/// Patch "convolution" + learned position embedding.
#[derive(Debug, Clone)]
struct Embeddings {
    patch: Lin,
    pos: Tensor,
    patch_size: usize,
}

impl Embeddings {
    fn new(cfg: &VisionConfig, vb: VarBuilder) -> Result<Self> {
        let p = cfg.patch_size;
        let vbp = vb.pp("patch_embedding");
        // Conv weight [out, c, kh, kw] flattened so one row of patch pixels in (c, kh, kw)
        // order multiplies it.
        let w = vbp.get((cfg.width, 3, p, p), "weight")?.reshape((cfg.width, 3 * p * p))?;
        let b = vbp.get(cfg.width, "bias")?;
        let patch = Lin::from_parts(&w, Some(b))?;
        let n = (cfg.image_size / p).pow(2);
        let pos = vb.pp("position_embedding").get((n, cfg.width), "weight")?;
        Ok(Self { patch, pos, patch_size: p })
    }

    /// `images`: `[N, H, W, 3]` in [-1, 1] → `[N, (H/p)*(W/p), width]`.
    fn forward(&self, images: &Tensor) -> Result<Tensor> {
        let (n, h, w, c) = images.dims4()?;
        let p = self.patch_size;
        let (gh, gw) = (h / p, w / p);
        let patches = images
            .reshape((n, gh, p, gw, p, c))?
            .permute((0, 1, 3, 5, 2, 4))? // n, gh, gw, c, kh, kw
            .contiguous()?
            .reshape((n, gh * gw, c * p * p))?;
        self.patch.forward(&patches)?.broadcast_add(&self.pos)
    }
}

#[derive(Debug, Clone)]
struct Attention {
    qkv: Lin,
    out: Lin,
    heads: usize,
    head_dim: usize,
}

impl Attention {
    fn new(cfg: &VisionConfig, vb: VarBuilder) -> Result<Self> {
        let w = cfg.width;
        let qkv = Lin::fused(w, &[w, w, w], true, &[vb.pp("q_proj"), vb.pp("k_proj"), vb.pp("v_proj")])?;
        let out = Lin::new(w, w, true, vb.pp("out_proj"))?;
        Ok(Self { qkv, out, heads: cfg.num_heads, head_dim: w / cfg.num_heads })
    }

    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let (b, t, w) = x.dims3()?;
        let qkv = split_last(&self.qkv.forward(x)?, &[w, w, w])?;
        let shape = (b, t, self.heads, self.head_dim);
        let q = (qkv[0].contiguous()? * (self.head_dim as f64).powf(-0.5))?.reshape(shape)?;
        let k = qkv[1].contiguous()?.reshape(shape)?;
        let v = qkv[2].contiguous()?.reshape(shape)?;
        self.out.forward(&attention(&q, &k, &v, None)?)
    }
}

#[derive(Debug, Clone)]
struct EncoderLayer {
    layer_norm1: LayerNorm,
    self_attn: Attention,
    layer_norm2: LayerNorm,
    fc1: Lin,
    fc2: Lin,
}

impl EncoderLayer {
    fn new(cfg: &VisionConfig, vb: VarBuilder) -> Result<Self> {
        let eps = cfg.layer_norm_eps;
        Ok(Self {
            layer_norm1: layer_norm(cfg.width, eps, vb.pp("layer_norm1"))?,
            self_attn: Attention::new(cfg, vb.pp("self_attn"))?,
            layer_norm2: layer_norm(cfg.width, eps, vb.pp("layer_norm2"))?,
            fc1: Lin::new(cfg.width, cfg.mlp_dim, true, vb.pp("mlp").pp("fc1"))?,
            fc2: Lin::new(cfg.mlp_dim, cfg.width, true, vb.pp("mlp").pp("fc2"))?,
        })
    }

    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let x = (x + self.self_attn.forward(&self.layer_norm1.forward(x)?)?)?;
        let h = crate::nn::fastmath::gelu_tanh(&self.fc1.forward(&self.layer_norm2.forward(&x)?)?)?; // tanh approximation
        x + self.fc2.forward(&h)?
    }
}

/// `vision_tower.vision_model`: images `[N, H, W, 3]` → tokens `[N, patches, width]`.
#[derive(Debug, Clone)]
pub struct VisionModel {
    embeddings: Embeddings,
    layers: Vec<EncoderLayer>,
    post_layernorm: LayerNorm,
}

impl VisionModel {
    pub fn new(cfg: &VisionConfig, vb: VarBuilder) -> Result<Self> {
        let embeddings = Embeddings::new(cfg, vb.pp("embeddings"))?;
        let vbl = vb.pp("encoder").pp("layers");
        let layers = (0..cfg.depth).map(|i| EncoderLayer::new(cfg, vbl.pp(i))).collect::<Result<_>>()?;
        let post_layernorm = layer_norm(cfg.width, cfg.layer_norm_eps, vb.pp("post_layernorm"))?;
        Ok(Self { embeddings, layers, post_layernorm })
    }
}

impl Module for VisionModel {
    fn forward(&self, images: &Tensor) -> Result<Tensor> {
        let mut x = self.embeddings.forward(images)?;
        for layer in &self.layers {
            x = layer.forward(&x)?;
        }
        self.post_layernorm.forward(&x)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device};
    use candle_nn::VarMap;

    #[test]
    fn tiny_tower_maps_images_to_patch_tokens() {
        let cfg = VisionConfig {
            width: 8,
            depth: 2,
            num_heads: 2,
            mlp_dim: 16,
            patch_size: 4,
            image_size: 16,
            layer_norm_eps: 1e-6,
        };
        let dev = Device::Cpu;
        let vm = VarMap::new();
        let vb = VarBuilder::from_varmap(&vm, DType::F32, &dev);
        let model = VisionModel::new(&cfg, vb).unwrap();
        let names: Vec<String> = vm.data().lock().unwrap().keys().cloned().collect();
        assert!(names.contains(&"encoder.layers.1.self_attn.q_proj.weight".to_string()));
        assert!(names.contains(&"embeddings.position_embedding.weight".to_string()));
        let x = Tensor::randn(0f32, 1., (3, 16, 16, 3), &dev).unwrap();
        let y = model.forward(&x).unwrap();
        assert_eq!(y.dims(), &[3, 16, 8]);
    }

    #[test]
    fn patch_embedding_equals_a_strided_convolution() {
        let dev = Device::Cpu;
        let (p, width) = (4, 5);
        let w = Tensor::randn(0f32, 1., (width, 3, p, p), &dev).unwrap();
        let b = Tensor::randn(0f32, 1., width, &dev).unwrap();
        let mut map = std::collections::HashMap::new();
        map.insert("patch_embedding.weight".to_string(), w.clone());
        map.insert("patch_embedding.bias".to_string(), b.clone());
        map.insert("position_embedding.weight".to_string(), Tensor::zeros((4, width), DType::F32, &dev).unwrap());
        let cfg = VisionConfig { width, depth: 0, num_heads: 1, mlp_dim: 1, patch_size: p, image_size: 8, layer_norm_eps: 1e-6 };
        let emb = Embeddings::new(&cfg, VarBuilder::from_tensors(map, DType::F32, &dev)).unwrap();
        let img = Tensor::randn(0f32, 1., (2, 8, 8, 3), &dev).unwrap();
        let got = emb.forward(&img).unwrap();
        let conv = img.permute((0, 3, 1, 2)).unwrap().contiguous().unwrap()
            .conv2d(&w, 0, p, 1, 1).unwrap()
            .broadcast_add(&b.reshape((1, width, 1, 1)).unwrap()).unwrap()
            .flatten_from(2).unwrap().transpose(1, 2).unwrap();
        let err = (got - conv).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
        assert!(err < 1e-4, "{err}");
    }
}
