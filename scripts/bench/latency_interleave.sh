#!/usr/bin/env bash
# Single-call latency of two gvla binaries on the same models, interleaved (A B, B A, ...):
# one JSON line per run with the load average before it (BENCHMARKS.md, "Row decoder on
# slices" and "The prefill on per-row caches").
#
#   scripts/bench/latency_interleave.sh OLD_BIN NEW_BIN DEMO_RUN [ROUNDS] > runs.jsonl
#
# DEMO_RUN is one seed's folder of `gvla demo` (models/{base,reasoner,latent}, data/{us,de}).
set -euo pipefail
OLD=${1:?OLD_BIN} NEW=${2:?NEW_BIN} RUN=${3:?DEMO_RUN} ROUNDS=${4:-3}
one() { python3 -c 'import json,sys; print(json.dumps(json.load(sys.stdin)))'; }
for r in $(seq 1 "$ROUNDS"); do
  if [ $((r % 2)) -eq 1 ]; then order="old new"; else order="new old"; fi
  for w in $order; do
    bin=$OLD; [ "$w" = new ] && bin=$NEW
    l=$(cut -d' ' -f1 /proc/loadavg)
    lat=$("$bin" train bench-latency --policy "$RUN/models/reasoner" --data "$RUN/data/de" --calls 40 2>/dev/null | one)
    echo "{\"bench\":\"latency\",\"bin\":\"$w\",\"round\":$r,\"load_before\":$l,\"run\":$lat}"
    l=$(cut -d' ' -f1 /proc/loadavg)
    zt=$("$bin" train bench-latent --teacher "$RUN/models/reasoner" --student "$RUN/models/latent" \
      --base "$RUN/models/base" --data "$RUN/data/us" --calls 40 2>/dev/null | one)
    echo "{\"bench\":\"latent\",\"bin\":\"$w\",\"round\":$r,\"load_before\":$l,\"run\":$zt}"
  done
done
