//! A native Qwen3-VL backend behind `Policy`: loads a Hugging Face checkpoint directory as it is
//! (config.json with text and vision sub-configs, sharded safetensors + index, tokenizer.json,
//! the image processor config), preprocesses images as the reference does, runs the vision tower
//! (patch merger, deepstack), M-RoPE positions, causal prefill with KV cache, greedy or seeded
//! sampling, and returns h_last^(L) from the prefill that generation continues. Conformance with
//! Hugging Face transformers: `scripts/qwen3vl/make_fixture.py` and `tests/conformance.rs`.

mod bench;
mod chat;
mod config;
mod image;
mod inspect;
mod model;
mod nn;
mod policy;
mod rope;
mod text;
mod vision;
mod weights;

pub use bench::{bench, Bench};
pub use chat::{render, user};
pub use config::{ImageConfig, Qwen3VlConfig, TextConfig, VisionConfig};
pub use image::{preprocess, resize_bicubic, smart_resize, Pixels};
pub use inspect::{inspect, Inspection, TopLogit};
pub use model::{Prompt, Qwen3Vl, Sampler, Session, STOP_TOKENS};
pub use policy::{Qwen3VlPolicy, SPEC_PREFIX};
pub use rope::{rope_index, Positions};
pub use weights::{shard_files, INDEX_FILE};
