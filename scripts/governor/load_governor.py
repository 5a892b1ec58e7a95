#!/usr/bin/env python3
"""Load a saved governor with numpy only and score embeddings, as Rust does.

    load_governor.py GOV_DIR [EXPECTED_JSON]

GOV_DIR holds `governor.safetensors` (PyTorch nn.Linear layout: fc1.weight h x d, fc1.bias,
fc2.*, fc3.weight 1 x h, fc3.bias, and the input standardisation norm.mean, norm.std) and
`governor.json` (calibration.threshold alpha, members). r(h) = sigmoid(fc3(relu(fc2(relu(fc1((h - mean) / std))))));
an ensemble (`members` > 1 in governor.json) holds one such network per member under
`member{k}.fc1.weight` ... with one shared norm.*, and r(h) is the members' mean probability.
A decision goes to the slow policy where r(h) > alpha. With EXPECTED_JSON ({"embeddings",
"scores"}, written by crates/gvla-governor/tests/python_governor.rs), the scores are checked
against Rust's to 1e-5 (default: GOV_DIR/expected.json when it exists).
"""

import json
import struct
import sys
from pathlib import Path

import numpy as np

DTYPES = {"F32": np.float32, "F64": np.float64, "F16": np.float16, "BF16": None}


def load_safetensors(path):
    """The tensors of a safetensors file: 8-byte little-endian header length, JSON header, data."""
    raw = Path(path).read_bytes()
    (n,) = struct.unpack("<Q", raw[:8])
    header = json.loads(raw[8:8 + n])
    data = raw[8 + n:]
    out = {}
    for name, t in header.items():
        if name == "__metadata__":
            continue
        dtype = DTYPES[t["dtype"]]
        start, end = t["data_offsets"]
        out[name] = np.frombuffer(data[start:end], dtype=dtype).reshape(t["shape"]).astype(np.float32)
    return out


def governor(gov_dir):
    gov_dir = Path(gov_dir)
    t = load_safetensors(gov_dir / "governor.safetensors")
    meta = json.loads((gov_dir / "governor.json").read_text())
    alpha = meta["calibration"]["threshold"]
    members = meta.get("members", 1)
    prefixes = [""] if members == 1 else [f"member{k}." for k in range(members)]

    def score(h):
        z0 = (np.asarray(h, np.float32) - t["norm.mean"]) / t["norm.std"]
        p = []
        for m in prefixes:
            x = np.maximum(z0 @ t[m + "fc1.weight"].T + t[m + "fc1.bias"], 0)
            x = np.maximum(x @ t[m + "fc2.weight"].T + t[m + "fc2.bias"], 0)
            z = (x @ t[m + "fc3.weight"].T + t[m + "fc3.bias"])[..., 0]
            p.append(1.0 / (1.0 + np.exp(-z)))
        return np.mean(p, axis=0)

    return score, alpha


if __name__ == "__main__":
    if len(sys.argv) not in (2, 3):
        sys.exit(__doc__)
    score, alpha = governor(sys.argv[1])
    expected = Path(sys.argv[2]) if len(sys.argv) == 3 else Path(sys.argv[1]) / "expected.json"
    if expected.exists():
        e = json.loads(expected.read_text())
        got = score(np.array(e["embeddings"], np.float32))
        worst = float(np.max(np.abs(got - np.array(e["scores"], np.float32))))
        print(f"scores {np.round(got, 6).tolist()}, routed {(got > alpha).tolist()} (alpha {alpha:.6f})")
        if worst > 1e-5:
            sys.exit(f"numpy scores differ from Rust's by {worst:.3g}")
        print(f"numpy = Rust on {len(got)} embeddings (largest difference {worst:.2g})")
