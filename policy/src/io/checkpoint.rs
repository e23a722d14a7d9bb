//! Loading pi0 weights from safetensors, whatever the naming layout.
//!
//! Every tensor name is mapped to one canonical layout (openpi's PyTorch conversion, no
//! prefix), so the model code has one set of `vb.pp` names:
//! * lerobot: leading `model.` stripped;
//! * old lerobot (transformers 4.48): `paligemma.language_model.model.` →
//!   `paligemma.model.language_model.`, `paligemma.{vision_tower,multi_modal_projector}` →
//!   `paligemma.model.…`;
//! * tied embeddings: `language_model.embed_tokens.weight` falls back to
//!   `paligemma.lm_head.weight`; the action expert's unused `lm_head` is dropped;
//! * bf16/f16 tensors are promoted to f32 (all compute is f32 on CPU), one tensor at a time:
//!   the file is read tensor by tensor, never held whole beside its f32 copy;
//! * a tensor is handed over, not copied, when the model takes it, so the model's fused and
//!   transposed weights replace the loaded ones instead of living beside them.
//!
//! Peak memory of a load is therefore the f32 model plus about one layer. Lookups go through
//! [`Weights`], a `SimpleBackend` whose errors name the tensor with the expected and found shape.

use candle_core::{DType, Device, Shape, Tensor};
use candle_nn::var_builder::SimpleBackend;
use candle_nn::VarBuilder;
use std::collections::HashMap;
use std::io::{Read, Seek, SeekFrom};
use std::path::{Path, PathBuf};
use std::sync::Mutex;

const PG: &str = "paligemma_with_expert.paligemma.";
const LM_EMBED: &str = "paligemma_with_expert.paligemma.model.language_model.embed_tokens.weight";
const LM_HEAD: &str = "paligemma_with_expert.paligemma.lm_head.weight";
const EXPERT_LM_HEAD: &str = "paligemma_with_expert.gemma_expert.lm_head.weight";

/// Maps a checkpoint name to the canonical one; `None` for tensors pi0 never reads.
pub fn canonical_name(raw: &str) -> Option<String> {
    // lerobot 0.3 kept its normalisation buffers among the weights (read by `layout`).
    if ["normalize_inputs.", "normalize_targets.", "unnormalize_outputs."].iter().any(|p| raw.starts_with(p)) {
        return None;
    }
    let name = raw.strip_prefix("model.").unwrap_or(raw);
    let name = if let Some(rest) = name.strip_prefix(PG) {
        let rest = if let Some(r) = rest.strip_prefix("language_model.model.") {
            format!("model.language_model.{r}")
        } else if let Some(r) = rest.strip_prefix("language_model.lm_head.") {
            format!("lm_head.{r}")
        } else if rest.starts_with("vision_tower.") || rest.starts_with("multi_modal_projector.") {
            format!("model.{rest}")
        } else {
            rest.to_string()
        };
        format!("{PG}{rest}")
    } else {
        name.to_string()
    };
    (name != EXPERT_LM_HEAD).then_some(name)
}

/// A training checkpoint's optimiser state (AdamW moments and step), beside its weights.
pub const TRAIN_STATE_FILE: &str = "train_state.safetensors";

/// The `*.safetensors` files of a checkpoint directory, sorted (sharded checkpoints); golden
/// input/output files (`*_io.safetensors`) and a training checkpoint's optimiser state are not
/// weights and are skipped.
pub fn safetensors_files(dir: &Path) -> anyhow::Result<Vec<PathBuf>> {
    let mut files: Vec<PathBuf> = std::fs::read_dir(dir)
        .map_err(|e| anyhow::anyhow!("reading checkpoint dir {}: {e}", dir.display()))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|x| x == "safetensors"))
        .filter(|p| !p.to_string_lossy().ends_with("_io.safetensors"))
        .filter(|p| p.file_name().is_some_and(|n| n != TRAIN_STATE_FILE))
        .collect();
    files.sort();
    anyhow::ensure!(!files.is_empty(), "no *.safetensors file in {}", dir.display());
    Ok(files)
}

/// Canonically named f32 tensors of a checkpoint.
#[derive(Debug, Default)]
pub struct Weights {
    /// Taken out as the model reads them (see the module doc).
    tensors: Mutex<HashMap<String, Tensor>>,
}

