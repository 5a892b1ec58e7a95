#!/usr/bin/env python3
"""Would Table I's Mahalanobis detector gain as much as the governor from the governor scenes?

For each finished full-demo seed folder RUN/seed-S: fits scikit-learn's LedoitWolf (the
estimator `gvla_governor::Mahalanobis` follows) on π_b's embeddings of the `us` training scenes
(the rows Table I's detector uses), then on those plus the governor's fresh scenes
(`scored/us_governor.parquet`), and prints the Mahalanobis distance's AUROC on the run's `de`
test split under the governor's ε_90. AUROC is threshold-free, so no calibration is involved.

Usage: python3 scripts/analysis/mahalanobis_rows.py RUN [--seeds 1,2,3]
Needs: numpy, pyarrow, scikit-learn.
"""
import argparse
import json

import numpy as np
import pyarrow.parquet as pq
from sklearn.covariance import LedoitWolf
from sklearn.metrics import roc_auc_score


def embeddings(path, keep=None):
    t = pq.read_table(path, columns=["decision_id", "embedding", "base_ade"]).to_pydict()
    rows = [i for i, d in enumerate(t["decision_id"]) if keep is None or d in keep]
    x = np.asarray([t["embedding"][i] for i in rows], dtype=np.float64)
    return x, np.asarray([t["base_ade"][i] for i in rows])


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("run")
    ap.add_argument("--seeds", default="1,2,3")
    a = ap.parse_args()
    for s in a.seeds.split(","):
        run = f"{a.run}/seed-{s}"
        eps = json.load(open(f"{run}/governor/governor.json"))["epsilon_90"]
        oof = pq.read_table(f"{run}/scored/us_oof.parquet", columns=["decision_id"])
        train, _ = embeddings(f"{run}/scored/us_fast.parquet", set(oof["decision_id"].to_pylist()))
        fresh, _ = embeddings(f"{run}/scored/us_governor.parquet")
        test, ade = embeddings(f"{run}/scored/de_test.parquet")
        y = ade >= eps
        out = {"run": run}
        for name, x in (("training scenes", train), ("+ governor scenes", np.vstack([train, fresh]))):
            out[name] = round(roc_auc_score(y, LedoitWolf().fit(x).mahalanobis(test)), 4)
        print(json.dumps(out))


if __name__ == "__main__":
    main()
