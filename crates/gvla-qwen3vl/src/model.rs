//! A loaded Qwen3-VL checkpoint: configs, weights, tokenizer; prompt encoding (chat format,
//! image-token expansion), prefill with KV cache and the terminal hidden state, decode steps
//! and greedy or seeded sampling.

use crate::chat::render;
use crate::config::{ckpt_err, ImageConfig, Qwen3VlConfig};
use crate::image::{preprocess, Pixels};
use crate::nn::model_err;
use crate::rope::{rope_index, Positions};
use crate::text::{Cache, Deepstack, Text};
use crate::vision::{check_act, Vision};
use crate::weights::Weights;
use candle_core::{Device, Tensor};
use gvla_policy::Message;
use gvla_policy::PolicyError;
use image::RgbImage;
use rand::{Rng, SeedableRng};
use std::path::{Path, PathBuf};
use tokenizers::Tokenizer;

pub const IMAGE_PAD: &str = "<|image_pad|>";
pub const VISION_START: &str = "<|vision_start|>";
pub const VISION_END: &str = "<|vision_end|>";
/// Tokens that end an answer: Qwen's end of turn and end of text.
pub const STOP_TOKENS: [&str; 2] = ["<|im_end|>", "<|endoftext|>"];

pub struct Qwen3Vl {
    pub cfg: Qwen3VlConfig,
    pub image_cfg: ImageConfig,
    vision: Vision,
    text: Text,
    tokenizer: Tokenizer,
    stop: Vec<u32>,
    device: Device,
    dir: PathBuf,
}

impl std::fmt::Debug for Qwen3Vl {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "Qwen3Vl({})", self.dir.display())
    }
}

/// A tokenized prompt and its preprocessed image.
#[derive(Debug, Clone)]
pub struct Prompt {
    pub ids: Vec<u32>,
    pub pixels: Option<Pixels>,
}

/// The state after a prefill: the cache that decoding continues, the M-RoPE delta, the
/// final-layer hidden states of the prompt and the logits of its last token.
#[derive(Clone)]
pub struct Session {
    cache: Cache,
    pub positions: Positions,
    /// `(T, hidden)` after the final norm.
    pub hidden: Tensor,
    pub last_logits: Vec<f32>,
}

impl Session {
    /// h_last^(L): the final-layer state of the last prompt token.
    pub fn h_last(&self) -> Result<Vec<f32>, PolicyError> {
        let t = self.hidden.dim(0).map_err(model_err)?;
        self.hidden
            .get(t - 1)
            .and_then(|r| r.to_vec1())
            .map_err(model_err)
    }
    pub fn len(&self) -> usize {
        self.cache.len()
    }
    pub fn is_empty(&self) -> bool {
        self.cache.is_empty()
    }
}

fn check_tokenizer(
    tok: &Tokenizer,
    cfg: &Qwen3VlConfig,
    path: &Path,
) -> Result<Vec<u32>, PolicyError> {
    for (name, want, field) in [
        (IMAGE_PAD, cfg.image_token_id, "image_token_id"),
        (
            VISION_START,
            cfg.vision_start_token_id,
            "vision_start_token_id",
        ),
        (VISION_END, cfg.vision_end_token_id, "vision_end_token_id"),
    ] {
        match tok.token_to_id(name) {
            Some(id) if id == want => {}
            got => {
                return Err(ckpt_err(
                    path,
                    format!("maps {name} to {got:?}, but config.json {field} is {want}: tokenizer and checkpoint do not match"),
                ))
            }
        }
    }
    let n = tok.get_vocab_size(true);
    if n > cfg.text_config.vocab_size {
        return Err(ckpt_err(
            path,
            format!(
                "{n} tokens, more than config.json text_config.vocab_size {}",
                cfg.text_config.vocab_size
            ),
        ));
    }
    let stop: Vec<u32> = STOP_TOKENS
        .iter()
        .filter_map(|t| tok.token_to_id(t))
        .collect();
    if stop.is_empty() {
        return Err(ckpt_err(
            path,
            format!("none of the stop tokens {STOP_TOKENS:?}"),
        ));
    }
    Ok(stop)
}

/// The first CUDA GPU with the `cuda` feature, else the CPU.
fn device() -> Result<Device, PolicyError> {
    #[cfg(feature = "cuda")]
    {
        Device::new_cuda(0).map_err(|e| PolicyError::Model(format!("CUDA device 0: {e}")))
    }
    #[cfg(not(feature = "cuda"))]
    {
        Ok(Device::Cpu)
    }
}

