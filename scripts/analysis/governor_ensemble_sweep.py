#!/usr/bin/env python3
"""How the governor's AUROC moves with its ensemble size (`GovernorConfig::members`).

For one finished full-demo seed folder: the rows the demo's `train-governor` stage reads
(the `us` training scenes with their out-of-fold errors, then the governor's fresh `us`
scenes, `scored/us_governor.parquet`), and for each member count K a governor trained with
`gvla governor train` on the run's GovernorConfig and ε_90 with `members` = K. Prints AUROC
on `us` validation (the selection set) and on `de` test (reported, never used to choose),
the governor read with numpy from its safetensors (an independent scorer of the ensemble).

Usage: python3 scripts/analysis/governor_ensemble_sweep.py RUN/seed-1 WORK [--members 1,3,5,8]
       [--also-test OTHER_RUN/seed-1] [--override '{"weight_decay": 1e-3}']
(--override: GovernorConfig fields set on top of the run's, for every count.)
Needs: numpy, pyarrow, scikit-learn; GVLA_BIN or `gvla` on PATH.
"""
import argparse
import json
import os
import sys


sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from governor_rows_sweep import aurocs, demo_governor_rows, gvla  # noqa: E402


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("run")
    ap.add_argument("work")
    ap.add_argument("--members", default="1,3,5,8")
    ap.add_argument("--also-test", action="append", default=[])
    ap.add_argument("--override", default="{}")
    a = ap.parse_args()
    gov, eps, table = demo_governor_rows(a.run, a.work)
    for k in [int(m) for m in a.members.split(",")]:
        gdir, cfg_path = f"{a.work}/governor_{k}", f"{a.work}/governor_config_{k}.json"
        with open(cfg_path, "w") as f:
            json.dump(dict(gov["config"], **json.loads(a.override), epsilon_90=eps, members=k), f)
        gvla("governor", "train", "--scored", table, "--out", gdir, "--config", cfg_path,
             "--quiet")
        seconds = json.load(open(f"{gdir}/governor.json"))["training"]["seconds"]
        out = {"run": a.run, "members": k, "override": a.override, "seconds": round(seconds, 1)}
        print(json.dumps(dict(out, **aurocs(gdir, a.run, eps, a.also_test))), flush=True)


if __name__ == "__main__":
    main()