fn dtype_of(name: &str, dtype: &str, path: &Path) -> anyhow::Result<DType> {
    Ok(match dtype {
        "F32" => DType::F32,
        "BF16" => DType::BF16,
        "F16" => DType::F16,
        "F64" => DType::F64,
        other => anyhow::bail!("tensor `{name}` in {} is {other}, not floating-point weights", path.display()),
    })
}

/// One tensor of an open safetensors file as f32, read through `buf` (reused across calls).
pub fn read_f32(file: &mut std::fs::File, name: &str, info: &crate::io::layout::TensorInfo, buf: &mut Vec<u8>, dev: &Device) -> anyhow::Result<Tensor> {
    let dtype = dtype_of(name, &info.dtype, &info.file)?;
    buf.resize(info.byte_len, 0);
    file.seek(SeekFrom::Start(info.file_offset))?;
    file.read_exact(buf).map_err(|e| anyhow::anyhow!("reading `{name}` from {}: {e}", info.file.display()))?;
    let t = Tensor::from_raw_buffer(buf, dtype, &info.shape, dev)?;
    Ok(if dtype == DType::F32 { t } else { t.to_dtype(DType::F32)? })
}

impl Weights {
    /// Loads the given safetensors files, tensor by tensor (each read, made f32, its bytes
    /// dropped), skipping what pi0 never reads. A name twice is refused.
    pub fn load(files: &[PathBuf], dev: &Device) -> anyhow::Result<Self> {
        let mut tensors = HashMap::new();
        let mut buf = Vec::new();
        for f in files {
            let header = crate::io::layout::read_header(f)?;
            let mut entries: Vec<_> = header.into_iter().filter_map(|(name, info)| canonical_name(&name).map(|c| (name, c, info))).collect();
            entries.sort_by_key(|(_, _, info)| info.file_offset);
            let mut file = std::fs::File::open(f).map_err(|e| anyhow::anyhow!("reading {}: {e}", f.display()))?;
            for (name, canon, info) in entries {
                let t = read_f32(&mut file, &name, &info, &mut buf, dev)?;
                if tensors.insert(canon.clone(), t).is_some() {
                    anyhow::bail!("checkpoint holds `{canon}` twice (under two name layouts, or in two files)");
                }
            }
        }
        Ok(Self::tie_embedding(tensors))
    }

    /// The embedding falls back to the tied lm_head; the lm_head itself is not read.
    fn tie_embedding(mut tensors: HashMap<String, Tensor>) -> Self {
        if !tensors.contains_key(LM_EMBED) {
            if let Some(head) = tensors.get(LM_HEAD).cloned() {
                tensors.insert(LM_EMBED.to_string(), head);
            }
        }
        tensors.remove(LM_HEAD);
        Self { tensors: Mutex::new(tensors) }
    }

    /// Applies the name mapping, the tied-embedding fallback and f32 promotion.
    pub fn from_raw(raw: HashMap<String, Tensor>) -> anyhow::Result<Self> {
        let mut tensors = HashMap::with_capacity(raw.len());
        for (name, t) in raw {
            let Some(canon) = canonical_name(&name) else { continue };
            let t = if t.dtype() == DType::F32 { t } else { t.to_dtype(DType::F32)? };
            if let Some(_prev) = tensors.insert(canon.clone(), t) {
                anyhow::bail!("checkpoint holds `{canon}` twice (under two name layouts?)");
            }
        }
        Ok(Self::tie_embedding(tensors))
    }

    pub fn len(&self) -> usize {
        self.tensors.lock().expect("weights lock").len()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The canonically named tensors.
    pub fn into_tensors(self) -> HashMap<String, Tensor> {
        self.tensors.into_inner().expect("weights lock")
    }

    pub fn into_var_builder(self, dev: &Device) -> VarBuilder<'static> {
        self.into_var_builder_as(dev, DType::F32)
    }

    /// A model in another dtype (f64: the golden check's reference for our own rounding).
    pub fn into_var_builder_as(self, dev: &Device, dtype: DType) -> VarBuilder<'static> {
        VarBuilder::from_backend(Box::new(self), dtype, dev.clone())
    }
}

