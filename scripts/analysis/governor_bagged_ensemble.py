#!/usr/bin/env python3
"""Single governor networks on different splits, and their average: the comparison behind
docs/governor.md "Ensemble" (the bagged split, tried and not kept; the seed spread of one
network).

For one finished full-demo seed folder: the rows of its `train-governor` stage, and K
one-network governors (`gvla governor train`, `members` = 1) whose config seed is the run's
seed + 1000·k — so each network's scene split *and* initialisation differ, unlike
`GovernorConfig::members`, whose networks share the split. Prints each network's AUROC on
`us` validation, `de` test and the other runs' `de` test, and the AUROC of the networks' mean
probability (computed here in numpy).

Usage: python3 scripts/analysis/governor_bagged_ensemble.py RUN/seed-1 WORK [--networks 5]
       [--also-test OTHER_RUN/seed-1]
Needs: numpy, pyarrow, scikit-learn; GVLA_BIN or `gvla` on PATH.
"""
import argparse
import json
import os
import sys

import numpy as np
from sklearn.metrics import roc_auc_score

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from governor_rows_sweep import demo_governor_rows, governor_scores, gvla, labelled  # noqa: E402


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("run")
    ap.add_argument("work")
    ap.add_argument("--networks", type=int, default=5)
    ap.add_argument("--also-test", action="append", default=[])
    a = ap.parse_args()
    gov, eps, table = demo_governor_rows(a.run, a.work)
    sets = {"us_val": labelled(f"{a.run}/scored/us_val.parquet", eps),
            "de_test": labelled(f"{a.run}/scored/de_test.parquet", eps)}
    for other in a.also_test:
        sets[f"de_test {other}"] = labelled(f"{other}/scored/de_test.parquet", eps)
    probs = {name: [] for name in sets}
    for k in range(a.networks):
        gdir, cfg_path = f"{a.work}/network_{k}", f"{a.work}/config_{k}.json"
        with open(cfg_path, "w") as f:
            json.dump(dict(gov["config"], epsilon_90=eps, members=1,
                           seed=gov["config"]["seed"] + 1000 * k), f)
        gvla("governor", "train", "--scored", table, "--out", gdir, "--config", cfg_path,
             "--quiet")
        for name, (x, _) in sets.items():
            probs[name].append(governor_scores(gdir, x))
    out = {"run": a.run}
    for name, (_, y) in sets.items():
        p = np.array(probs[name])
        out[name] = {"networks": [round(roc_auc_score(y, q), 4) for q in p],
                     "mean_probability": round(roc_auc_score(y, p.mean(0)), 4)}
    print(json.dumps(out), flush=True)


if __name__ == "__main__":
    main()
