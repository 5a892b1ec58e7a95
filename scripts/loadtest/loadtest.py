#!/usr/bin/env python3
"""Bounded load test of `gvla serve` on loopback (Python standard library only).

Phase 1 (closed loop) measures the sustainable rate: `--workers` clients send back to back
for `--probe-s` seconds; throughput = 200 answers / elapsed.
Phase 2 (open loop) offers `--factor` x that rate (or `--rate`) for `--duration-s` seconds on a
fixed schedule, whatever the answers, so the server must shed load (503) instead of queueing
without bound. Pass criteria: every answer is 200 or 503, no connection error, `/healthz`
still answers 200 afterwards. Prints one JSON summary; exit status 1 when a criterion fails.

    gvla serve --write-requests req.jsonl --bench-data DATASET --bench-n 64 --policy P --governor G
    python3 scripts/loadtest/loadtest.py --url http://127.0.0.1:8080 --requests req.jsonl
"""

import argparse
import base64
import http.client
import json
import struct
import sys
import threading
import time
import urllib.parse
import zlib
from concurrent.futures import ThreadPoolExecutor

LOOPBACK = {"127.0.0.1", "localhost", "::1"}


def tiny_png(side=64):
    """A grey road image with a dark block ahead, as PNG bytes (stdlib zlib only)."""
    rows = []
    for y in range(side):
        row = bytearray([0])
        for x in range(side):
            ahead = side // 4 <= y < side // 2 and side // 3 <= x < 2 * side // 3
            row += bytes([30, 30, 110]) if ahead else bytes([90, 90, 90])
        rows.append(bytes(row))
    raw = b"".join(rows)

    def chunk(tag, data):
        body = tag + data
        return struct.pack(">I", len(data)) + body + struct.pack(">I", zlib.crc32(body) & 0xFFFFFFFF)

    ihdr = struct.pack(">IIBBBBB", side, side, 8, 2, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(raw)) + chunk(b"IEND", b"")


def request_body(image_bytes, mode, deadline_ms, speed=10.0, dt=0.25):
    history = [[-speed * dt * k, 0.0, 0.0] for k in range(9)]
    body = {"image": base64.b64encode(image_bytes).decode("ascii"), "history": history, "mode": mode}
    if deadline_ms:
        body["deadline_ms"] = deadline_ms
    return json.dumps(body).encode()


class Client:
    """One keep-alive connection per thread; reconnects after the server closes it."""

    def __init__(self, host, port, timeout_s):
        self.local = threading.local()
        self.host, self.port, self.timeout_s = host, port, timeout_s

    def post(self, path, body):
        for attempt in range(2):
            conn = getattr(self.local, "conn", None)
            if conn is None:
                conn = http.client.HTTPConnection(self.host, self.port, timeout=self.timeout_s)
                self.local.conn = conn
            try:
                t0 = time.perf_counter()
                conn.request("POST", path, body, {"Content-Type": "application/json"})
                resp = conn.getresponse()
                data = resp.read()
                return resp.status, (time.perf_counter() - t0) * 1e3, data
            except (ConnectionError, http.client.HTTPException, OSError) as exc:
                conn.close()
                self.local.conn = None
                if attempt == 1:
                    return None, 0.0, repr(exc).encode()
        return None, 0.0, b"unreachable"


class Bodies:
    """Request bodies handed out in turn, thread-safely."""

    def __init__(self, bodies):
        self.bodies, self.i, self.lock = bodies, 0, threading.Lock()

    def next(self):
        with self.lock:
            self.i += 1
            return self.bodies[self.i % len(self.bodies)]


def percentile(xs, p):
    if not xs:
        return None
    s = sorted(xs)
    k = (len(s) - 1) * p / 100.0
    lo, hi = int(k), min(int(k) + 1, len(s) - 1)
    return s[lo] + (s[hi] - s[lo]) * (k - lo)


