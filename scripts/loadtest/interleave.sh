#!/usr/bin/env bash
# Batched against unbatched serving, one binary, interleaved (issue 14): for each round,
# each mode (alternating which goes first) and each number of closed-loop clients, a fresh
# `gvla serve` answers an 8 s closed-loop probe of `loadtest.py`. Prints one JSON line per
# run (mode, round, clients, load average before, the probe's throughput, p50/p99, statuses).
# "Served throughput at p99 <= 500 ms" of a mode = the best probe of that round whose p99 is
# within 500 ms and that saw no 503.
#
#   scripts/loadtest/interleave.sh WORKDIR [ROUNDS] [CLIENTS...] > runs.jsonl
#
# WORKDIR must hold the models of BENCHMARKS.md's recipe (r/ reasoner, g/ governor) and the
# request bodies req.jsonl; the script builds them when absent.
set -euo pipefail
cd "$(dirname "$0")/../.."
W=${1:?WORKDIR}
ROUNDS=${2:-3}
shift $(($# < 2 ? $# : 2))
CLIENTS=("$@")
[ ${#CLIENTS[@]} -gt 0 ] || CLIENTS=(1 2 4 8 16)
G=${GVLA_BIN:-$PWD/target/release/gvla}
PORT=18090
mkdir -p "$W"

if [ ! -f "$W/req.jsonl" ]; then
    (
        cd "$W"
        "$G" sim --region us --scenes 30 --seed 5 --out us
        "$G" train base --data us --out b --preset full --epochs 2
        "$G" train reasoner --data us --out r --base b --preset full --epochs 2
        "$G" score --policy r --mode fast --data us --out s.parquet
        "$G" governor train --scored s.parquet --out g
        "$G" serve --write-requests req.jsonl --bench-data us --bench-n 64 --policy r --governor g
    ) >&2
fi

# run MODE ROUND CLIENTS: one server, one probe, one JSON line.
run() {
    local mode=$1 round=$2 clients=$3 flag=()
    [ "$mode" = unbatched ] && flag=(--no-batch)
    "$G" serve --policy "$W/r" --governor "$W/g" --addr "127.0.0.1:$PORT" "${flag[@]}" \
        >"$W/serve.log" 2>&1 &
    local pid=$!
    for _ in $(seq 1 100); do
        curl -sf "http://127.0.0.1:$PORT/healthz" >/dev/null 2>&1 && break
        sleep 0.1
    done
    local l
    l=$(cut -d' ' -f1 /proc/loadavg)
    local out
    out=$(python3 scripts/loadtest/loadtest.py --url "http://127.0.0.1:$PORT" \
        --requests "$W/req.jsonl" --workers "$clients" --probe-s 8 --rate 1 --duration-s 1 |
        python3 -c 'import json,sys; print(json.dumps(json.load(sys.stdin)["probe"]))')
    kill "$pid"
    wait "$pid" 2>/dev/null || true
    echo "{\"mode\":\"$mode\",\"round\":$round,\"clients\":$clients,\"load_before\":$l,\"probe\":$out}"
}

for r in $(seq 1 "$ROUNDS"); do
    if [ $((r % 2)) -eq 1 ]; then order=(batched unbatched); else order=(unbatched batched); fi
    for mode in "${order[@]}"; do
        for c in "${CLIENTS[@]}"; do
            run "$mode" "$r" "$c"
        done
    done
done
echo "{\"load_after\":$(cut -d' ' -f1 /proc/loadavg)}"
