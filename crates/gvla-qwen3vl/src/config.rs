//! `config.json` and the image processor config of a Hugging Face Qwen3-VL checkpoint.
//!
//! Hugging Face configs carry many fields this backend has no use for (`initializer_range`,
//! `transformers_version`, `dtype`, `use_cache`, …) and new transformers releases add more, so
//! these structs accept unknown fields, unlike the repository's own configs: refusing them would
//! refuse real checkpoints. What the model needs is required (no default) where a wrong guess
//! would silently change the outputs.

use gvla_policy::PolicyError;
use serde::Deserialize;
use std::path::Path;

/// The text decoder (`text_config`).
#[derive(Debug, Clone, Deserialize)]
pub struct TextConfig {
    pub vocab_size: usize,
    pub hidden_size: usize,
    pub intermediate_size: usize,
    pub num_hidden_layers: usize,
    pub num_attention_heads: usize,
    pub num_key_value_heads: usize,
    pub head_dim: usize,
    #[serde(default = "default_eps")]
    pub rms_norm_eps: f64,
    #[serde(default = "default_silu")]
    pub hidden_act: String,
    #[serde(default)]
    pub attention_bias: bool,
    /// transformers ≥ 5 writes the rotary settings here (with `rope_theta` inside) …
    #[serde(default)]
    pub rope_parameters: Option<RopeParameters>,
    /// … checkpoints written by transformers 4 (the Qwen3-VL releases on the Hub) here,
    /// with `rope_theta` beside it.
    #[serde(default)]
    pub rope_scaling: Option<RopeParameters>,
    #[serde(default)]
    pub rope_theta: Option<f64>,
    #[serde(default)]
    pub tie_word_embeddings: Option<bool>,
}

/// Rotary settings (`rope_parameters` / `rope_scaling`).
#[derive(Debug, Clone, Deserialize)]
pub struct RopeParameters {
    #[serde(default)]
    pub rope_type: Option<String>,
    #[serde(default)]
    pub rope_theta: Option<f64>,
    #[serde(default)]
    pub mrope_section: Option<Vec<usize>>,
    #[serde(default)]
    pub mrope_interleaved: Option<bool>,
}

/// The vision tower (`vision_config`).
#[derive(Debug, Clone, Deserialize)]
pub struct VisionConfig {
    pub depth: usize,
    pub hidden_size: usize,
    pub intermediate_size: usize,
    pub num_heads: usize,
    #[serde(default = "default_in_channels")]
    pub in_channels: usize,
    pub patch_size: usize,
    pub temporal_patch_size: usize,
    pub spatial_merge_size: usize,
    pub out_hidden_size: usize,
    pub num_position_embeddings: usize,
    #[serde(default)]
    pub deepstack_visual_indexes: Vec<usize>,
    #[serde(default = "default_gelu_tanh")]
    pub hidden_act: String,
    #[serde(default)]
    pub rope_parameters: Option<RopeParameters>,
}

/// The whole `config.json`.
#[derive(Debug, Clone, Deserialize)]
pub struct Qwen3VlConfig {
    #[serde(default)]
    pub model_type: Option<String>,
    pub text_config: TextConfig,
    pub vision_config: VisionConfig,
    pub image_token_id: u32,
    pub vision_start_token_id: u32,
    pub vision_end_token_id: u32,
    #[serde(default)]
    pub tie_word_embeddings: Option<bool>,
}

/// The image processor settings (`preprocessor_config.json`, or the `image_processor` of
/// transformers 5's `processor_config.json`).
#[derive(Debug, Clone, Deserialize)]
pub struct ImageConfig {
    pub patch_size: usize,
    pub temporal_patch_size: usize,
    pub merge_size: usize,
    pub image_mean: [f64; 3],
    pub image_std: [f64; 3],
    #[serde(default = "default_rescale")]
    pub rescale_factor: f64,
    #[serde(default)]
    pub size: Option<SizeConfig>,
    #[serde(default)]
    pub min_pixels: Option<usize>,
    #[serde(default)]
    pub max_pixels: Option<usize>,
    /// PIL resampling filter; 3 = bicubic, the only one this backend implements.
    #[serde(default = "default_resample")]
    pub resample: u32,
}

