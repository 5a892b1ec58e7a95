#!/usr/bin/env python3
"""Tables of BENCHMARKS.md from the JSON lines of `interleave.sh`: every run, then the median
ratios per size and thread count (ours / PyTorch, and ours / before where a third run was
made).

    python3 scripts/torch_bench/summarise.py runs.jsonl
"""
import json
import statistics
import sys
from collections import defaultdict


def main(path):
    runs, after = defaultdict(dict), None
    with open(path) as f:
        for line in f:
            line = line.strip()
            if not line:
                continue
            r = json.loads(line)
            if "load_after" in r:
                after = r["load_after"]
                continue
            key = (r["size"], r["threads"], r["round"])
            runs[key][r["fw"]] = (r["run"]["samples_per_s"], r["load_before"])
    before = any("candle-before" in v for v in runs.values())
    head = "| size | threads | round | ours | " + ("ours before | " if before else "")
    head += "PyTorch | ours / PyTorch | " + ("ours / before | " if before else "") + "load before |"
    print(head)
    print("|" + "---|" * (head.count("|") - 1))
    ratios = defaultdict(lambda: defaultdict(list))
    # A slot the run did not finish (interrupted) has no row.
    runs = {k: v for k, v in runs.items() if "candle" in v and "torch" in v and (not before or "candle-before" in v)}
    for (size, thr, rnd), v in sorted(runs.items(), key=lambda kv: (kv[0][0] != "full", -kv[0][1], kv[0][2])):
        ours, torch = v["candle"][0], v["torch"][0]
        cells = [size, str(thr), str(rnd), f"{ours:.1f}"]
        if before:
            cells.append(f"{v['candle-before'][0]:.1f}")
        cells += [f"{torch:.1f}", f"{ours / torch:.2f}"]
        ratios[(size, thr)]["torch"].append(ours / torch)
        if before:
            b = v["candle-before"][0]
            cells.append(f"{ours / b:.2f}")
            ratios[(size, thr)]["before"].append(ours / b)
        loads = ", ".join(str(v[k][1]) for k in ("candle", "candle-before", "torch") if k in v)
        cells.append(loads)
        print("| " + " | ".join(cells) + " |")
    print()
    print("| size | threads | ours / PyTorch (median) |" + (" ours / before (median) |" if before else ""))
    print("|---|---|---|" + ("---|" if before else ""))
    for (size, thr), r in sorted(ratios.items(), key=lambda kv: (kv[0][0] != "full", -kv[0][1])):
        fmt = lambda xs: f"**{statistics.median(xs):.2f}×** (" + ", ".join(f"{x:.2f}" for x in xs) + ")"
        row = f"| {size} | {thr} | {fmt(r['torch'])} |"
        if before:
            row += f" {fmt(r['before'])} |"
        print(row)
    if after is not None:
        print(f"\nload average after the last run: {after}")


if __name__ == "__main__":
    main(sys.argv[1])