impl SimpleBackend for Weights {
    fn get(&self, s: Shape, name: &str, _h: candle_nn::Init, dtype: DType, dev: &Device) -> candle_core::Result<Tensor> {
        let t = self.get_unchecked(name, dtype, dev).map_err(|_| {
            candle_core::Error::Msg(format!("checkpoint tensor `{name}` is missing (expected shape {:?})", s.dims()))
        })?;
        if t.shape() != &s {
            return Err(candle_core::Error::Msg(format!(
                "checkpoint tensor `{name}` has shape {:?}, expected {:?}",
                t.dims(),
                s.dims()
            )));
        }
        Ok(t)
    }

    /// Hands the tensor over (the model reads each once): a second read of a name fails as
    /// missing, which the tests would show.
    fn get_unchecked(&self, name: &str, dtype: DType, dev: &Device) -> candle_core::Result<Tensor> {
        match self.tensors.lock().expect("weights lock").remove(name) {
            Some(t) => t.to_dtype(dtype)?.to_device(dev),
            None => Err(candle_core::Error::Msg(format!("checkpoint tensor `{name}` is missing"))),
        }
    }

    fn contains_tensor(&self, name: &str) -> bool {
        self.tensors.lock().expect("weights lock").contains_key(name)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn weights_files_skip_golden_io_and_optimiser_state() {
        let dir = std::env::temp_dir().join(format!("gpe-ckpt-files-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        for f in ["model-00002.safetensors", "model-00001.safetensors", TRAIN_STATE_FILE, "pi0_io.safetensors", "config.json"] {
            std::fs::write(dir.join(f), b"").unwrap();
        }
        let names: Vec<String> = safetensors_files(&dir).unwrap().iter().map(|p| p.file_name().unwrap().to_string_lossy().into_owned()).collect();
        std::fs::remove_dir_all(&dir).unwrap();
        assert_eq!(names, ["model-00001.safetensors", "model-00002.safetensors"]);
    }

    #[test]
    fn all_layouts_map_to_the_canonical_names() {
        let canon = "paligemma_with_expert.paligemma.model.language_model.layers.0.mlp.up_proj.weight";
        assert_eq!(canonical_name(canon).unwrap(), canon);
        assert_eq!(canonical_name(&format!("model.{canon}")).unwrap(), canon);
        let old = "model.paligemma_with_expert.paligemma.language_model.model.layers.0.mlp.up_proj.weight";
        assert_eq!(canonical_name(old).unwrap(), canon);
        let v = "paligemma_with_expert.paligemma.vision_tower.vision_model.post_layernorm.bias";
        assert_eq!(canonical_name(v).unwrap(), "paligemma_with_expert.paligemma.model.vision_tower.vision_model.post_layernorm.bias");
        assert_eq!(canonical_name("model.state_proj.weight").unwrap(), "state_proj.weight");
        assert!(canonical_name("model.paligemma_with_expert.gemma_expert.lm_head.weight").is_none());
        assert_eq!(canonical_name("paligemma_with_expert.paligemma.language_model.lm_head.weight").unwrap(), LM_HEAD);
    }

    #[test]
    fn tied_embedding_falls_back_to_lm_head_and_bf16_is_promoted() {
        let dev = Device::Cpu;
        let head = Tensor::arange(0f32, 6., &dev).unwrap().reshape((3, 2)).unwrap();
        let mut raw = HashMap::new();
        raw.insert(format!("model.{LM_HEAD}"), head.to_dtype(DType::BF16).unwrap());
        let w = Weights::from_raw(raw.clone()).unwrap();
        let vb = w.into_var_builder(&dev);
        let got = vb.get((3, 2), LM_EMBED).unwrap();
        assert_eq!(got.dtype(), DType::F32);
        assert_eq!(got.to_vec2::<f32>().unwrap(), head.to_vec2::<f32>().unwrap());
        // Handed over: read once.
        assert!(vb.get((3, 2), LM_EMBED).unwrap_err().to_string().contains("is missing"));
        let vb = Weights::from_raw(raw).unwrap().into_var_builder(&dev);
        let err = vb.get((2, 3), LM_EMBED).unwrap_err().to_string();
        assert!(err.contains(LM_EMBED) && err.contains("[3, 2]") && err.contains("[2, 3]"), "{err}");
        let err = vb.get(4, "state_proj.bias").unwrap_err().to_string();
        assert!(err.contains("`state_proj.bias` is missing"), "{err}");
    }
}
