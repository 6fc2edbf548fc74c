#!/usr/bin/env python
"""Benchmark the image-processing stage: frame sets per second with 1..N pool workers.

Synthetic scene per camera: a textured plate, a filled ellipse (the subject) and a darker shadow
patch with sensor noise, at the input size; processed at the tracking size with the default
ProcessingConfig (static plate, shadow suppression, open/close, largest component, silhouette edges,
distance map).

    python scripts/bench_processing.py --cameras 4 --input-size 960x540 --tracking-size 480x270 \
        --workers 1 2 --num-frames 200

Prints one line per worker count (ms per frame set, sets/s, speed-up over the first worker count,
CPU seconds per wall second: ~N when N workers really run in parallel) and the per-stage
times of one camera; ``--json PATH`` also writes them.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time

import cv2
import numpy as np

from trackerd.imaging.processing import ProcessingConfig, ProcessingPool
from trackerd.records import FrameSet


def size(s: str) -> tuple[int, int]:
    try:
        w, h = s.lower().split("x")
        return int(w), int(h)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected WIDTHxHEIGHT such as 960x540, got {s!r}") from None


def scene(w: int, h: int, cam: int, n_frames: int, rng) -> tuple[np.ndarray, list[np.ndarray]]:
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    plate = np.dstack([60 + 120 * xx / w, 80 + 100 * yy / h, 170 - 60 * xx / w]) + rng.uniform(0, 20, (h, w, 3))
    plate = cv2.GaussianBlur(np.clip(plate, 0, 255).astype(np.uint8), (5, 5), 0)
    frames = []
    for i in range(min(n_frames, 8)):         # a few distinct frames, cycled
        f = plate.astype(np.float32)
        f[int(0.7 * h):int(0.98 * h), int(0.3 * w):int(0.7 * w)] *= 0.6
        cx = int(w * (0.35 + 0.3 * i / 8 + 0.02 * cam))
        cv2.ellipse(f, (cx, h // 2), (w // 10, int(h * 0.4)), 0, 0, 360, (40, 200, 60), -1)
        f += rng.normal(0, 3, f.shape)
        frames.append(np.clip(f, 0, 255).astype(np.uint8))
    return plate, frames


def recording_scene(folder: str, n_frames: int):
    """Plates and the first frames (at most 60 per camera, cycled) of a recording's cameras."""
    from trackerd.formats.recording import Recording
    rec = Recording.open(folder)
    plates = rec.backgrounds()
    frames = []
    for e in rec.entries:
        cap = cv2.VideoCapture(str(e.video))
        fr = []
        while len(fr) < min(n_frames, 60):
            ok, im = cap.read()
            if not ok:
                break
            fr.append(im)
        cap.release()
        if not fr:
            raise SystemExit(f"{e.video}: no frames could be decoded")
        frames.append(fr)
    return plates, frames


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--cameras", type=int, default=4)
    ap.add_argument("--input-size", type=size, default=(960, 540))
    ap.add_argument("--tracking-size", type=size, default=(480, 270))
    ap.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--num-frames", type=int, default=200, help="frame sets per measurement")
    ap.add_argument("--repeats", type=int, default=3, help="measurements per worker count (best kept)")
    ap.add_argument("--json", help="also write the results to this file")
    ap.add_argument("--processing", default="{}", metavar="JSON",
                    help='extra image-processing fields, e.g. \'{"edge_method": "silhouette+canny"}\'')
    ap.add_argument("--recording", help="use the frames and plates of this recording (its cameras and size) "
                    "instead of the synthetic scene")
    args = ap.parse_args(argv)
    if args.cameras < 1 or args.num_frames < 1 or min(args.workers) < 1:
        ap.error("--cameras, --num-frames and --workers must be >= 1")

    rng = np.random.default_rng(0)
    if args.recording:
        plates, frames = recording_scene(args.recording, args.num_frames)
        args.cameras = len(frames)
        args.input_size = (frames[0][0].shape[1], frames[0][0].shape[0])
    else:
        plates, frames = zip(*(scene(*args.input_size, c, args.num_frames, rng) for c in range(args.cameras)))
    w, h = args.input_size
    try:
        extra = json.loads(args.processing)
    except json.JSONDecodeError as e:
        ap.error(f"--processing: invalid JSON ({e})")
    cfg = ProcessingConfig.from_dict({"tracking_size": list(args.tracking_size), **extra}, source="--processing")
    results = {"recording": args.recording, "cameras": args.cameras, "input_size": list(args.input_size),
               "tracking_size": list(args.tracking_size), "num_frames": args.num_frames, "processing": extra,
               "cpu_count": os.cpu_count(), "opencv": cv2.__version__, "runs": []}
    print(f"{args.cameras} cameras, {w}x{h} -> {args.tracking_size[0]}x{args.tracking_size[1]}, "
          f"{args.num_frames} frame sets, {os.cpu_count()} CPUs, OpenCV {cv2.__version__}")
    base = None
    for nw in args.workers:
        with ProcessingPool(args.cameras, cfg, workers=nw, plates=list(plates)) as pool:
            def run_once():
                stages = {}
                c0 = time.process_time()
                t = time.perf_counter()
                for i in range(args.num_frames):
                    fs = FrameSet(seq=i, index=i, images=[f[i % len(f)] for f in frames],
                                  t_capture=[0.0] * args.cameras, valid=[True] * args.cameras)
                    out = pool.process(fs)
                    assert all(o.valid for o in out.observations)
                    for k, v in fs.timings.items():
                        stages[k] = stages.get(k, 0.0) + v / args.num_frames
                wall = time.perf_counter() - t
                cpu = time.process_time() - c0
                return wall / args.num_frames * 1e3, stages, cpu / wall

            run_once()                            # warm-up (thread start, caches)
            best_ms, stages, busy = min((run_once() for _ in range(args.repeats)), key=lambda r: r[0])
        base = base or best_ms
        row = {"workers": nw, "ms_per_set": round(best_ms, 3), "sets_per_s": round(1e3 / best_ms, 1),
               "speedup": round(base / best_ms, 2), "cpu_per_wall": round(busy, 2),
               "stages_ms": {k: round(v, 3) for k, v in stages.items()}}
        results["runs"].append(row)
        print(f"workers={nw}: {best_ms:7.2f} ms/set  {1e3 / best_ms:6.1f} sets/s  speed-up "
              f"{base / best_ms:4.2f}x  CPU busy {busy:4.2f} cores")
    print("per-stage ms (slowest camera of a set, last worker count):",
          ", ".join(f"{k}={v:.2f}" for k, v in results["runs"][-1]["stages_ms"].items()))
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(results, fh, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
