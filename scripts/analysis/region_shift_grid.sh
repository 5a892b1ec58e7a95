#!/usr/bin/env bash
# The paper-matched region shift (`SimConfig::region_shift`, docs/data.md "Region shift"):
# for each shift strength, a *fresh* `de` sample (scene seed 999, which no demo uses: the
# demo's `de` seeds are 1 000 004 + …) scored by the π_b of finished demo seeds, and the share
# of its decisions at or above that seed's `us` training ε_90 (the one long-tail definition).
# Only π_b's errors are read: no router, no slow policy and no test scene enter the choice.
#
#   scripts/analysis/region_shift_grid.sh OUT runs/demo/seed-1 [runs/demo/seed-2 …] > grid.md
set -euo pipefail
out=$1
shift
gvla=${GVLA_BIN:-target/release/gvla}
scenes=${SCENES:-400}
mkdir -p "$out"
echo "| region_shift | mean π_b ADE (m) | long-tail share per seed | mean share |"
echo "|---|---|---|---|"
for s in 1.0 0.75 0.5 0.25 0.0; do
  echo "{\"region_shift\": $s}" >"$out/cfg-$s.json"
  "$gvla" sim --region de --scenes "$scenes" --seed 999 --config "$out/cfg-$s.json" \
    --out "$out/de-$s" --quiet >/dev/null
  tables=()
  for seed_dir in "$@"; do
    t="$out/de-$s-$(basename "$seed_dir").parquet"
    "$gvla" score --mode fast --policy "$seed_dir/models/base" --data "$out/de-$s" \
      --out "$t" --no-progress >/dev/null
    tables+=("$t" "$seed_dir/governor/governor.json")
  done
  python3 - "$s" "${tables[@]}" <<'PY'
import json, sys
import pyarrow.parquet as pq
s, rest = sys.argv[1], sys.argv[2:]
ades, shares = [], []
for table, gov in zip(rest[::2], rest[1::2]):
    ade = pq.read_table(table, columns=["base_ade"]).column("base_ade").to_pylist()
    eps = json.load(open(gov))["epsilon_90"]
    ades.append(sum(ade) / len(ade))
    shares.append(sum(a >= eps for a in ade) / len(ade))
per = ", ".join(f"{100 * x:.1f}%" for x in shares)
print(f"| {s} | {sum(ades) / len(ades):.3f} | {per} | {100 * sum(shares) / len(shares):.1f}% |")
PY
done
