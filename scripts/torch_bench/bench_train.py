#!/usr/bin/env python3
"""Training-step throughput of the micro VLA architecture in PyTorch on this CPU.

The same network as crates/gvla-policy/src/model/net.rs: linear patch embedding, linear
history embedding, tied token embedding, learned positions, pre-LN blocks without biases
(LayerNorm gain only), causal attention (F.scaled_dot_product_attention), GELU (tanh) MLP,
final LayerNorm, AdamW(0.9, 0.95, wd 0.05), cross-entropy on the token positions only.
Synthetic batches of the same shapes as `gvla train bench-step`.

    pip install torch numpy
    python scripts/torch_bench/bench_train.py --d-model 96 --layers 3 --image-tokens 16 \
        --patch-dim 432 --tokens 24 --batch 32 --threads 2

Prints one JSON line (samples/s); compare with `gvla train bench-step` in the same session.
"""
import argparse
import json
import time

import torch
import torch.nn as nn
import torch.nn.functional as F


class Block(nn.Module):
    def __init__(self, d, heads, mlp):
        super().__init__()
        self.heads = heads
        self.ln1 = nn.LayerNorm(d, bias=False)
        self.qkv = nn.Linear(d, 3 * d, bias=False)
        self.proj = nn.Linear(d, d, bias=False)
        self.ln2 = nn.LayerNorm(d, bias=False)
        self.fc = nn.Linear(d, mlp * d, bias=False)
        self.fc_proj = nn.Linear(mlp * d, d, bias=False)

    def forward(self, x):
        b, t, d = x.shape
        q, k, v = self.qkv(self.ln1(x)).view(b, t, 3, self.heads, d // self.heads).unbind(2)
        q, k, v = (z.transpose(1, 2) for z in (q, k, v))
        y = F.scaled_dot_product_attention(q, k, v, is_causal=True)
        x = x + self.proj(y.transpose(1, 2).reshape(b, t, d))
        return x + self.fc_proj(F.gelu(self.fc(self.ln2(x)), approximate="tanh"))


class MicroVla(nn.Module):
    def __init__(self, a):
        super().__init__()
        d = a.d_model
        self.patch = nn.Linear(a.patch_dim, d, bias=False)
        self.hist = nn.Linear(a.history_features, d, bias=False)
        self.tok = nn.Embedding(a.vocab, d)
        self.pos = nn.Parameter(torch.randn(a.max_seq, d) * 0.02)
        self.blocks = nn.ModuleList(Block(d, a.heads, a.mlp) for _ in range(a.layers))
        self.ln_f = nn.LayerNorm(d, bias=False)

    def forward(self, patches, history, tokens):
        x = torch.cat([self.patch(patches), self.hist(history), self.tok(tokens)], 1)
        x = x + self.pos[: x.shape[1]]
        for blk in self.blocks:
            x = blk(x)
        h = self.ln_f(x)[:, -tokens.shape[1]:]
        return h @ self.tok.weight.t()


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--d-model", type=int, default=96)
    p.add_argument("--layers", type=int, default=3)
    p.add_argument("--heads", type=int, default=4)
    p.add_argument("--mlp", type=int, default=4)
    p.add_argument("--image-tokens", type=int, default=16)
    p.add_argument("--patch-dim", type=int, default=432)
    p.add_argument("--history-tokens", type=int, default=8)
    p.add_argument("--history-features", type=int, default=6)
    p.add_argument("--tokens", type=int, default=24)
    p.add_argument("--vocab", type=int, default=400)
    p.add_argument("--max-seq", type=int, default=192)
    p.add_argument("--batch", type=int, default=32)
    p.add_argument("--steps", type=int, default=20)
    p.add_argument("--threads", type=int, default=2)
    a = p.parse_args()
    torch.set_num_threads(a.threads)
    torch.manual_seed(0)
    model = MicroVla(a)
    opt = torch.optim.AdamW(model.parameters(), lr=1e-4, betas=(0.9, 0.95), weight_decay=0.05)
    patches = torch.randn(a.batch, a.image_tokens, a.patch_dim) * 0.3
    history = torch.randn(a.batch, a.history_tokens, a.history_features)
    ids = (torch.arange(a.batch * a.tokens) * 2654435761 % a.vocab).view(a.batch, a.tokens)

    def step():
        logits = model(patches, history, ids)
        loss = F.cross_entropy(logits.reshape(-1, a.vocab), ids.reshape(-1))
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        opt.step()

    step()
    step()
    t = time.perf_counter()
    for _ in range(a.steps):
        step()
    s = time.perf_counter() - t
    print(json.dumps({
        "framework": f"torch {torch.__version__}",
        "threads": a.threads,
        "params": sum(x.numel() for x in model.parameters()),
        "batch": a.batch,
        "seq_len": a.image_tokens + a.history_tokens + a.tokens,
        "steps": a.steps,
        "samples_per_s": a.steps * a.batch / s,
        "ms_per_step": 1e3 * s / a.steps,
    }))


if __name__ == "__main__":
    main()
