#!/usr/bin/env bash
# Server and client CPU per answered request for one closed-loop probe (BENCHMARKS.md,
# "Batched serving with the prefill on rows"): starts `gvla serve` on the models of
# interleave.sh's recipe, runs an 8 s probe of loadtest.py with CLIENTS clients, and prints
# throughput, p99, and the CPU seconds the server process and the client used.
#
#   scripts/loadtest/cpu_probe.sh WORKDIR batched|unbatched CLIENTS [SERVE FLAGS...]
#
# GVLA_BIN picks the binary (default target/release/gvla); REQ the bodies' file in WORKDIR
# (default req.jsonl; e.g. a copy with "mode":"fast" for fast decisions only).
set -euo pipefail
cd "$(dirname "$0")/../.."
W=${1:?WORKDIR} mode=${2:?MODE} clients=${3:?CLIENTS}
shift 3
G=${GVLA_BIN:-$PWD/target/release/gvla}
PORT=18091
flag=()
[ "$mode" = unbatched ] && flag=(--no-batch)
"$G" serve --policy "$W/r" --governor "$W/g" --addr "127.0.0.1:$PORT" "${flag[@]}" "$@" \
    >"$W/cpu_probe.log" 2>&1 &
pid=$!
for _ in $(seq 1 100); do
    curl -sf "http://127.0.0.1:$PORT/healthz" >/dev/null 2>&1 && break
    sleep 0.1
done
cpu() { awk '{print $14 + $15}' "/proc/$1/stat"; }
c0=$(cpu "$pid")
probe=$(mktemp)
times=$(mktemp)
/usr/bin/time -f "%U %S" -o "$times" python3 scripts/loadtest/loadtest.py \
    --url "http://127.0.0.1:$PORT" --requests "$W/${REQ:-req.jsonl}" --workers "$clients" \
    --probe-s 8 --rate 1 --duration-s 1 >"$probe"
c1=$(cpu "$pid")
kill "$pid"
wait "$pid" 2>/dev/null || true
python3 - "$c0" "$c1" "$probe" "$times" "$(getconf CLK_TCK)" <<'PY'
import json, sys
c0, c1, probe, times, tck = sys.argv[1:]
p = json.load(open(probe))["probe"]
user, sys_ = map(float, open(times).read().split()[-2:])
n = p["statuses"].get("200", 0)
server = (int(c1) - int(c0)) / int(tck)
print(f"ok/s {p['ok_per_s']:.1f} p99 {p['p99_ms']:.0f} ms, n {n}, server CPU {server:.2f} s "
      f"= {server / max(n, 1) * 1e3:.2f} ms/req, client CPU {user + sys_:.2f} s "
      f"= {(user + sys_) / max(n, 1) * 1e3:.2f} ms/req, statuses {p['statuses']}")
PY
rm -f "$probe" "$times"
