#!/usr/bin/env python3
"""Shares of a served decision's CPU by phase and by operation, from a `perf` profile with
inlined frames (BENCHMARKS.md, session 24).

    perf record -F 299 --call-graph dwarf,16384 -p SERVER_PID -o perf.data -- sleep 4
    perf script -i perf.data -F ip,sym > stacks.txt
    python3 scripts/bench/profile_fold.py stacks.txt

Each sample's stack (leaf first, inlined frames included) is put in the first phase whose
marker occurs in it (prefill, decode, governor, the server's own code, tokio) and the first
operation whose marker occurs in it (attention, products, norms, GELU, cache appends,
resize, PNG, allocation, ...); the product samples are also split by the rows per block of
`ops::rows_times`. Standard library only.
"""

import collections
import re
import sys

PHASES = [
    ("prefill_rows", "prefill"),
    ("MicroBatch as gvla_policy::api::DecodeBatch>::prefill", "prefill"),
    ("decode::step", "decode"),
    ("Router>::score", "governor"),
    ("HybridBatch::step", "decode-other"),
    ("HybridBatch::admit", "admit-other"),
    ("gvla_server", "server"),
    ("tokio", "tokio"),
    ("hyper", "tokio"),
]
OPS = [
    ("attend_in", "attention"),
    ("rows_times", "products"),
    ("norm_rows", "norm"),
    ("fast_gelu", "gelu"),
    ("RowKv::append", "kv-append"),
    ("resize", "resize"),
    ("png::", "png"),
    ("fdeflate", "png"),
    ("mi_", "alloc"),
    ("memmove", "memmove"),
    ("memset", "memset"),
    ("mlp::dot", "governor-dot"),
    ("serde_json", "json"),
    ("base64", "base64"),
    ("logits", "logits"),
    ("pick", "pick"),
]
BLOCK = re.compile(r"block<[^,>]+, (\d+), (\d+), (\d+)>")


def samples(path):
    """Yields each sample's frames (symbol text), leaf first."""
    frames = []
    with open(path, encoding="utf-8", errors="replace") as f:
        for line in f:
            line = line.strip()
            if not line:
                if frames:
                    yield frames
                frames = []
            else:
                frames.append(line)
    if frames:
        yield frames


def main():
    phase, op, rows = collections.Counter(), collections.Counter(), collections.Counter()
    n = 0
    for frames in samples(sys.argv[1]):
        text = "\n".join(frames)
        p = next((name for key, name in PHASES if key in text), "other")
        o = next((name for key, name in OPS if key in text), None)
        if o is None:
            leaf = frames[0].split(" ", 1)
            o = "kernel" if leaf[0].startswith("ffffffff") else leaf[-1][:48]
        n += 1
        phase[p] += 1
        op[(p, o)] += 1
        m = BLOCK.search(text)
        if m and o == "products":
            rows[(p, int(m.group(1)))] += 1
    if n == 0:
        sys.exit(f"{sys.argv[1]}: no samples")
    print(f"samples {n}")
    for p, c in phase.most_common():
        print(f"{p:14s} {100 * c / n:5.1f}%")
    print("-- by phase and operation")
    for (p, o), c in op.most_common(30):
        print(f"{p:14s} {o:48s} {100 * c / n:5.1f}%")
    print("-- products by rows per block")
    for (p, r), c in sorted(rows.items()):
        print(f"{p:14s} R={r:<3d} {100 * c / n:5.1f}%")


if __name__ == "__main__":
    main()
