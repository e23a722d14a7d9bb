//! pi0 model dimensions, read from the `config.json` that sits next to the weights.
//!
//! The JSON format is the one of `shared/golden/pi0_tiny/config.json` (sections `vision`,
//! `paligemma_lm`, `action_expert` plus the pi0 head sizes); unknown keys are ignored so the
//! golden file's provenance fields do not break loading. [`Config::pi0_paper`] gives the
//! paper-scale dims (So400m/14 + gemma_2b + gemma_300m) and [`Config::flops_per_chunk`] the
//! cost of one action chunk.

use serde::{Deserialize, Serialize};
use std::path::Path;

/// SigLIP vision tower (big_vision ViT, no pooling head).
#[derive(Debug, Clone, Deserialize, PartialEq)]
pub struct VisionConfig {
    pub width: usize,
    pub depth: usize,
    pub num_heads: usize,
    pub mlp_dim: usize,
    pub patch_size: usize,
    pub image_size: usize,
    #[serde(default = "default_eps")]
    pub layer_norm_eps: f64,
}

/// One Gemma stack (the PaliGemma LM or the action expert).
#[derive(Debug, Clone, Deserialize, PartialEq)]
pub struct GemmaConfig {
    pub width: usize,
    pub depth: usize,
    pub mlp_dim: usize,
    pub num_heads: usize,
    pub num_kv_heads: usize,
    pub head_dim: usize,
    /// Only the PaliGemma LM has an embedding table.
    #[serde(default)]
    pub vocab_size: usize,
    #[serde(default = "default_eps")]
    pub rms_norm_eps: f64,
    #[serde(default = "default_rope")]
    pub rope_max_wavelength: f64,
}

#[derive(Debug, Clone, Deserialize, PartialEq)]
pub struct TimePosembConfig {
    #[serde(default = "default_min_period")]
    pub min_period: f64,
    #[serde(default = "default_max_period")]
    pub max_period: f64,
    /// The arithmetic of the periods: a checkpoint evaluates with the one it was trained with.
    #[serde(default)]
    pub periods: PeriodArithmetic,
}

/// How `period = min * (max/min)^linspace(0, 1, n)` is rounded. One ulp of a frequency near
/// 1570 rad per unit time moves `sin(t w)` by ~1e-4, so the variants differ visibly.
#[derive(Debug, Clone, Copy, Default, Deserialize, Serialize, PartialEq, Eq)]
#[serde(rename_all = "kebab-case")]
pub enum PeriodArithmetic {
    /// JAX on CPU (openpi's checkpoints, the golden sets): linspace as `i * (1/(n-1))` in
    /// float32 (XLA turns linspace's division by the constant n-1 into that product), float32 pow.
    #[default]
    Jax,
    /// `i / (n-1)` in float32, float32 pow: this harness from 894f8aa until the JAX form was
    /// found; the three-seed GeoPredict-small default was trained with it.
    F32Div,
    /// `i * (1/(n-1))` in float32, the pow in f64: this harness before 894f8aa; the one-seed
    /// GeoPredict-small was trained with it.
    F64,
}

impl Default for TimePosembConfig {
    fn default() -> Self {
        Self { min_period: default_min_period(), max_period: default_max_period(), periods: PeriodArithmetic::Jax }
    }
}

#[derive(Debug, Clone, Deserialize, PartialEq)]
pub struct Config {
    pub vision: VisionConfig,
    pub paligemma_lm: GemmaConfig,
    pub action_expert: GemmaConfig,
    #[serde(default = "default_action_dim")]
    pub action_dim: usize,
    #[serde(default = "default_horizon")]
    pub action_horizon: usize,
    #[serde(default = "default_max_token_len")]
    pub max_token_len: usize,
    #[serde(default = "default_steps")]
    pub num_denoising_steps: usize,
    #[serde(default)]
    pub time_posemb: TimePosembConfig,
    #[serde(default = "default_image_keys")]
    pub image_keys: Vec<String>,
    /// GeoPredict's extra tokens and heads; absent: plain pi0.
    #[serde(default)]
    pub geopredict: Option<GeoConfig>,
}