#[derive(Debug, Clone, Deserialize)]
pub struct SizeConfig {
    pub shortest_edge: usize,
    pub longest_edge: usize,
}

fn default_eps() -> f64 {
    1e-6
}
fn default_silu() -> String {
    "silu".into()
}
fn default_gelu_tanh() -> String {
    "gelu_pytorch_tanh".into()
}
fn default_in_channels() -> usize {
    3
}
fn default_rescale() -> f64 {
    1.0 / 255.0
}
fn default_resample() -> u32 {
    3
}

pub(crate) fn ckpt_err(path: &Path, reason: impl Into<String>) -> PolicyError {
    PolicyError::Checkpoint {
        path: path.display().to_string(),
        reason: reason.into(),
    }
}

pub(crate) fn read_json(path: &Path) -> Result<serde_json::Value, PolicyError> {
    let text = std::fs::read_to_string(path).map_err(|source| PolicyError::Io {
        path: path.display().to_string(),
        source,
    })?;
    serde_json::from_str(&text).map_err(|e| ckpt_err(path, format!("not JSON: {e}")))
}

/// Checked rotary settings of the text decoder.
#[derive(Debug, Clone)]
pub struct TextRope {
    pub theta: f64,
    /// Frequencies given to (t, h, w), interleaved; sums to `head_dim / 2`.
    pub section: [usize; 3],
}

impl Qwen3VlConfig {
    /// Reads and checks `config.json`; errors name the file and the field.
    pub fn load(path: &Path) -> Result<Self, PolicyError> {
        let doc = read_json(path)?;
        for key in ["text_config", "vision_config"] {
            if doc.get(key).is_none() {
                return Err(ckpt_err(
                    path,
                    format!("no `{key}`: not a Qwen3-VL config (text_config + vision_config)"),
                ));
            }
        }
        let cfg: Self =
            serde_json::from_value(doc).map_err(|e| ckpt_err(path, format!("field: {e}")))?;
        cfg.check(path)?;
        Ok(cfg)
    }

    /// `lm_head` shares the token embedding (the top-level flag wins over text_config's).
    pub fn tied_embeddings(&self) -> bool {
        self.tie_word_embeddings
            .or(self.text_config.tie_word_embeddings)
            .unwrap_or(false)
    }

    pub fn text_rope(&self, path: &Path) -> Result<TextRope, PolicyError> {
        let t = &self.text_config;
        let p = t.rope_parameters.as_ref().or(t.rope_scaling.as_ref());
        let theta = p
            .and_then(|p| p.rope_theta)
            .or(t.rope_theta)
            .ok_or_else(|| ckpt_err(path, "text_config: no rope_theta"))?;
        if let Some(kind) = p.and_then(|p| p.rope_type.as_deref()) {
            if kind != "default" {
                return Err(ckpt_err(
                    path,
                    format!("text_config rope_type {kind:?}: only \"default\" is implemented"),
                ));
            }
        }
        if p.and_then(|p| p.mrope_interleaved) == Some(false) {
            return Err(ckpt_err(
                path,
                "text_config mrope_interleaved = false: only Qwen3-VL's interleaved M-RoPE is implemented",
            ));
        }
        let s = p
            .and_then(|p| p.mrope_section.clone())
            .unwrap_or_else(|| vec![24, 20, 20]);
        let half = t.head_dim / 2;
        if s.len() != 3 || s.iter().sum::<usize>() != half {
            return Err(ckpt_err(
                path,
                format!(
                    "text_config mrope_section {s:?}: expected 3 sections summing to head_dim/2 = {half}"
                ),
            ));
        }
        Ok(TextRope {
            theta,
            section: [s[0], s[1], s[2]],
        })
    }

