#!/usr/bin/env python3
"""Reference values for the governor crate's metrics, from scikit-learn and numpy.

Writes scripts/governor/fixtures/reference.json, read by
crates/gvla-governor/tests/reference.rs. CI uses the committed JSON; rerun this only when
the fixture itself should change:  pip install numpy scikit-learn && python3 scripts/governor/make_fixtures.py
"""
import json
import pathlib

import numpy as np
from sklearn.covariance import LedoitWolf
from sklearn.metrics import roc_auc_score, roc_curve

rng = np.random.default_rng(20261213)
out = {}

# ROC / AUROC: continuous scores, then heavily tied scores (rounded), labels ~15% positive.
for name, decimals in [("continuous", None), ("tied", 1)]:
    n = 300
    y = rng.random(n) < 0.15
    s = rng.normal(size=n) + 1.2 * y
    if decimals is not None:
        s = np.round(s, decimals)
    fpr, tpr, thr = roc_curve(y, s, drop_intermediate=False)
    out[f"roc_{name}"] = {
        "scores": s.tolist(),
        "labels": y.tolist(),
        "fpr": fpr.tolist(),
        "tpr": tpr.tolist(),
        # thresholds[0] is +inf in scikit-learn >= 1.3; JSON has no inf, store the rest.
        "thresholds_finite": thr[1:].tolist(),
        "auroc": float(roc_auc_score(y, s)),
    }

# Percentiles (numpy's default linear interpolation), including ε_90 of a log-normal ADE.
ade = rng.lognormal(mean=0.8, sigma=0.6, size=257)
out["percentiles"] = {
    "values": ade.tolist(),
    "q": [0, 10, 50, 90, 99, 100],
    "p": np.percentile(ade, [0, 10, 50, 90, 99, 100]).tolist(),
}

# Mahalanobis with Ledoit–Wolf shrinkage: correlated training data, test points elsewhere.
d, n = 12, 150
a = rng.normal(size=(d, d)) / np.sqrt(d)
x = (rng.normal(size=(n, d)) @ a.T + 0.3).astype(np.float32)
t = (rng.normal(size=(25, d)) * 1.5 + 0.5).astype(np.float32)
lw = LedoitWolf().fit(x.astype(np.float64))
out["mahalanobis"] = {
    "train": x.tolist(),
    "test": t.tolist(),
    "shrinkage": float(lw.shrinkage_),
    "sq_dist": lw.mahalanobis(t.astype(np.float64)).tolist(),
}

# AESOP-style kNN cosine score: 1 - mean of the k largest cosine similarities to the bank.
bank = rng.normal(size=(60, 8)).astype(np.float32)
q = rng.normal(size=(10, 8)).astype(np.float32)
k = 5
bn = bank / np.linalg.norm(bank, axis=1, keepdims=True)
qn = q / np.linalg.norm(q, axis=1, keepdims=True)
sims = qn @ bn.T
top = -np.sort(-sims, axis=1)[:, :k]
out["aesop"] = {"bank": bank.tolist(), "queries": q.tolist(), "k": k, "score": (1 - top.mean(axis=1)).tolist()}

path = pathlib.Path(__file__).parent / "fixtures" / "reference.json"
path.write_text(json.dumps(out, indent=1) + "\n")
print(f"wrote {path}")
