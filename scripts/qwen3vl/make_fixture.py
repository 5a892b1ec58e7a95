#!/usr/bin/env python3
"""Conformance fixture for the native Qwen3-VL backend (crates/gvla-qwen3vl).

Builds a tiny, seeded, randomly initialised Qwen3-VL with Hugging Face transformers, saves it
as a checkpoint directory exactly as `save_pretrained` writes one (config.json with text_config
and vision_config, two safetensors shards plus model.safetensors.index.json, tokenizer.json,
preprocessor_config.json, chat template), and records for a fixed image + prompt what the Rust
backend must reproduce:

- the preprocessed `pixel_values` and `image_grid_thw` (plus a second image that needs resizing),
- the prompt token ids and `mm_token_type_ids`,
- the M-RoPE position ids (3 x T) from `get_rope_index`,
- the logits and the final-layer hidden states (after the final norm) of every prompt token,
- a 32-token greedy continuation (full forward per step, no cache: the reference truth).

CI needs no torch: the outputs are committed under fixture/ beside this script. Regenerate with

    python3 -m venv /tmp/venv && /tmp/venv/bin/pip install torch transformers safetensors pillow numpy tokenizers
    /tmp/venv/bin/python scripts/qwen3vl/make_fixture.py

The image processor is transformers' PIL backend (`Qwen2VLImageProcessorPil`, the one used where
torchvision is not installed); its bicubic resize is PIL's.
"""

import json
import os
import shutil
import sys

import numpy as np
import torch
from PIL import Image
from safetensors.torch import save_file
from tokenizers import Tokenizer, decoders, models, pre_tokenizers, trainers
from transformers import PreTrainedTokenizerFast, Qwen3VLConfig, Qwen3VLForConditionalGeneration
from transformers.models.qwen2_vl.image_processing_pil_qwen2_vl import Qwen2VLImageProcessorPil
from transformers.models.qwen3_vl.processing_qwen3_vl import Qwen3VLProcessor

HERE = os.path.dirname(os.path.abspath(__file__))
OUT = os.path.join(HERE, "fixture")
CKPT = os.path.join(OUT, "checkpoint")
SEED = 7
GREEDY_TOKENS = 32
PROMPT = "You drive the ego car. Plan 4 waypoints as (x, y) in metres."
SPECIALS = [
    "<|endoftext|>",
    "<|im_start|>",
    "<|im_end|>",
    "<|vision_start|>",
    "<|vision_end|>",
    "<|image_pad|>",
    "<|video_pad|>",
]

# The Qwen3-VL chat format for image and text content (the native backend renders the same
# string; see crates/gvla-qwen3vl/src/chat.rs).
CHAT_TEMPLATE = (
    "{%- for message in messages -%}"
    "{{- '<|im_start|>' + message['role'] + '\\n' -}}"
    "{%- if message['content'] is string -%}{{- message['content'] -}}"
    "{%- else -%}{%- for item in message['content'] -%}"
    "{%- if item['type'] == 'image' -%}{{- '<|vision_start|><|image_pad|><|vision_end|>' -}}"
    "{%- elif item['type'] == 'text' -%}{{- item['text'] -}}{%- endif -%}"
    "{%- endfor -%}{%- endif -%}"
    "{{- '<|im_end|>\\n' -}}"
    "{%- endfor -%}"
    "{%- if add_generation_prompt -%}{{- '<|im_start|>assistant\\n' -}}{%- endif -%}"
)


class ImageTextProcessor(Qwen3VLProcessor):
    """Qwen3VLProcessor without its video processor (which needs torchvision): the image and
    text paths, image-token expansion and `mm_token_type_ids`, are Qwen3VLProcessor's own."""

    def __init__(self, image_processor=None, tokenizer=None, chat_template=None, **kwargs):
        super().__init__(image_processor, tokenizer, None, chat_template=chat_template, **kwargs)


