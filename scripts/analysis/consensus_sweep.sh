#!/usr/bin/env bash
# The slow mode's consensus (docs/policy.md, "Slow mode: the consensus of sampled chains")
# against one greedy chain, on the models of one finished demo seed: for each sample count K
# and combination, a copy of the seed's reasoner with that `consensus` in its policy.json,
# scored against the seed's π_b on `us` validation (the demo's scene split) and on all of
# `de`; the long tail is the seed's `us` training ε_90 (governor.json).
#
#   scripts/analysis/consensus_sweep.sh runs/demo/seed-1 /tmp/sweep [SEED] > table.md
# (SEED: the demo seed, which seeds its scene split; 0.15 of the scenes are validation, as in
# the full preset)
set -euo pipefail
seed_dir=$1
out=$2
split_seed=${3:-1}
gvla=${GVLA_BIN:-target/release/gvla}
mkdir -p "$out"
eps=$(python3 -c "import json,sys; print(json.load(open(sys.argv[1]))['epsilon_90'])" \
  "$seed_dir/governor/governor.json")
for spec in "1 mean" "5 medoid" "5 mean" "8 medoid" "8 mean"; do
  read -r k combine <<<"$spec"
  r="$out/reasoner-k$k-$combine"
  rm -rf "$r" && mkdir -p "$r"
  find "$seed_dir/models/reasoner" -maxdepth 1 -type f -exec cp {} "$r/" \;
  python3 - "$r/policy.json" "$k" "$combine" <<'PY'
import json, sys
path, k, combine = sys.argv[1], int(sys.argv[2]), sys.argv[3]
meta = json.load(open(path))
meta["consensus"] = {"samples": k, "temperature": 1.0, "combine": combine}
json.dump(meta, open(path, "w"), indent=2)
PY
  "$gvla" score --policy "$seed_dir/models/base" --slow-policy "$r" --mode both \
    --data "$seed_dir/data/us" --split val --val-frac 0.15 --split-seed "$split_seed" \
    --epsilon-90 "$eps" \
    --no-progress --fresh --out "$out/us-k$k-$combine.parquet" >/dev/null
  "$gvla" score --policy "$seed_dir/models/base" --slow-policy "$r" --mode both \
    --data "$seed_dir/data/de" --epsilon-90 "$eps" \
    --no-progress --fresh --out "$out/de-k$k-$combine.parquet" >/dev/null
done
python3 - "$out" <<'PY'
import json, sys
out = sys.argv[1]
print("| slow decoding | `us` val, all | `us` val, long tail | `de`, all | `de`, long tail | `de` slow parse |")
print("|---|---|---|---|---|---|")
for spec in ["1 mean", "5 medoid", "5 mean", "8 medoid", "8 mean"]:
    k, c = spec.split()
    cells = []
    for region in ["us", "de"]:
        s = json.load(open(f"{out}/{region}-k{k}-{c}.summary.json"))
        rel = lambda a, b: f"{100 * (a / b - 1):+.1f} %"
        cells += [rel(s["slow_ade_mean"], s["base_ade_mean"]),
                  rel(s["long_tail_slow_ade"], s["long_tail_base_ade"])]
    name = "one greedy chain" if k == "1" else f"K = {k}, {c}"
    print(f"| {name} | " + " | ".join(cells) + f" | {100 * s.get('slow_parse_rate', float('nan')):.1f} % |")
PY