def closed_loop(client, body, workers, seconds):
    stop = time.perf_counter() + seconds
    lat, statuses, lock = [], {}, threading.Lock()

    def worker():
        while time.perf_counter() < stop:
            status, ms, _ = client.post("/v1/plan", body.next())
            with lock:
                statuses[status] = statuses.get(status, 0) + 1
                if status == 200:
                    lat.append(ms)

    t0 = time.perf_counter()
    threads = [threading.Thread(target=worker, name=f"probe-{i}") for i in range(workers)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    elapsed = time.perf_counter() - t0
    return {"elapsed_s": elapsed, "ok_per_s": len(lat) / elapsed, "statuses": statuses,
            "p50_ms": percentile(lat, 50), "p99_ms": percentile(lat, 99)}


def open_loop(client, body, rate, seconds, threads):
    n = int(rate * seconds)
    results, lock = [], threading.Lock()
    late = []

    def one(scheduled):
        late.append(time.perf_counter() - scheduled)
        status, ms, data = client.post("/v1/plan", body.next())
        with lock:
            results.append((status, ms, data[:200] if status not in (200, 503) else b""))

    t0 = time.perf_counter()
    with ThreadPoolExecutor(max_workers=threads, thread_name_prefix="load") as pool:
        for i in range(n):
            at = t0 + i / rate
            wait = at - time.perf_counter()
            if wait > 0:
                time.sleep(wait)
            pool.submit(one, at)
    elapsed = time.perf_counter() - t0
    ok = [ms for s, ms, _ in results if s == 200]
    shed = [ms for s, ms, _ in results if s == 503]
    statuses = {}
    for s, _, _ in results:
        statuses[str(s)] = statuses.get(str(s), 0) + 1
    bad = [(s, d.decode(errors="replace")) for s, _, d in results if s not in (200, 503)]
    return {"offered_rate": rate, "requests": len(results), "elapsed_s": elapsed,
            "ok_per_s": len(ok) / elapsed, "statuses": statuses,
            "p50_ms": percentile(ok, 50), "p99_ms": percentile(ok, 99),
            "p50_503_ms": percentile(shed, 50), "p99_503_ms": percentile(shed, 99),
            "dispatch_late_p99_ms": (percentile(late, 99) or 0.0) * 1e3, "bad": bad[:5]}


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--url", default="http://127.0.0.1:8080")
    ap.add_argument("--requests", help="JSON Lines of /v1/plan bodies, sent in turn (gvla serve --write-requests)")
    ap.add_argument("--image", help="without --requests: PNG/JPEG file to send (default: a generated 64x64 PNG)")
    ap.add_argument("--mode", default="auto", choices=["auto", "fast", "slow"])
    ap.add_argument("--deadline-ms", type=float, default=None)
    ap.add_argument("--workers", type=int, default=4, help="closed-loop clients for the probe")
    ap.add_argument("--probe-s", type=float, default=10.0)
    ap.add_argument("--rate", type=float, default=None, help="offered rate; default factor x probe")
    ap.add_argument("--factor", type=float, default=2.0)
    ap.add_argument("--duration-s", type=float, default=60.0)
    ap.add_argument("--threads", type=int, default=64, help="open-loop client threads")
    ap.add_argument("--timeout-s", type=float, default=30.0)
    args = ap.parse_args()

    url = urllib.parse.urlparse(args.url)
    if url.scheme != "http" or url.hostname not in LOOPBACK:
        sys.exit(f"refusing {args.url}: this load test runs on loopback only")
    if args.duration_s > 600:
        sys.exit("refusing a load test longer than 600 s")
    port = url.port or 80
    if args.requests:
        with open(args.requests, "rb") as f:
            bodies = [line.strip() for line in f if line.strip()]
        if not bodies:
            sys.exit(f"{args.requests}: no requests")
    else:
        image = open(args.image, "rb").read() if args.image else tiny_png()
        bodies = [request_body(image, args.mode, args.deadline_ms)]
    body = Bodies(bodies)
    client = Client(url.hostname, port, args.timeout_s)

    probe = closed_loop(client, body, args.workers, args.probe_s)
    rate = args.rate or max(1.0, args.factor * probe["ok_per_s"])
    load = open_loop(client, body, rate, args.duration_s, args.threads)
    health = http.client.HTTPConnection(url.hostname, port, timeout=10)
    try:
        health.request("GET", "/healthz")
        healthy = health.getresponse().status == 200
    except OSError:
        healthy = False
    passed = healthy and not load["bad"] and set(load["statuses"]) <= {"200", "503"}
    summary = {"requests_file": args.requests, "distinct_bodies": len(body.bodies), "mode": args.mode, "probe": probe, "load": load, "healthz_after": healthy, "passed": passed}
    print(json.dumps(summary, indent=2))
    sys.exit(0 if passed else 1)


if __name__ == "__main__":
    main()