def build_tokenizer():
    """A small byte-level BPE trained on driving text, with the special tokens Qwen3-VL needs."""
    tok = Tokenizer(models.BPE())
    tok.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
    tok.decoder = decoders.ByteLevel()
    corpus = [
        PROMPT,
        "You are the fast planner. Output waypoints only.",
        "You are the slow planner. Think about the scene, then output waypoints.",
        "Scene: a pedestrian crosses ahead; risk: high; move: yield; plan: slow down.",
        "Waypoints: (1.25, 0.00) (2.50, -0.10) (3.75, -0.20) (5.00, -0.35)",
        "Ego history: (-1.00, 0.00) (-2.00, 0.01) (-3.00, 0.02) (-4.00, 0.03)",
        "0 1 2 3 4 5 6 7 8 9 . , - ( ) metres left right straight stop",
    ]
    trainer = trainers.BpeTrainer(
        vocab_size=320,
        special_tokens=SPECIALS,
        initial_alphabet=pre_tokenizers.ByteLevel.alphabet(),
        show_progress=False,
    )
    tok.train_from_iterator(corpus * 20, trainer=trainer)
    return PreTrainedTokenizerFast(
        tokenizer_object=tok,
        eos_token="<|im_end|>",
        pad_token="<|endoftext|>",
        additional_special_tokens=SPECIALS[1:],
    )


def build_config(tokenizer):
    ids = {t: tokenizer.convert_tokens_to_ids(t) for t in SPECIALS}
    text = dict(
        vocab_size=len(tokenizer),
        hidden_size=64,
        intermediate_size=128,
        num_hidden_layers=3,
        num_attention_heads=4,
        num_key_value_heads=2,
        head_dim=16,
        rms_norm_eps=1e-6,
        max_position_embeddings=4096,
        initializer_range=0.2,
        rope_parameters={
            "rope_type": "default",
            "rope_theta": 5_000_000.0,
            "mrope_section": [4, 2, 2],
            "mrope_interleaved": True,
        },
        pad_token_id=ids["<|endoftext|>"],
    )
    vision = dict(
        depth=3,
        hidden_size=32,
        intermediate_size=64,
        num_heads=2,
        patch_size=16,
        temporal_patch_size=2,
        spatial_merge_size=2,
        out_hidden_size=64,
        num_position_embeddings=64,
        deepstack_visual_indexes=[0, 1],
        initializer_range=0.2,
    )
    return Qwen3VLConfig(
        text_config=text,
        vision_config=vision,
        image_token_id=ids["<|image_pad|>"],
        video_token_id=ids["<|video_pad|>"],
        vision_start_token_id=ids["<|vision_start|>"],
        vision_end_token_id=ids["<|vision_end|>"],
        tie_word_embeddings=True,
    )


def make_image(width, height, seed):
    rng = np.random.default_rng(seed)
    y, x = np.mgrid[0:height, 0:width]
    base = np.stack([x * 255 / width, y * 255 / height, (x + y) * 127 / (width + height)], -1)
    noise = rng.integers(-40, 40, size=base.shape)
    return Image.fromarray(np.clip(base + noise, 0, 255).astype(np.uint8), "RGB")


def save_sharded(model):
    """save_pretrained with a shard size that splits this model into exactly two shards."""
    total = sum(p.numel() * p.element_size() for p in model.state_dict().values())
    for frac in (0.6, 0.55, 0.7, 0.5, 0.8):
        shutil.rmtree(CKPT, ignore_errors=True)
        model.save_pretrained(CKPT, max_shard_size=int(total * frac))
        shards = [f for f in os.listdir(CKPT) if f.endswith(".safetensors")]
        if len(shards) == 2:
            return
    sys.exit("could not split the tiny model into two shards")


def write_processor_files(image_processor):
    """The files as a Qwen3-VL checkpoint on the Hub carries them: the processor class named
    Qwen3VLProcessor (not the test-only subclass) and the flat preprocessor_config.json."""
    for name in ("processor_config.json", "tokenizer_config.json"):
        path = os.path.join(CKPT, name)
        with open(path) as f:
            doc = json.load(f)
        doc["processor_class"] = "Qwen3VLProcessor"
        with open(path, "w") as f:
            json.dump(doc, f, indent=2)
            f.write("\n")
    flat = image_processor.to_dict()
    flat["image_processor_type"] = "Qwen2VLImageProcessor"
    flat["processor_class"] = "Qwen3VLProcessor"
    with open(os.path.join(CKPT, "preprocessor_config.json"), "w") as f:
        json.dump(flat, f, indent=2, sort_keys=True)
        f.write("\n")


