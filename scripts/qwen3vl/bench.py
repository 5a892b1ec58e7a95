#!/usr/bin/env python3
"""Prefill and decode speed of transformers on a Qwen3-VL checkpoint, CPU, the inputs that
`gvla policy bench` uses (one user message: the image, then the prompt; greedy decode through the
KV cache). Prints one JSON line: median prefill ms and median decode ms per token.

    /tmp/venv/bin/python scripts/qwen3vl/bench.py --checkpoint scripts/qwen3vl/fixture/checkpoint \
        --image scripts/qwen3vl/fixture/image.png --prompt "Plan." --tokens 32 --repeats 20
"""

import argparse
import json
import statistics
import sys
import time

import torch
from PIL import Image
from transformers import AutoTokenizer, Qwen3VLForConditionalGeneration
from transformers.models.qwen2_vl.image_processing_pil_qwen2_vl import Qwen2VLImageProcessorPil

sys.path.insert(0, __import__("os").path.dirname(__file__))
from make_fixture import ImageTextProcessor  # noqa: E402


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--checkpoint", required=True)
    ap.add_argument("--image", required=True)
    ap.add_argument("--prompt", required=True)
    ap.add_argument("--tokens", type=int, default=32)
    ap.add_argument("--repeats", type=int, default=20)
    ap.add_argument("--threads", type=int, default=torch.get_num_threads())
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    model = Qwen3VLForConditionalGeneration.from_pretrained(a.checkpoint, dtype=torch.float32).eval()
    proc = ImageTextProcessor(
        image_processor=Qwen2VLImageProcessorPil.from_pretrained(a.checkpoint),
        tokenizer=AutoTokenizer.from_pretrained(a.checkpoint),
        chat_template=open(f"{a.checkpoint}/chat_template.jinja").read(),
    )
    messages = [{"role": "user", "content": [{"type": "image"}, {"type": "text", "text": a.prompt}]}]
    text = proc.apply_chat_template(messages, tokenize=False, add_generation_prompt=True)
    inputs = proc(text=[text], images=[Image.open(a.image).convert("RGB")], return_tensors="pt")
    prefill, decode = [], []
    with torch.inference_mode():
        for _ in range(a.repeats + 1):
            t0 = time.perf_counter()
            out = model(**inputs, use_cache=True)
            t1 = time.perf_counter()
            cache, tok = out.cache, out.logits[:, -1:].argmax(-1)
            for _ in range(a.tokens):
                out = model(input_ids=tok, cache=cache, use_cache=True)
                cache, tok = out.cache, out.logits[:, -1:].argmax(-1)
            t2 = time.perf_counter()
            prefill.append((t1 - t0) * 1e3)
            decode.append((t2 - t1) * 1e3 / a.tokens)
    # The first run warms up.
    print(json.dumps({
        "engine": f"transformers {__import__('transformers').__version__} torch {torch.__version__}",
        "threads": a.threads,
        "prompt_tokens": int(inputs["input_ids"].shape[1]),
        "prefill_ms": statistics.median(prefill[1:]),
        "decode_ms_per_token": statistics.median(decode[1:]),
    }))


if __name__ == "__main__":
    main()