/// GeoPredict (paper Sec. 3): history track tokens, future track queries, spatial queries and
/// the training-only voxel decoder. Lengths in metres, world frame.
#[derive(Debug, Clone, Deserialize, Serialize, PartialEq)]
pub struct GeoConfig {
    /// K tracked keypoints (LIBERO: 7 arm joints + end effector).
    #[serde(default = "default_keypoints")]
    pub num_keypoints: usize,
    /// Past positions per keypoint the track encoder reads, oldest first.
    #[serde(default = "default_history_len")]
    pub history_len: usize,
    /// Hidden width of the track encoder's point MLP and the track decoder.
    #[serde(default = "default_track_hidden")]
    pub track_hidden: usize,
    /// Lower corner of the workspace box.
    #[serde(default = "default_workspace_min")]
    pub workspace_min: [f32; 3],
    /// Workspace extent (paper: 1.6 x 1.6 x 1.0 m).
    #[serde(default = "default_workspace_size")]
    pub workspace_size: [f32; 3],
    /// Fine voxel edge v (paper: 0.04 m).
    #[serde(default = "default_voxel")]
    pub voxel_size: f32,
    /// Coarse grid = fine grid / downsample per axis (paper: 4; a power of two).
    #[serde(default = "default_downsample")]
    pub downsample: usize,
    /// C': voxel feature width of the decoder (paper: 256).
    #[serde(default = "default_decoder_dim")]
    pub decoder_dim: usize,
    /// N_G: Gaussians per fine voxel (paper: 4).
    #[serde(default = "default_gaussians_per_voxel")]
    pub gaussians_per_voxel: usize,
    /// N_G': extra Gaussians per voxel holding a predicted keypoint (paper: 64).
    #[serde(default = "default_refine_gaussians")]
    pub refine_gaussians: usize,
    #[serde(default)]
    pub loss_weights: LossWeights,
    /// Ablations (paper Table 3): the history track tokens (block 2) ...
    #[serde(default = "default_true")]
    pub history: bool,
    /// ... the future track queries and L_track ...
    #[serde(default = "default_true")]
    pub future_tracks: bool,
    /// ... and which Gaussians L_depth renders: none (no spatial queries, no voxel decoder),
    /// `init` (G^init) or `total` (G^init plus the refinement around predicted keypoints;
    /// needs the future tracks).
    #[serde(default)]
    pub depth: DepthSource,
}

/// What GeoPredict's depth loss renders (paper Table 3's last two columns).
#[derive(Debug, Clone, Copy, Default, Deserialize, Serialize, PartialEq, Eq)]
#[serde(rename_all = "snake_case")]
pub enum DepthSource {
    None,
    Init,
    #[default]
    Total,
}

fn default_true() -> bool {
    true
}

/// lambda_1..3 of L_total (paper: all 1.0).
#[derive(Debug, Clone, Copy, Deserialize, Serialize, PartialEq)]
pub struct LossWeights {
    pub action: f32,
    pub track: f32,
    pub depth: f32,
}

impl Default for LossWeights {
    fn default() -> Self {
        Self { action: 1.0, track: 1.0, depth: 1.0 }
    }
}

fn default_keypoints() -> usize {
    8
}
fn default_history_len() -> usize {
    16
}
fn default_track_hidden() -> usize {
    256
}
fn default_workspace_min() -> [f32; 3] {
    // LIBERO world frame: table top at z ~ 0.9 m, robot base at x ~ -0.66 m.
    [-0.8, -0.8, 0.8]
}
fn default_workspace_size() -> [f32; 3] {
    [1.6, 1.6, 1.0]
}
fn default_voxel() -> f32 {
    0.04
}
fn default_downsample() -> usize {
    4
}
fn default_decoder_dim() -> usize {
    256
}
fn default_gaussians_per_voxel() -> usize {
    4
}
fn default_refine_gaussians() -> usize {
    64
}