def rope_index(model, inputs):
    pos, deltas = model.model.get_rope_index(
        inputs["input_ids"],
        mm_token_type_ids=inputs["mm_token_type_ids"],
        image_grid_thw=inputs["image_grid_thw"],
    )
    return pos[:, 0, :], int(deltas[0, 0])


def greedy(model, inputs):
    """Full forward per step (no cache): argmax of the last position, appended as text."""
    ids = inputs["input_ids"]
    mm = inputs["mm_token_type_ids"]
    out, margins = [], []
    for _ in range(GREEDY_TOKENS):
        logits = model(
            input_ids=ids,
            pixel_values=inputs["pixel_values"],
            image_grid_thw=inputs["image_grid_thw"],
            mm_token_type_ids=mm,
        ).logits[0, -1]
        top = torch.topk(logits, 2)
        margins.append(float(top.values[0] - top.values[1]))
        nxt = int(top.indices[0])
        out.append(nxt)
        ids = torch.cat([ids, torch.tensor([[nxt]])], dim=1)
        mm = torch.cat([mm, torch.zeros((1, 1), dtype=mm.dtype)], dim=1)
    return out, margins


def main():
    torch.manual_seed(SEED)
    os.makedirs(OUT, exist_ok=True)
    tokenizer = build_tokenizer()
    config = build_config(tokenizer)
    model = Qwen3VLForConditionalGeneration(config).eval()
    image_processor = Qwen2VLImageProcessorPil(
        patch_size=16,
        temporal_patch_size=2,
        merge_size=2,
        image_mean=[0.5, 0.5, 0.5],
        image_std=[0.5, 0.5, 0.5],
        size={"shortest_edge": 32 * 32 * 4, "longest_edge": 32 * 32 * 64},
    )
    processor = ImageTextProcessor(
        image_processor=image_processor, tokenizer=tokenizer, chat_template=CHAT_TEMPLATE
    )
    save_sharded(model)
    processor.save_pretrained(CKPT)
    write_processor_files(image_processor)

    image = make_image(128, 96, SEED)
    image.save(os.path.join(OUT, "image.png"))
    resize_image = make_image(70, 50, SEED + 1)
    resize_image.save(os.path.join(OUT, "resize.png"))

    messages = [{"role": "user", "content": [{"type": "image"}, {"type": "text", "text": PROMPT}]}]
    text = processor.apply_chat_template(messages, tokenize=False, add_generation_prompt=True)
    inputs = processor(text=[text], images=[image], return_tensors="pt")
    resized = image_processor(images=[resize_image], return_tensors="pt")

    with torch.no_grad():
        pos, delta = rope_index(model, inputs)
        fwd = model(**inputs, output_hidden_states=True)
        hidden = model.model(**inputs).last_hidden_state[0]
        tokens, margins = greedy(model, inputs)
    if min(margins) < 1e-3:
        sys.exit(f"greedy top-2 margin {min(margins):.2e} too small for a robust fixture; change SEED")

    tensors = {
        "pixel_values": inputs["pixel_values"].float().contiguous(),
        "resize_pixel_values": resized["pixel_values"].float().contiguous(),
        "logits": fwd.logits[0].float().contiguous(),
        "hidden": hidden.float().contiguous(),
    }
    save_file(tensors, os.path.join(OUT, "expected.safetensors"))
    meta = {
        "prompt": PROMPT,
        "chat_text": text,
        "input_ids": inputs["input_ids"][0].tolist(),
        "mm_token_type_ids": inputs["mm_token_type_ids"][0].tolist(),
        "image_grid_thw": inputs["image_grid_thw"][0].tolist(),
        "resize_image_grid_thw": resized["image_grid_thw"][0].tolist(),
        "position_ids": pos.tolist(),
        "rope_delta": delta,
        "greedy_tokens": tokens,
        "greedy_min_margin": min(margins),
        "seed": SEED,
        "torch": torch.__version__,
        "transformers": __import__("transformers").__version__,
    }
    with open(os.path.join(OUT, "expected.json"), "w") as f:
        json.dump(meta, f, indent=1)
        f.write("\n")
    print(json.dumps({k: meta[k] for k in ("image_grid_thw", "rope_delta", "greedy_min_margin")}))


if __name__ == "__main__":
    main()
