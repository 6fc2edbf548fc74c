#!/usr/bin/env python3
"""Soak test: a long looped replay through the whole daemon pipeline, sampling memory and latency.

Renders a tiny synthetic recording (trackerd.sim.synth; default 3 cameras at 80x45, 50 frames), then
replays it in a loop through :func:`trackerd.daemon.runner.run_pipeline` -- acquisition threads, ring
buffer, processing pool, PSO on the CPU (default 16 particles x 2 iterations), ZeroMQ publisher,
poses.jsonl and the timing log, exactly what ``trackerd replay --loop --speed max`` runs -- for
``--frames`` frame sets (default 20,000). Every ``--every`` frame sets it records:

* RSS (``VmRSS`` from /proc/self/status; no psutil needed), open file descriptors, threads;
* p50/p99 of the pipeline latency of the window (first frame of the set received -> estimate done,
  ``time.monotonic()``) and of the estimation stage alone; the window's frame rate.

At the end: RSS growth after the warm-up (target < 10 MB), its slope in MB/h, and the drift of p50/p99
between the first window after warm-up and the last one. ``--json`` writes every sample and the
summary; the summary also goes to stdout as a Markdown table (docs/reliability.md).

    nice -n 10 python scripts/soak.py --frames 20000 --json docs/soak.json
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
BVH = ROOT / "trackerd" / "data" / "cmu_131_01.bvh"


def rss_mb() -> float:
    """Resident set size of this process in MiB (VmRSS), from /proc/self/status."""
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    return float("nan")


def count_fds() -> int:
    try:
        return len(os.listdir("/proc/self/fd"))
    except OSError:
        return -1


def _size(s: str) -> tuple[int, int]:
    w, h = s.lower().split("x")
    return int(w), int(h)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=20000, help="frame sets to replay (default 20000)")
    ap.add_argument("--every", type=int, default=1000, help="sample every N frame sets")
    ap.add_argument("--warmup", type=int, default=2000, help="frame sets before the RSS baseline")
    ap.add_argument("--size", type=_size, default=(80, 45), help="camera and tracking size WxH")
    ap.add_argument("--cameras", type=int, default=3)
    ap.add_argument("--rec-frames", type=int, default=50, help="length of the looped recording")
    ap.add_argument("--particles", type=int, default=16)
    ap.add_argument("--iterations", type=int, default=2)
    ap.add_argument("--work", default=None, help="work folder (recording, poses, timing log)")
    ap.add_argument("--no-files", action="store_true", help="do not write poses.jsonl / the timing log")
    ap.add_argument("--json", default=None, help="write samples and summary here")
    args = ap.parse_args(argv)

    import logging
    logging.basicConfig(level=logging.WARNING, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    from trackerd.config import config_from_dict
    from trackerd.daemon.runner import run_pipeline
    from trackerd.sim.synth import synthesize

    work = Path(args.work) if args.work else Path(tempfile.mkdtemp(prefix="trackerd-soak-"))
    work.mkdir(parents=True, exist_ok=True)
    rec = work / "rec"
    if not (rec / "manifest.yaml").exists():
        synthesize(BVH, rec, cameras=args.cameras, size=args.size, fps=25.0, frames=args.rec_frames, noise=1.0)
    for f in ("poses.jsonl", "timing.jsonl"):
        (work / f).unlink(missing_ok=True)
    doc = {
        "recording": str(rec),
        "sources": {"pacing": "max", "loop": True, "max_frames": args.frames},
        "ring_buffer": {"policy": "lossless", "capacity": 4},
        "devices": {"use": ["cpu"]},
        "tracker": {"particles": args.particles, "iterations": args.iterations, "seed": 1,
                    "advanced": {"init_particles": 24, "init_iterations": 2, "init_rounds": 1, "init_headings": 1}},
        "body": {"preset": "recording"},
        "processing": {"tracking_size": list(args.size), "workers": 2},
        "publisher": {"endpoint": "tcp://127.0.0.1:*"},
    }
    if not args.no_files:
        doc["publisher"]["poses_jsonl"] = str(work / "poses.jsonl")
        doc["timing"] = {"log": str(work / "timing.jsonl")}
    cfg = config_from_dict(doc, source="<soak>")

    samples: list[dict] = []
    lat: list[float] = []
    est_ms: list[float] = []
    states: dict[str, int] = {}
    lock = threading.Lock()
    t_start = time.monotonic()
    last = {"t": t_start, "n": 0}
    n = {"frames": 0}

    def on_estimate(est, fs):
        now = time.monotonic()
        first_rx = fs.t_assembled - fs.timings.get("acquisition", 0.0) / 1000.0
        with lock:
            n["frames"] += 1
            k = n["frames"]
            lat.append((now - first_rx) * 1000.0)
            est_ms.append(float(est.timings.get("estimation", est.timings.get("pso", 0.0))))
            states[est.tracking_state] = states.get(est.tracking_state, 0) + 1
            if k % args.every == 0:
                a, e = np.asarray(lat), np.asarray(est_ms)
                smp = {"frames": k, "t_s": round(now - t_start, 2), "rss_mb": round(rss_mb(), 2),
                       "fds": count_fds(), "threads": threading.active_count(),
                       "p50_ms": round(float(np.percentile(a, 50)), 3), "p99_ms": round(float(np.percentile(a, 99)), 3),
                       "est_p50_ms": round(float(np.percentile(e, 50)), 3),
                       "est_p99_ms": round(float(np.percentile(e, 99)), 3),
                       "fps": round((k - last["n"]) / max(1e-9, now - last["t"]), 1)}
                samples.append(smp)
                last.update(t=now, n=k)
                lat.clear()
                est_ms.clear()
                print(json.dumps(smp), flush=True)

    rss0 = rss_mb()
    res = run_pipeline(cfg, on_estimate=on_estimate, notify=False, stop_timeout=5.0)
    st = res.stats
    post = [s for s in samples if s["frames"] > args.warmup] or samples
    summary = {
        "frames": st.produced, "tracked": st.tracked, "published": st.published, "drops_total": st.drops_total,
        "reason": res.reason, "elapsed_s": round(time.monotonic() - t_start, 1), "rss_start_mb": round(rss0, 2),
        "size": list(args.size), "cameras": args.cameras, "particles": args.particles, "iterations": args.iterations,
        "tracking_states": states, "warmup_frames": args.warmup, "every": args.every,
    }
    if post:
        h = (post[-1]["t_s"] - post[0]["t_s"]) / 3600.0
        growth = post[-1]["rss_mb"] - post[0]["rss_mb"]
        summary.update({
            "rss_after_warmup_mb": post[0]["rss_mb"], "rss_end_mb": post[-1]["rss_mb"],
            "rss_max_mb": max(s["rss_mb"] for s in post), "rss_growth_mb": round(growth, 2),
            "rss_slope_mb_per_h": round(growth / h, 2) if h > 0 else None,
            "fds": [post[0]["fds"], post[-1]["fds"]], "threads": [post[0]["threads"], post[-1]["threads"]],
            "p50_ms": [post[0]["p50_ms"], post[-1]["p50_ms"]], "p99_ms": [post[0]["p99_ms"], post[-1]["p99_ms"]],
            "est_p99_ms": [post[0]["est_p99_ms"], post[-1]["est_p99_ms"]],
            "fps_mean": round(float(np.mean([s["fps"] for s in post])), 1),
            "rss_target_met": growth < 10.0,
        })
    out = {"summary": summary, "samples": samples, **{k: summary[k] for k in ("frames", "tracked", "drops_total")}}
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1))
    print("\n| frames | t (s) | RSS (MB) | fds | threads | fps | latency p50 / p99 (ms) | estimation p50 / p99 (ms) |")
    print("|---|---|---|---|---|---|---|---|")
    for s in samples:
        print(f"| {s['frames']} | {s['t_s']} | {s['rss_mb']} | {s['fds']} | {s['threads']} | {s['fps']} | "
              f"{s['p50_ms']} / {s['p99_ms']} | {s['est_p50_ms']} / {s['est_p99_ms']} |")
    print("\n" + json.dumps(summary, indent=1))
    return 0 if res.reason == "eos" and st.tracked == st.produced else 1


if __name__ == "__main__":
    sys.exit(main())