impl GeoConfig {
    /// The paper's LIBERO/RoboCasa settings (Implementation Details).
    pub fn paper() -> Self {
        serde_json::from_str("{}").expect("defaults")
    }

    /// Fine voxels per axis: workspace / v, rounded (paper: 40 x 40 x 25).
    pub fn fine_dims(&self) -> [usize; 3] {
        self.workspace_size.map(|s| (s / self.voxel_size).round() as usize)
    }

    /// Coarse grid per axis, `ceil(fine / downsample)` (paper: 10 x 10 x 7). Where the fine
    /// count does not divide (paper z: 25 / 4), the decoder upsamples to `coarse * downsample`
    /// (28) and keeps the lowest `fine` layers (25): the coarse grid covers 1.12 m in z and
    /// the top 0.12 m it decodes is cropped, so Gaussians cover exactly the workspace.
    pub fn coarse_dims(&self) -> [usize; 3] {
        self.fine_dims().map(|f| f.div_ceil(self.downsample))
    }

    pub fn num_spatial_tokens(&self) -> usize {
        self.coarse_dims().iter().product()
    }

    pub fn num_fine_voxels(&self) -> usize {
        self.fine_dims().iter().product()
    }

    /// Tokens GeoPredict adds to the prefix: K history + K future track + spatial queries.
    pub fn extra_tokens(&self) -> usize {
        self.history_tokens() + self.future_tokens() + self.spatial_tokens()
    }

    /// Tokens in the prefix per block: history (block 2), future track queries and spatial
    /// queries (block 3); 0 where an ablation turns the part off.
    pub fn history_tokens(&self) -> usize {
        if self.history { self.num_keypoints } else { 0 }
    }
    pub fn future_tokens(&self) -> usize {
        if self.future_tracks { self.num_keypoints } else { 0 }
    }
    pub fn spatial_tokens(&self) -> usize {
        if self.depth == DepthSource::None { 0 } else { self.num_spatial_tokens() }
    }

    pub fn validate(&self) -> anyhow::Result<()> {
        anyhow::ensure!(self.num_keypoints > 0 && self.history_len > 0, "geopredict: num_keypoints and history_len must be > 0");
        anyhow::ensure!(self.voxel_size > 0.0, "geopredict: voxel_size must be > 0");
        anyhow::ensure!(self.downsample.is_power_of_two(), "geopredict: downsample must be a power of two (the decoder upsamples by 2 per stage)");
        anyhow::ensure!(self.fine_dims().iter().all(|&f| f > 0), "geopredict: workspace smaller than one voxel");
        anyhow::ensure!(
            self.depth != DepthSource::Total || self.future_tracks,
            "geopredict: depth = \"total\" refines around predicted keypoints and needs future_tracks = true (use depth = \"init\")"
        );
        anyhow::ensure!(self.extra_tokens() > 0, "geopredict: history, future_tracks and depth are all off; drop the geopredict section for plain pi0");
        Ok(())
    }
}

fn default_eps() -> f64 {
    1e-6
}
fn default_rope() -> f64 {
    10_000.0
}
fn default_min_period() -> f64 {
    4e-3
}
fn default_max_period() -> f64 {
    4.0
}
fn default_action_dim() -> usize {
    32
}
fn default_horizon() -> usize {
    50
}
fn default_max_token_len() -> usize {
    48
}
fn default_steps() -> usize {
    10
}
fn default_image_keys() -> Vec<String> {
    ["base_0_rgb", "left_wrist_0_rgb", "right_wrist_0_rgb"].iter().map(|s| s.to_string()).collect()
}

impl Config {
    pub fn from_file(path: &Path) -> anyhow::Result<Self> {
        let text = std::fs::read_to_string(path)
            .map_err(|e| anyhow::anyhow!("reading {}: {e}", path.display()))?;
        let cfg: Config = serde_json::from_str(&text)
            .map_err(|e| anyhow::anyhow!("parsing {}: {e}", path.display()))?;
        cfg.validate()?;
        Ok(cfg)
    }