impl Qwen3Vl {
    /// Loads a checkpoint directory as transformers' `save_pretrained` writes it.
    pub fn load(dir: &Path) -> Result<Self, PolicyError> {
        let device = device()?;
        let cfg_path = dir.join("config.json");
        let cfg = Qwen3VlConfig::load(&cfg_path)?;
        check_act(&cfg.vision_config, &cfg_path)?;
        let (image_cfg, image_path) = ImageConfig::load(dir)?;
        let v = &cfg.vision_config;
        if (
            image_cfg.patch_size,
            image_cfg.temporal_patch_size,
            image_cfg.merge_size,
        ) != (v.patch_size, v.temporal_patch_size, v.spatial_merge_size)
        {
            return Err(ckpt_err(
                &image_path,
                "patch_size / temporal_patch_size / merge_size differ from config.json vision_config",
            ));
        }
        let tok_path = dir.join("tokenizer.json");
        let tokenizer =
            Tokenizer::from_file(&tok_path).map_err(|e| ckpt_err(&tok_path, e.to_string()))?;
        let stop = check_tokenizer(&tokenizer, &cfg, &tok_path)?;
        let weights = Weights::load(dir, &device)?;
        Ok(Self {
            vision: Vision::load(&weights, &cfg)?,
            text: Text::load(&weights, &cfg, &cfg_path)?,
            cfg,
            image_cfg,
            tokenizer,
            stop,
            device,
            dir: dir.to_path_buf(),
        })
    }

    pub fn hidden_size(&self) -> usize {
        self.text.cfg.hidden_size
    }
    pub fn dir(&self) -> &Path {
        &self.dir
    }
    pub fn stop_tokens(&self) -> &[u32] {
        &self.stop
    }

    /// Token ids of `text`, special tokens recognised, none added.
    pub fn tokenize(&self, text: &str) -> Result<Vec<u32>, PolicyError> {
        self.tokenizer
            .encode(text, false)
            .map(|e| e.get_ids().to_vec())
            .map_err(|e| PolicyError::Input(format!("tokenizer: {e}")))
    }

    pub fn detokenize(&self, ids: &[u32]) -> Result<String, PolicyError> {
        self.tokenizer
            .decode(ids, true)
            .map_err(|e| PolicyError::Model(format!("tokenizer decode: {e}")))
    }

    /// One token as text, special tokens kept (for reports).
    pub fn detokenize_raw(&self, id: u32) -> Result<String, PolicyError> {
        self.tokenizer
            .decode(&[id], false)
            .map_err(|e| PolicyError::Model(format!("tokenizer decode: {e}")))
    }

    /// The chat prompt of `messages` (with the generation prompt), the image placeholder
    /// expanded to one pad token per merged image token, as Qwen3VLProcessor does.
    pub fn encode_chat(
        &self,
        messages: &[Message],
        image: Option<&RgbImage>,
    ) -> Result<Prompt, PolicyError> {
        let text = render(messages, true);
        let placeholder = format!("{VISION_START}{IMAGE_PAD}{VISION_END}");
        let n_images = text.matches(&placeholder).count();
        if n_images != usize::from(image.is_some()) {
            return Err(PolicyError::Input(format!(
                "{n_images} image placeholders in the messages for {} image(s)",
                usize::from(image.is_some())
            )));
        }
        let pixels = image
            .map(|img| preprocess(img, &self.image_cfg))
            .transpose()?;
        let text = match &pixels {
            Some(p) => {
                let m = self.image_cfg.merge_size;
                let n = p.rows() / (m * m);
                text.replace(
                    &placeholder,
                    &format!("{VISION_START}{}{VISION_END}", IMAGE_PAD.repeat(n)),
                )
            }
            None => text,
        };
        Ok(Prompt {
            ids: self.tokenize(&text)?,
            pixels,
        })
    }

    /// Prefill of a whole prompt from an empty cache.
    pub fn prefill(&self, prompt: &Prompt) -> Result<Session, PolicyError> {
        self.prefill_inner(prompt).map_err(model_err)
    }

    fn prefill_inner(&self, prompt: &Prompt) -> candle_core::Result<Session> {
        let image_id = self.cfg.image_token_id;
        let is_image: Vec<bool> = prompt.ids.iter().map(|&i| i == image_id).collect();
        let grids: Vec<[usize; 3]> = prompt.pixels.iter().map(|p| p.grid_thw).collect();
        let positions = rope_index(&is_image, &grids, self.cfg.vision_config.spatial_merge_size)?;
        let mut x = self.text.embed(&prompt.ids)?;
        let image_pos: Vec<usize> = (0..is_image.len()).filter(|&i| is_image[i]).collect();
        let mut features = Vec::new();
        if let Some(p) = &prompt.pixels {
            let pix = Tensor::from_slice(&p.values, (p.rows(), p.patch_dim), &self.device)?;
            let out = self.vision.forward(&pix, p.grid_thw)?;
            if out.embeds.dim(0)? != image_pos.len() {
                candle_core::bail!(
                    "{} image tokens for {} image features",
                    image_pos.len(),
                    out.embeds.dim(0)?
                );
            }
            // Replace the pad embeddings by the image features (masked_scatter).
            let idx = Tensor::new(
                image_pos
                    .iter()
                    .map(|&p| p as u32)
                    .collect::<Vec<_>>()
                    .as_slice(),
                &self.device,
            )?;
            let keep: Vec<f32> = is_image
                .iter()
                .map(|&b| if b { 0.0 } else { 1.0 })
                .collect();
            let keep = Tensor::from_vec(keep, (is_image.len(), 1), &self.device)?;
            x = x.broadcast_mul(&keep)?.index_add(&idx, &out.embeds, 0)?;
            features = out.deepstack;
        } else if !image_pos.is_empty() {
            candle_core::bail!("image pad tokens in a prompt without an image");
        }
        let ds = Deepstack {
            positions: &image_pos,
            features: &features,
        };
        let mut cache = Cache::default();
        let hidden = self
            .text
            .forward(x, &positions.ids, &mut cache, Some(&ds))?;
        let t = hidden.dim(0)?;
        let last_logits = self
            .text
            .logits(&hidden.narrow(0, t - 1, 1)?)?
            .squeeze(0)?
            .to_vec1()?;
        Ok(Session {
            cache,
            positions,
            hidden,
            last_logits,
        })
    }