    pub fn vision_theta(&self) -> f64 {
        self.vision_config
            .rope_parameters
            .as_ref()
            .and_then(|p| p.rope_theta)
            .unwrap_or(10_000.0)
    }

    fn check(&self, path: &Path) -> Result<(), PolicyError> {
        let t = &self.text_config;
        let v = &self.vision_config;
        let bad = |field: &str, why: String| Err(ckpt_err(path, format!("{field}: {why}")));
        if t.num_key_value_heads == 0
            || !t.num_attention_heads.is_multiple_of(t.num_key_value_heads)
        {
            return bad(
                "text_config.num_key_value_heads",
                format!(
                    "{} does not divide num_attention_heads {}",
                    t.num_key_value_heads, t.num_attention_heads
                ),
            );
        }
        if !t.head_dim.is_multiple_of(2) || t.head_dim == 0 {
            return bad(
                "text_config.head_dim",
                format!("{} is not even", t.head_dim),
            );
        }
        if v.num_heads == 0
            || !v.hidden_size.is_multiple_of(v.num_heads)
            || !(v.hidden_size / v.num_heads).is_multiple_of(4)
        {
            return bad(
                "vision_config.num_heads",
                format!(
                    "hidden_size {} / num_heads {} must be a multiple of 4",
                    v.hidden_size, v.num_heads
                ),
            );
        }
        if v.out_hidden_size != t.hidden_size {
            return bad(
                "vision_config.out_hidden_size",
                format!(
                    "{} differs from text_config.hidden_size {}",
                    v.out_hidden_size, t.hidden_size
                ),
            );
        }
        let side = (v.num_position_embeddings as f64).sqrt() as usize;
        if side * side != v.num_position_embeddings {
            return bad(
                "vision_config.num_position_embeddings",
                "is not a square".into(),
            );
        }
        if let Some(&i) = v.deepstack_visual_indexes.iter().find(|&&i| i >= v.depth) {
            return bad(
                "vision_config.deepstack_visual_indexes",
                format!("{i} ≥ depth {}", v.depth),
            );
        }
        if v.deepstack_visual_indexes.len() > t.num_hidden_layers {
            return bad(
                "vision_config.deepstack_visual_indexes",
                "more entries than text layers".into(),
            );
        }
        self.text_rope(path).map(|_| ())
    }
}

impl ImageConfig {
    /// Reads `preprocessor_config.json`, else the `image_processor` of `processor_config.json`.
    pub fn load(dir: &Path) -> Result<(Self, std::path::PathBuf), PolicyError> {
        let flat = dir.join("preprocessor_config.json");
        let nested = dir.join("processor_config.json");
        let (path, doc) = if flat.is_file() {
            let d = read_json(&flat)?;
            (flat, d)
        } else if nested.is_file() {
            let d = read_json(&nested)?;
            let inner = d.get("image_processor").cloned().ok_or_else(|| {
                ckpt_err(
                    &nested,
                    "no `image_processor` (and no preprocessor_config.json)",
                )
            })?;
            (nested, inner)
        } else {
            return Err(ckpt_err(
                dir,
                "neither preprocessor_config.json nor processor_config.json",
            ));
        };
        let cfg: Self =
            serde_json::from_value(doc).map_err(|e| ckpt_err(&path, format!("field: {e}")))?;
        if cfg.resample != 3 {
            return Err(ckpt_err(
                &path,
                format!("resample {}: only 3 (bicubic) is implemented", cfg.resample),
            ));
        }
        if cfg.image_std.contains(&0.0) {
            return Err(ckpt_err(&path, "image_std: a zero entry"));
        }
        Ok((cfg, path))
    }

    /// (min_pixels, max_pixels) of smart resize.
    pub fn pixel_bounds(&self) -> (usize, usize) {
        let (lo, hi) = self.size.as_ref().map_or((56 * 56, 28 * 28 * 1280), |s| {
            (s.shortest_edge, s.longest_edge)
        });
        (self.min_pixels.unwrap_or(lo), self.max_pixels.unwrap_or(hi))
    }
}