    /// The joint attention needs both experts to agree on the head layout.
    pub fn validate(&self) -> anyhow::Result<()> {
        let (lm, ex) = (&self.paligemma_lm, &self.action_expert);
        anyhow::ensure!(
            lm.num_heads == ex.num_heads && lm.num_kv_heads == ex.num_kv_heads && lm.head_dim == ex.head_dim,
            "PaliGemma LM and action expert must share heads/kv_heads/head_dim"
        );
        anyhow::ensure!(lm.num_heads % lm.num_kv_heads == 0, "num_heads must be a multiple of num_kv_heads");
        anyhow::ensure!(self.vision.width.is_multiple_of(self.vision.num_heads), "vision width not divisible by heads");
        anyhow::ensure!(self.vision.image_size.is_multiple_of(self.vision.patch_size), "image_size % patch_size != 0");
        anyhow::ensure!(self.action_expert.width.is_multiple_of(2), "time embedding needs an even expert width");
        anyhow::ensure!(lm.vocab_size > 0, "paligemma_lm.vocab_size missing");
        if let Some(geo) = &self.geopredict {
            geo.validate()?;
            anyhow::ensure!(lm.width.is_multiple_of(2), "geopredict: sinusoidal encodings need an even LM width");
        }
        Ok(())
    }

    pub fn num_patches(&self) -> usize {
        (self.vision.image_size / self.vision.patch_size).pow(2)
    }

    /// Tokens of the LM stream: image patches, text, and GeoPredict's extra tokens.
    pub fn prefix_len(&self) -> usize {
        self.image_keys.len() * self.num_patches() + self.max_token_len + self.geopredict.as_ref().map_or(0, |g| g.extra_tokens())
    }

    pub fn suffix_len(&self) -> usize {
        1 + self.action_horizon
    }

    /// openpi pi0 at paper scale: SigLIP So400m/14 @224, gemma_2b, gemma_300m.
    pub fn pi0_paper() -> Self {
        let gemma = |width, depth, mlp_dim, vocab_size| GemmaConfig {
            width,
            depth,
            mlp_dim,
            num_heads: 8,
            num_kv_heads: 1,
            head_dim: 256,
            vocab_size,
            rms_norm_eps: 1e-6,
            rope_max_wavelength: 10_000.0,
        };
        Config {
            vision: VisionConfig {
                width: 1152,
                depth: 27,
                num_heads: 16,
                mlp_dim: 4304,
                patch_size: 14,
                image_size: 224,
                layer_norm_eps: 1e-6,
            },
            paligemma_lm: gemma(2048, 18, 16384, 257_152),
            action_expert: gemma(1024, 18, 4096, 0),
            action_dim: 32,
            action_horizon: 50,
            max_token_len: 48,
            num_denoising_steps: 10,
            time_posemb: TimePosembConfig::default(),
            image_keys: default_image_keys(),
            geopredict: None,
        }
    }

    /// Floating-point operations (2 per multiply-add) of one action chunk at batch 1:
    /// vision towers + projector, the prefix pass (LM stream, with GeoPredict's tokens when
    /// configured, plus the state token through the expert), and the expert denoising steps
    /// (H action tokens attending the cache). Norms, softmax and RoPE are ignored.
    pub fn flops_per_chunk(&self) -> FlopCount {
        let v = &self.vision;
        let p = self.num_patches() as f64;
        let cams = self.image_keys.len() as f64;
        let vw = v.width as f64;
        let patch_in = (3 * v.patch_size * v.patch_size) as f64;
        let vision_layer = 4.0 * vw * vw + 2.0 * vw * v.mlp_dim as f64 + 2.0 * p * vw;
        let vision_macs = cams * p * (patch_in * vw + v.depth as f64 * vision_layer)
            + cams * p * vw * self.paligemma_lm.width as f64;

        let gemma_layer = |g: &GemmaConfig, keys: f64| {
            let (w, h, kv, d) = (g.width as f64, g.num_heads as f64, g.num_kv_heads as f64, g.head_dim as f64);
            let proj = w * h * d * 2.0 + 2.0 * w * kv * d;
            let mlp = 3.0 * w * g.mlp_dim as f64;
            let attn = 2.0 * keys * h * d;
            proj + mlp + attn
        };
        let prefix = self.prefix_len() as f64;
        let lm = &self.paligemma_lm;
        let ex = &self.action_expert;
        let ew = ex.width as f64;
        let ad = self.action_dim as f64;
        let state_macs = ad * ew + ex.depth as f64 * gemma_layer(ex, prefix + 1.0);
        let prefix_macs = prefix * lm.depth as f64 * gemma_layer(lm, prefix) + state_macs;

        let h = self.action_horizon as f64;
        let heads = h * ad * ew + h * (2.0 * ew * ew + ew * ew + ew * ad);
        let step_macs = h * ex.depth as f64 * gemma_layer(ex, prefix + 1.0 + h) + heads;
        let expert_macs = self.num_denoising_steps as f64 * step_macs;
        FlopCount { vision: 2.0 * vision_macs, prefix: 2.0 * prefix_macs, expert: 2.0 * expert_macs }
    }
}

