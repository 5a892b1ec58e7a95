#!/usr/bin/env bash
# Training step, ours (candle) against PyTorch on the same architecture, interleaved
# round by round so both see the same machine state. Prints one JSON line per run with
# the size, the round and the load average just before it (issue 14: "every run listed").
#
#   scripts/torch_bench/interleave.sh [ROUNDS] [STEPS] > runs.jsonl
#
# Needs target/release/gvla (cargo build --release -p gvla; GVLA_BIN=PATH runs another
# build instead) and torch (pip install torch).
# Sizes: `full` (the full preset: width 96, 3 layers, sequence 48) and `big` (width 128,
# 4 layers, sequence 160: 16 image + 8 history + 136 tokens). Threads 2 and 1 for both.
# Ours runs at the preset's defaults (libm-free GELU, 2 gradient shards, fused attention).
# BEFORE=1 adds a third run per slot, ours as it was before the last default changed (the
# attention composed from candle ops: `"fused_attention": false`), so before/after come
# from one run. Session 10's "before" (exact GELU, one shard) is BENCHMARKS.md's record.
set -euo pipefail
cd "$(dirname "$0")/../.."
ROUNDS=${1:-5}
STEPS=${2:-15}
G=${GVLA_BIN:-target/release/gvla}
TORCH=scripts/torch_bench/bench_train.py
COMMON=(--image-tokens 16 --patch-dim 432 --batch 32 --vocab 196 --steps "$STEPS")

# The gvla bench prints pretty JSON; one line per run keeps the output JSON Lines.
one_line() { python3 -c 'import json,sys; print(json.dumps(json.load(sys.stdin)))'; }

load() { cut -d' ' -f1 /proc/loadavg; }

# emit SIZE ROUND FRAMEWORK THREADS CMD...: runs CMD, prefixes its JSON line.
emit() {
    local size=$1 round=$2 fw=$3 thr=$4
    shift 4
    local l
    l=$(load)
    local out
    out=$("$@" | tail -n 1)
    echo "{\"size\":\"$size\",\"round\":$round,\"fw\":\"$fw\",\"threads\":$thr,\"load_before\":$l,\"run\":$out}"
}

# BEFORE_BIN=PATH makes the third run another build of ours (an earlier commit's release
# binary) at its own defaults, so a code change's before/after comes from one run.
BEFORE_BIN=${BEFORE_BIN:-}
BEFORE=${BEFORE:-0}
[ -n "$BEFORE_BIN" ] && BEFORE=1
ours_full() { ours_at "$1" 24 '{}'; }
ours_big() { ours_at "$1" 136 '{"d_model":128,"n_layers":4}'; }
if [ -n "$BEFORE_BIN" ]; then
    candle_before_full() { BIN=$BEFORE_BIN ours_at "$1" 24 '{}'; }
    candle_before_big() { BIN=$BEFORE_BIN ours_at "$1" 136 '{"d_model":128,"n_layers":4}'; }
else
    candle_before_full() { ours_at "$1" 24 '{"fused_attention":false}'; }
    candle_before_big() { ours_at "$1" 136 '{"d_model":128,"n_layers":4,"fused_attention":false}'; }
fi
# ours_at THREADS TOKENS MODEL_JSON [EXTRA ARGS] (BIN: the binary, default target/release/gvla)
ours_at() {
    local thr=$1 tokens=$2 model=$3
    shift 3
    RAYON_NUM_THREADS=$thr "${BIN:-$G}" train bench-step --preset full --steps "$STEPS" --vocab 196 \
        --tokens "$tokens" --model "$model" "$@" | one_line
}
torch_full() { python3 "$TORCH" --d-model 96 --layers 3 --tokens 24 --threads "$1" "${COMMON[@]}"; }
torch_big() { python3 "$TORCH" --d-model 128 --layers 4 --tokens 136 --threads "$1" "${COMMON[@]}"; }

for r in $(seq 1 "$ROUNDS"); do
    for size in full big; do
        for thr in 2 1; do
            # Alternate who goes first so neither always runs on a warmer machine.
            if [ $((r % 2)) -eq 1 ]; then
                emit "$size" "$r" candle "$thr" "ours_$size" "$thr"
                [ "$BEFORE" = 1 ] && emit "$size" "$r" candle-before "$thr" "candle_before_$size" "$thr"
                emit "$size" "$r" torch "$thr" "torch_$size" "$thr"
            else
                emit "$size" "$r" torch "$thr" "torch_$size" "$thr"
                [ "$BEFORE" = 1 ] && emit "$size" "$r" candle-before "$thr" "candle_before_$size" "$thr"
                emit "$size" "$r" candle "$thr" "ours_$size" "$thr"
            fi
        done
    done
done
echo "{\"load_after\":$(load)}"
