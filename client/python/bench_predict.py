"""Python predict round trips against a running lsogp-service (a benchmark, not a test).

    python client/python/bench_predict.py --service NAME [--calls 5000] [--warmup 5000]

Learns `--warmup` arm-like samples, then times `--calls` back-to-back predicts and the same
number paced at 1 kHz; prints p50/p99/p99.9/max in µs as JSON.
"""

import argparse
import json
import math
import time

import numpy as np

from lsogp_client import Client


def arm_like(q):
    s = sum(q)
    return [math.cos(q[0]) + 0.3 * math.sin(s), math.sin(q[1]) * math.cos(q[2]),
            0.2 * math.sin(q[3] - q[4] + q[5] * q[6])]


def pct(ts):
    a = np.sort(np.asarray(ts)) * 1e6
    return {k: float(np.percentile(a, q)) for k, q in
            (("p50", 50), ("p99", 99), ("p999", 99.9))} | {"max": float(a[-1])}


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--service", required=True)
    p.add_argument("--calls", type=int, default=5000)
    p.add_argument("--warmup", type=int, default=5000)
    a = p.parse_args()
    c = Client(a.service, timeout=5.0)
    rng = np.random.default_rng(7)
    seq = 0
    for _ in range(a.warmup):
        q = rng.uniform(-1.5, 1.5, 7)
        seq = c.learn(q, arm_like(q))
    c.predict(np.zeros(7), min_learned_seq=seq)
    xs = rng.uniform(-1.5, 1.5, (1000, 7))
    out = {}
    for label, rate in (("back to back", 0.0), ("1 kHz", 1000.0)):
        ts = []
        start = time.perf_counter()
        for i in range(a.calls):
            if rate:
                due = start + i / rate
                d = due - time.perf_counter()
                if d > 0:
                    time.sleep(d)
            t = time.perf_counter()
            c.predict(xs[i % 1000])
            ts.append(time.perf_counter() - t)
        out[label] = pct(ts)
    print(json.dumps(out))


if __name__ == "__main__":
    main()
