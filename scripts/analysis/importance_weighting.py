#!/usr/bin/env python3
"""Covariate-shift reweighting of the governor's rows toward unlabelled `de` traffic: tried,
not kept (docs/governor.md "Ensemble", tried and not kept).

For one finished full-demo seed folder: the rows of its `train-governor` stage (training
scenes with out-of-fold errors + the governor's fresh `us` scenes), a domain classifier
(logistic regression, standardised embeddings) of those rows against the embeddings of the
*unlabelled* `de` calibration split, importance weights w = p / (1 − p) · n_us / n_de (clipped
at their 99th percentile, mean 1), and two independent classifiers (scikit-learn gradient
boosting and logistic regression) fitted on the eq.-10 labels with and without the weights.
Prints `de` test AUROC for each pair and the weights' effective sample size (share of rows).

Usage: python3 scripts/analysis/importance_weighting.py RUN/seed-1 [RUN/seed-2 ...]
Needs: numpy, pyarrow, scikit-learn.
"""
import json
import os
import sys

import numpy as np
import pyarrow.parquet as pq
from sklearn.ensemble import HistGradientBoostingClassifier
from sklearn.linear_model import LogisticRegression
from sklearn.metrics import roc_auc_score
from sklearn.preprocessing import StandardScaler

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from governor_rows_sweep import embeddings, governor_rows, labelled  # noqa: E402


def one_run(run):
    eps = json.load(open(f"{run}/governor/governor.json"))["epsilon_90"]
    x, y = labelled(governor_rows(run), eps)
    xc = embeddings(pq.read_table(f"{run}/scored/de_cal.parquet", columns=["embedding"]))
    xt, yt = labelled(f"{run}/scored/de_test.parquet", eps)
    sc = StandardScaler().fit(np.vstack([x, xc]))
    z, zc, zt = sc.transform(x), sc.transform(xc), sc.transform(xt)
    dom = LogisticRegression(C=0.1, max_iter=2000).fit(
        np.vstack([z, zc]), np.r_[np.zeros(len(z)), np.ones(len(zc))])
    p = dom.predict_proba(z)[:, 1]
    w = p / (1 - p) * len(z) / len(zc)
    w = np.clip(w, 0, np.quantile(w, 0.99))
    w /= w.mean()
    out = {"run": run, "effective_share": round(float(w.sum() ** 2 / (w ** 2).sum() / len(w)), 3)}
    for name, make in [("gradient_boosting", lambda: HistGradientBoostingClassifier(max_iter=200, random_state=0)),
                       ("logistic", lambda: LogisticRegression(C=0.1, max_iter=3000))]:
        plain = make().fit(z, y).predict_proba(zt)[:, 1]
        weighted = make().fit(z, y, sample_weight=w).predict_proba(zt)[:, 1]
        out[name] = {"unweighted": round(roc_auc_score(yt, plain), 4),
                     "weighted": round(roc_auc_score(yt, weighted), 4)}
    print(json.dumps(out), flush=True)


if __name__ == "__main__":
    if len(sys.argv) < 2:
        sys.exit(__doc__)
    for r in sys.argv[1:]:
        one_run(r)
