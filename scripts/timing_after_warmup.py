#!/usr/bin/env python3
"""Throughput and latency percentiles of a timing log after a warm-up (the first frame carries the
automatic start): python scripts/timing_after_warmup.py LOG [--skip N]."""
import argparse
import json

import numpy as np

ap = argparse.ArgumentParser()
ap.add_argument("log")
ap.add_argument("--skip", type=int, default=25)
a = ap.parse_args()
rows = [json.loads(l) for l in open(a.log) if l.strip()]
frames = [r for r in rows if r.get("type") == "frame"][a.skip:]
if not frames:
    raise SystemExit("no frames after the warm-up")
e2e = np.array([r["end_to_end_ms"] for r in frames])
t_pub = np.array([r["span"]["publish"][1] for r in frames])
fps = (len(t_pub) - 1) / (t_pub[-1] - t_pub[0]) if len(t_pub) > 1 else float("nan")
out = {"frames": len(frames), "frame_sets_per_s": fps,
       "end_to_end_ms": {k: float(np.percentile(e2e, q)) for k, q in (("p50", 50), ("p99", 99))} | {"max": float(e2e.max()), "mean": float(e2e.mean())}}
for stage in ("processing", "estimation", "publish"):
    v = np.array([r["ms"][stage] for r in frames if stage in r["ms"]])
    out[stage] = {"mean": float(v.mean()), "p99": float(np.percentile(v, 99)), "max": float(v.max())}
print(json.dumps(out, indent=1))
