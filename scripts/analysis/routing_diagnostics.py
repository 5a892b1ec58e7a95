#!/usr/bin/env python3
"""Routing diagnostics for one full-demo run folder (issue 9's "measured reason" numbers).

Reads the run's scored tables (us_fast, us_oof, us_val, de_cal, de_test) and prints:

1. How much failure signal the base policy's terminal embedding carries, measured with
   independent classifiers (scikit-learn logistic regression, MLP, gradient boosting) trained
   on the same rows and labels as the governor: y = [ADE >= eps_90], eps_90 = the in-sample
   90th percentile of the deployed base's ADE on its training scenes (the one long-tail rule),
   with labels from the in-sample errors and from the out-of-fold errors. AUROC / AUPRC on
   us validation, de calibration and de test. If these land where the Rust governor lands,
   the ceiling is the embedding, not the governor's training.
2. Per long-tail event kind: n, mean base and slow ADE on us validation and de test.
3. The cost/gain ratio of a slow call: mean extra ADE on mundane decisions over the mean
   gain on long-tail ones (the paper's 0.78 m / 2.12 m = 0.37).

Usage: python3 scripts/analysis/routing_diagnostics.py runs/full-s1 [--seed 0]
Needs: numpy, pyarrow, scikit-learn (no torch).
"""
import argparse

import numpy as np
import pyarrow.parquet as pq
from sklearn.ensemble import HistGradientBoostingClassifier
from sklearn.linear_model import LogisticRegression
from sklearn.metrics import average_precision_score, roc_auc_score
from sklearn.neural_network import MLPClassifier


def load(run, name):
    return pq.read_table(f"{run}/scored/{name}.parquet").to_pydict()


def arr(t, key):
    return np.asarray(t[key], dtype=np.float64)


def classifiers(seed):
    return {
        "logistic C=1": LogisticRegression(C=1.0, max_iter=3000),
        "MLP 64x64": MLPClassifier((64, 64), alpha=1e-3, max_iter=300,
                                   early_stopping=True, random_state=seed),
        "grad. boosting": HistGradientBoostingClassifier(max_iter=300, learning_rate=0.05,
                                                         random_state=seed),
    }


def ceiling(run, seed):
    fast, oof = load(run, "us_fast"), load(run, "us_oof")
    index = {d: i for i, d in enumerate(fast["decision_id"])}
    rows = [index[d] for d in oof["decision_id"]]
    x_all = arr(fast, "embedding")
    x = x_all[rows]
    in_sample = arr(fast, "base_ade")[rows]
    eps = float(np.percentile(in_sample, 90))
    mu, sd = x.mean(0), x.std(0) + 1e-6
    tests = {n: load(run, n) for n in ("us_val", "de_cal", "de_test")}
    print(f"eps_90 (in-sample, training scenes) = {eps:.3f} m; "
          f"long-tail share: " + ", ".join(
              f"{n} {np.mean(arr(t, 'base_ade') >= eps):.1%}" for n, t in tests.items()))
    print("labels      classifier        " + "  ".join(f"{n:>15}" for n in tests))
    for label, ade in (("in-sample", in_sample), ("out-of-fold", arr(oof, "base_ade"))):
        y = ade >= eps
        for name, clf in classifiers(seed).items():
            clf.fit((x - mu) / sd, y)
            cells = []
            for t in tests.values():
                p = clf.predict_proba((arr(t, "embedding") - mu) / sd)[:, 1]
                yt = arr(t, "base_ade") >= eps
                cells.append(f"{roc_auc_score(yt, p):.3f}/{average_precision_score(yt, p):.3f}")
            print(f"{label:11} {name:16} " + "  ".join(f"{c:>15}" for c in cells))
    return eps, tests


def per_event(tests):
    for name in ("us_val", "de_test"):
        t = tests[name]
        ev = np.asarray(t["event"])
        b, s = arr(t, "base_ade"), arr(t, "slow_ade")
        print(f"{name}: event  n  base->slow ADE (m)")
        for e in sorted(set(ev)):
            m = ev == e
            print(f"  {e:22} {m.sum():5d}  {b[m].mean():6.2f} -> {s[m].mean():6.2f}")


def cost_gain(tests, eps):
    for name in ("us_val", "de_test"):
        t = tests[name]
        b, s = arr(t, "base_ade"), arr(t, "slow_ade")
        tail = b >= eps
        cost = (s - b)[~tail].mean()
        gain = (b - s)[tail].mean()
        print(f"{name}: slow call costs {cost:+.3f} m on mundane decisions, gains {gain:+.3f} m "
              f"on the long tail; ratio {cost / gain if gain > 0 else float('inf'):.2f}")


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("run")
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args()
    eps, tests = ceiling(a.run, a.seed)
    per_event(tests)
    cost_gain(tests, eps)


if __name__ == "__main__":
    main()
