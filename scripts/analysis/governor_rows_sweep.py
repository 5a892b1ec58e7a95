#!/usr/bin/env python3
"""How the governor's AUROC grows with its fresh `us` scenes (`DemoConfig::governor_scenes`).

For one finished full-demo seed folder: draws the scenes after the training region's
(`gvla sim --first-scene us_scenes`, the run's seed and generator config: the scenes the
demo's `score-governor-scenes` stage draws), scores them with the run's deployed π_b
(`gvla score --mode fast`), and for each count N trains the governor exactly as the demo's
`train-governor` stage does (the run's GovernorConfig and ε_90; rows = the training scenes
with their out-of-fold errors, then the first N fresh scenes) with `gvla governor train`.
Prints AUROC on `us` validation (the selection set) and on `de` test (reported, never used to
choose), the governor read with numpy from its safetensors.

Usage: python3 scripts/analysis/governor_rows_sweep.py RUN/seed-1 WORK [--counts 0,800,...]
       [--also-test OTHER_RUN/seed-1]
Needs: numpy, pyarrow, scikit-learn (for roc_auc_score); GVLA_BIN or `gvla` on PATH.
"""
import argparse
import json
import os
import subprocess
import sys

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq
from sklearn.metrics import roc_auc_score

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "governor"))
import load_governor  # noqa: E402

GVLA = os.environ.get("GVLA_BIN", "gvla")


def gvla(*args):
    subprocess.run([GVLA, *map(str, args)], check=True, stdout=subprocess.DEVNULL)


def governor_scores(gdir, x):
    """The governor's probabilities (an ensemble's: its members' mean), by the numpy reader
    that is checked against Rust (scripts/governor/load_governor.py)."""
    return load_governor.governor(gdir)[0](x)


def embeddings(table):
    """A table's `embedding` column as a float32 matrix."""
    return np.asarray(table["embedding"].to_pylist(), dtype=np.float32)


def labelled(source, eps):
    """Embeddings and eq.-10 labels (base ADE ≥ ε_90) of a scored table or its path."""
    t = pq.read_table(source, columns=["embedding", "base_ade"]) if isinstance(source, str) \
        else source
    return embeddings(t), np.asarray(t["base_ade"].to_pylist()) >= eps


def auroc(gdir, table, eps):
    x, y = labelled(table, eps)
    return roc_auc_score(y, governor_scores(gdir, x))


def aurocs(gdir, run, eps, also_test):
    """AUROC on `us` validation (the selection set), on `de` test and on each other run's
    `de` test (reported, never used to choose), rounded for printing."""
    out = {"us_val_auroc": auroc(gdir, f"{run}/scored/us_val.parquet", eps),
           "de_test_auroc": auroc(gdir, f"{run}/scored/de_test.parquet", eps)}
    for other in also_test:
        out[f"de_test_auroc {other}"] = auroc(gdir, f"{other}/scored/de_test.parquet", eps)
    return {k: round(v, 4) for k, v in out.items()}


def training_rows(run):
    """The training scenes' rows as the demo's governor reads them: the deployed π_b's
    embeddings with the out-of-fold errors."""
    fast = pq.read_table(f"{run}/scored/us_fast.parquet")
    oof = pq.read_table(f"{run}/scored/us_oof.parquet", columns=["decision_id", "base_ade"])
    err = dict(zip(oof["decision_id"].to_pylist(), oof["base_ade"].to_pylist()))
    t = fast.filter(pc.is_in(fast["decision_id"], value_set=oof["decision_id"]))
    ade = pa.array([err[d] for d in t["decision_id"].to_pylist()], pa.float64())
    return t.set_column(t.schema.get_field_index("base_ade"), "base_ade", ade)


def demo_governor_rows(run, work):
    """The rows of a finished demo's `train-governor` stage (training scenes with their
    out-of-fold errors, then the governor's fresh scenes) written once to WORK/rows.parquet;
    returns (the run's governor.json, its ε_90, that table's path)."""
    os.makedirs(work, exist_ok=True)
    gov = json.load(open(f"{run}/governor/governor.json"))
    table = f"{work}/rows.parquet"
    if not os.path.exists(table):
        pq.write_table(governor_rows(run), table)
    return gov, gov["epsilon_90"], table


def governor_rows(run):
    """The rows of a finished demo's `train-governor` stage: the training scenes with their
    out-of-fold errors, then the governor's fresh `us` scenes."""
    base = training_rows(run)
    extra = pq.read_table(f"{run}/scored/us_governor.parquet").cast(base.schema)
    return pa.concat_tables([base, extra])


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("run")
    ap.add_argument("work")
    ap.add_argument("--counts", default="0,800,1600,3200,4800")
    ap.add_argument("--also-test", action="append", default=[],
                    help="another run folder of the same models (e.g. another region shift) "
                         "whose de test split is scored too")
    a = ap.parse_args()
    counts = [int(c) for c in a.counts.split(",")]
    os.makedirs(a.work, exist_ok=True)
    cfg = json.load(open(f"{a.run}/demo_config.json"))
    gov = json.load(open(f"{a.run}/governor/governor.json"))
    eps = gov["epsilon_90"]
    gcfg = dict(gov["config"], epsilon_90=eps)
    with open(f"{a.work}/governor_config.json", "w") as f:
        json.dump(gcfg, f)
    sim = dict(cfg["sim"])
    sim.pop("region_shift", None)  # `us` scenes do not depend on it
    with open(f"{a.work}/sim.json", "w") as f:
        json.dump(sim, f)
    fresh_table = f"{a.work}/fresh.parquet"
    if max(counts) > 0 and not os.path.exists(fresh_table):
        data = f"{a.work}/fresh"
        gvla("sim", "--region", "us", "--scenes", max(counts), "--first-scene", cfg["us_scenes"],
             "--seed", cfg["seed"], "--config", f"{a.work}/sim.json", "--out", data, "--quiet")
        gvla("score", "--policy", f"{a.run}/models/base", "--mode", "fast", "--data", data,
             "--out", fresh_table)
    base = training_rows(a.run)
    fresh = pq.read_table(fresh_table).cast(base.schema) if max(counts) > 0 else None
    first = cfg["us_scenes"]
    for n in counts:
        parts = [base]
        if n > 0:
            scene_index = pc.cast(pc.utf8_slice_codeunits(fresh["scene_id"], 3), pa.int64())
            parts.append(fresh.filter(pc.less(scene_index, first + n)))
        rows = pa.concat_tables(parts)
        table, gdir = f"{a.work}/rows_{n}.parquet", f"{a.work}/governor_{n}"
        pq.write_table(rows, table)
        gvla("governor", "train", "--scored", table, "--out", gdir,
             "--config", f"{a.work}/governor_config.json", "--quiet")
        out = {"run": a.run, "governor_scenes": n, "rows": rows.num_rows}
        print(json.dumps(dict(out, **aurocs(gdir, a.run, eps, a.also_test))), flush=True)


if __name__ == "__main__":
    main()