    /// Logits `(T, vocab)` of every prompt position of a session.
    pub fn all_logits(&self, s: &Session) -> Result<Tensor, PolicyError> {
        self.text.logits(&s.hidden).map_err(model_err)
    }

    /// Feeds one generated token; updates the session's last logits.
    pub fn step(&self, s: &mut Session, token: u32) -> Result<(), PolicyError> {
        self.extend(s, &[token])
    }

    /// Feeds text tokens after the session's cache (a continued prompt or generated tokens):
    /// each at position `cache position + delta` on all three axes. Updates the last logits.
    pub fn extend(&self, s: &mut Session, tokens: &[u32]) -> Result<(), PolicyError> {
        if tokens.is_empty() {
            return Ok(());
        }
        let mut run = || -> candle_core::Result<Vec<f32>> {
            let p0 = s.cache.len() as i64 + s.positions.delta;
            let p: Vec<i64> = (0..tokens.len() as i64).map(|i| p0 + i).collect();
            let ids = [p.clone(), p.clone(), p];
            let x = self.text.embed(tokens)?;
            let h = self.text.forward(x, &ids, &mut s.cache, None)?;
            let t = h.dim(0)?;
            self.text
                .logits(&h.narrow(0, t - 1, 1)?)?
                .squeeze(0)?
                .to_vec1()
        };
        s.last_logits = run().map_err(model_err)?;
        Ok(())
    }

    /// The session cut back to its first `n` cached positions (`n` ≤ its length), to be
    /// continued by [`Qwen3Vl::extend`]; its hidden states and logits are stale until then.
    pub fn rewind(&self, s: &mut Session, n: usize) -> Result<(), PolicyError> {
        if n > s.cache.len() || n == 0 {
            return Err(PolicyError::Input(format!(
                "rewind to {n} of {} positions",
                s.cache.len()
            )));
        }
        s.cache.truncate(n).map_err(model_err)
    }

    /// Up to `max_new` tokens after the session, stopping after a stop token (not returned)
    /// or when `done` says the text so far is complete.
    pub fn generate(
        &self,
        s: &mut Session,
        max_new: usize,
        sampler: &mut Sampler,
        done: &mut dyn FnMut(&[u32]) -> bool,
    ) -> Result<Vec<u32>, PolicyError> {
        let mut out = Vec::new();
        while out.len() < max_new {
            let next = sampler.pick(&s.last_logits);
            if self.stop.contains(&next) {
                break;
            }
            out.push(next);
            if done(&out) || out.len() == max_new {
                break;
            }
            self.step(s, next)?;
        }
        Ok(out)
    }
}

/// Greedy decoding (temperature 0) or sampling from `softmax(logits / temperature)` with a
/// seeded ChaCha generator.
pub struct Sampler {
    temperature: f64,
    rng: rand_chacha::ChaCha8Rng,
}

impl Sampler {
    pub fn new(temperature: f64, seed: u64) -> Self {
        Self {
            temperature,
            rng: rand_chacha::ChaCha8Rng::seed_from_u64(seed),
        }
    }

    pub fn pick(&mut self, logits: &[f32]) -> u32 {
        let argmax = || {
            // The first maximum, as torch.argmax.
            let mut best = 0;
            for (i, &v) in logits.iter().enumerate() {
                if v > logits[best] {
                    best = i;
                }
            }
            best as u32
        };
        if self.temperature <= 0.0 || !self.temperature.is_finite() {
            return argmax();
        }
        let m = logits.iter().copied().fold(f32::NEG_INFINITY, f32::max);
        let w: Vec<f64> = logits
            .iter()
            .map(|&v| ((f64::from(v) - f64::from(m)) / self.temperature).exp())
            .collect();
        let total: f64 = w.iter().sum();
        if !(total.is_finite() && total > 0.0) {
            return argmax();
        }
        let mut u = self.rng.random::<f64>() * total;
        for (i, &wi) in w.iter().enumerate() {
            u -= wi;
            if u <= 0.0 {
                return i as u32;
            }
        }
        (w.len() - 1) as u32
    }
}
