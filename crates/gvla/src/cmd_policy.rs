//! `gvla policy`: check a real checkpoint against its reference implementation.
//! `inspect` prints what `scripts/qwen3vl/make_fixture.py` records with transformers (the
//! preprocessed grid, the prompt's token ids and positions, h_last^(L), the top logits);
//! `bench` measures prefill and decode speed as `scripts/qwen3vl/bench.py` does.
//! Policy specs of every command (`qwen3vl:DIR` here, the repository's own elsewhere):
//! [`load_policy`].

use anyhow::Context as _;
use clap::{Args as ClapArgs, Subcommand};
use gvla_core::Horizons;
use gvla_policy::{Policy, PolicyError};
use gvla_qwen3vl::{Qwen3Vl, Qwen3VlPolicy, SPEC_PREFIX};
use std::path::{Path, PathBuf};

#[derive(ClapArgs)]
pub struct Args {
    #[command(subcommand)]
    command: Cmd,
}

#[derive(ClapArgs)]
struct Input {
    /// `qwen3vl:DIR`, a Hugging Face Qwen3-VL checkpoint directory.
    #[arg(long)]
    policy: String,
    /// The image of the user message (PNG or JPEG).
    #[arg(long)]
    image: PathBuf,
    /// The text of the user message, after the image.
    #[arg(long)]
    prompt: String,
}

#[derive(Subcommand)]
enum Cmd {
    /// Prefill one prompt: grid, token ids, positions, last-token hidden state, top logits.
    Inspect {
        #[command(flatten)]
        input: Input,
        /// How many of the highest logits to print.
        #[arg(long, default_value_t = 10)]
        top: usize,
        /// One JSON document instead of the summary.
        #[arg(long)]
        json: bool,
    },
    /// Prefill and greedy decode speed (medians after one warm-up run).
    Bench {
        #[command(flatten)]
        input: Input,
        #[arg(long, default_value_t = 32)]
        tokens: usize,
        #[arg(long, default_value_t = 20)]
        repeats: usize,
    },
}

/// Opens a policy by spec: `qwen3vl:DIR` for a Qwen3-VL checkpoint, else
/// [`gvla_remote::load_policy`]'s (`openai:` / `sglang:` / `vllm:` engines, then
/// [`gvla_policy::load_policy`]'s). Every command that takes `--policy` calls this.
pub fn load_policy(spec: &str, horizons: &Horizons) -> Result<Box<dyn Policy>, PolicyError> {
    match spec.strip_prefix(SPEC_PREFIX) {
        Some(dir) => Ok(Box::new(Qwen3VlPolicy::load(Path::new(dir), horizons)?)),
        None => gvla_remote::load_policy(spec, horizons),
    }
}

fn open(input: &Input) -> anyhow::Result<(Qwen3Vl, image::RgbImage)> {
    let dir = input
        .policy
        .strip_prefix(SPEC_PREFIX)
        .with_context(|| format!("--policy {:?}: expected {SPEC_PREFIX}DIR", input.policy))?;
    let model = Qwen3Vl::load(Path::new(dir))?;
    let bytes = std::fs::read(&input.image)
        .with_context(|| format!("reading {}", input.image.display()))?;
    let img = gvla_data::decode_image(&bytes)
        .with_context(|| format!("decoding {}", input.image.display()))?;
    Ok((model, img))
}

pub fn run(args: Args) -> anyhow::Result<()> {
    match args.command {
        Cmd::Inspect { input, top, json } => {
            let (model, img) = open(&input)?;
            let r = gvla_qwen3vl::inspect(&model, Some(&img), &input.prompt, top)?;
            if json {
                println!("{}", serde_json::to_string(&r)?);
                return Ok(());
            }
            println!("checkpoint   {}", r.checkpoint);
            println!("grid (t,h,w) {:?}", r.image_grid_thw);
            println!("tokens       {} {:?}", r.token_ids.len(), r.token_ids);
            println!("rope delta   {}", r.rope_delta);
            let head: Vec<String> = r.h_last.iter().take(8).map(|v| format!("{v:.6}")).collect();
            println!(
                "h_last       dim {} [{} …]",
                r.h_last.len(),
                head.join(", ")
            );
            for t in &r.top_logits {
                println!("top logit    {:>8} {:>12.6} {:?}", t.id, t.logit, t.token);
            }
            println!("prefill      {:.1} ms", r.prefill_ms);
        }
        Cmd::Bench {
            input,
            tokens,
            repeats,
        } => {
            let (model, img) = open(&input)?;
            let b = gvla_qwen3vl::bench(&model, &img, &input.prompt, tokens, repeats)?;
            println!("{}", serde_json::to_string(&b)?);
        }
    }
    Ok(())
}