/// FLOPs of one action chunk, by stage.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FlopCount {
    /// SigLIP on every camera plus the projector.
    pub vision: f64,
    /// PaliGemma LM over the prefix (filling the KV cache).
    pub prefix: f64,
    /// All denoising steps of the action expert.
    pub expert: f64,
}

impl FlopCount {
    pub fn total(&self) -> f64 {
        self.vision + self.prefix + self.expert
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn paper_config_costs_about_4_4_tflop_per_chunk() {
        let f = Config::pi0_paper().flops_per_chunk();
        // pi0.md: SigLIP 0.66, LM prefix 3.33, expert 10 steps 0.38, ~4.4 TFLOP in all.
        assert!((f.vision / 1e12 - 0.66).abs() < 0.02, "vision {}", f.vision / 1e12);
        assert!((f.prefix / 1e12 - 3.33).abs() < 0.03, "prefix {}", f.prefix / 1e12);
        assert!((f.expert / 1e12 - 0.38).abs() < 0.02, "expert {}", f.expert / 1e12);
        assert!((f.total() / 1e12 - 4.4).abs() < 0.1, "total {}", f.total() / 1e12);
    }

    #[test]
    fn golden_config_parses_with_tiny_dims() {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../shared/golden/pi0_tiny");
        let cfg = Config::from_file(&dir.join("config.json")).unwrap();
        assert_eq!(cfg.vision.width, 192);
        assert_eq!(cfg.paligemma_lm.vocab_size, 1024);
        assert_eq!(cfg.prefix_len(), 816);
        assert_eq!(cfg.suffix_len(), 51);
        assert!(cfg.flops_per_chunk().total() < Config::pi0_paper().flops_per_chunk().total() / 100.0);
    }

    #[test]
    fn paper_geopredict_grid_is_40x40x25_fine_and_10x10x7_coarse() {
        let g = GeoConfig::paper();
        assert_eq!(g.fine_dims(), [40, 40, 25]);
        assert_eq!(g.coarse_dims(), [10, 10, 7]);
        assert_eq!(g.num_fine_voxels() * g.gaussians_per_voxel, 160_000);
        assert_eq!(g.extra_tokens(), 16 + 700);
        g.validate().unwrap();
    }

    #[test]
    fn geopredict_tokens_lengthen_the_prefix_and_its_cost() {
        let pi0 = Config::pi0_paper();
        let geo = Config { geopredict: Some(GeoConfig::paper()), ..pi0.clone() };
        assert_eq!(geo.prefix_len(), pi0.prefix_len() + 716);
        let (a, b) = (pi0.flops_per_chunk(), geo.flops_per_chunk());
        assert_eq!(a.vision, b.vision);
        assert!(b.prefix > 1.8 * a.prefix && b.expert > a.expert, "{a:?} vs {b:?}");
    }

    #[test]
    fn mismatched_head_layout_is_rejected() {
        let mut cfg = Config::pi0_paper();
        cfg.action_expert.head_dim = 128;
        assert!(cfg.validate().is_err());
    }
}
