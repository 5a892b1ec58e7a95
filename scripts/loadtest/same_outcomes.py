#!/usr/bin/env python3
"""Outcomes of `gvla serve` for a request file, to compare two servers (e.g. batched and
`--no-batch`): posts every body of a JSON Lines file twice, 8 at a time, to a loopback
server and writes each answer without its timings, `deadline_missed` and fallback detail
(sorted-key JSON, one line per request, in request order). Python standard library only.

    python3 scripts/loadtest/same_outcomes.py PORT req.jsonl out.jsonl
    cmp batched.jsonl unbatched.jsonl
"""
import http.client
import json
import sys
from concurrent.futures import ThreadPoolExecutor


def main():
    if len(sys.argv) != 4:
        sys.exit(__doc__)
    port, reqs, out = int(sys.argv[1]), sys.argv[2], sys.argv[3]
    with open(reqs, "rb") as f:
        bodies = [line.strip() for line in f if line.strip()]

    def one(body):
        conn = http.client.HTTPConnection("127.0.0.1", port, timeout=60)
        conn.request("POST", "/v1/plan", body, {"Content-Type": "application/json"})
        resp = conn.getresponse()
        answer = json.loads(resp.read())
        if resp.status != 200:
            sys.exit(f"status {resp.status}: {answer}")
        for key in ("timings", "deadline_missed"):
            answer.pop(key, None)
        if answer.get("fallback"):
            answer["fallback"].pop("detail", None)
        return json.dumps(answer, sort_keys=True)

    with ThreadPoolExecutor(8) as pool:
        lines = list(pool.map(one, bodies * 2))
    with open(out, "w") as f:
        f.write("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
