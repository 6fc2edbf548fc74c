"""``trackerd plate -c CONFIG.yaml --out DIR [--frames N]``: capture clean background plates.

For every configured camera, N frames of the empty scene are taken and their per-pixel median written
as ``DIR/<camera>.png`` (what ``processing.plates: DIR`` reads), and ``DIR/plates.yaml`` lists them. If
DIR is a recording folder (it holds manifest.yaml), the plates are also written as ``<camera>_bg.png``
and the recording manifest's ``background`` entries are updated.

Nobody may be in the capture volume meanwhile: the median removes brief passers-by, not a person
standing still.
"""
from __future__ import annotations

import logging
import threading
import time
from pathlib import Path

import cv2
import numpy as np
import yaml

log = logging.getLogger("trackerd.plate")


def add_arguments(parser) -> None:
    parser.add_argument("-c", "--config", required=True, metavar="CONFIG.yaml", help="the daemon configuration")
    parser.add_argument("--out", required=True, metavar="DIR", help="folder for the plates")
    parser.add_argument("--frames", type=int, default=30, metavar="N", help="frames per camera (default 30)")
    parser.add_argument("--timeout", type=float, default=30.0, metavar="S",
                        help="give up on a camera that delivers fewer than N frames within S seconds")


def median_plate(frames: list[np.ndarray]) -> np.ndarray:
    """Per-pixel median of equally sized BGR frames (uint8)."""
    sizes = {f.shape for f in frames}
    if len(sizes) != 1:
        raise ValueError(f"frames of different sizes: {sorted(sizes)}")
    return np.median(np.stack(frames), axis=0).round().astype(np.uint8)


def run(args) -> int:
    from trackerd.config import load_config
    from trackerd.errors import ConfigError
    from trackerd.formats.recording import MANIFEST_NAME, write_manifest
    from trackerd.daemon.rig import build_rig
    from trackerd.daemon.runner import install_signal_handlers

    if args.frames < 1:
        raise ConfigError(None, "--frames", "an integer >= 1", args.frames)
    cfg = load_config(args.config)
    rig = build_rig(cfg)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    stop = threading.Event()
    restore = install_signal_handlers(stop)
    collected: list[list[np.ndarray]] = [[] for _ in rig.sources]
    try:
        for s in rig.sources:
            s.start()
        deadline = time.monotonic() + args.timeout
        while not stop.is_set() and time.monotonic() < deadline:
            busy = False
            for c, s in enumerate(rig.sources):
                if len(collected[c]) >= args.frames:
                    continue
                f = s.get(0.0)
                if f is not None and f.image is not None:
                    collected[c].append(f.image)
                if not s.eos:
                    busy = True
            if all(len(c) >= args.frames for c in collected) or not busy:
                break
            time.sleep(0.005)
    finally:
        for s in rig.sources:
            s.request_stop()
        for s in rig.sources:
            s.stop(timeout=1.0)
        restore()
    if stop.is_set():
        print("interrupted: no plates written")
        return 130
    short = [f"{n} ({len(c)}/{args.frames})" for n, c in zip(rig.names, collected) if len(c) < args.frames]
    if short:
        raise ConfigError(None, "--frames", f"{args.frames} frames from every camera within {args.timeout:g} s",
                          "only " + ", ".join(short))
    listing = {}
    recording = (out / MANIFEST_NAME).is_file()
    for name, frames in zip(rig.names, collected):
        plate = median_plate(frames)
        p = out / f"{name}.png"
        if not cv2.imwrite(str(p), plate):
            raise OSError(f"cannot write {p}")
        listing[name] = {"file": p.name, "size": [int(plate.shape[1]), int(plate.shape[0])]}
        if recording:
            cv2.imwrite(str(out / f"{name}_bg.png"), plate)
        print(f"{name}: median of {len(frames)} frames -> {p}")
    index = out / "plates.yaml"
    doc = {}
    if index.is_file():
        try:
            doc = yaml.safe_load(index.read_text()) or {}
        except yaml.YAMLError:
            doc = {}
    doc.setdefault("cameras", {})
    doc["cameras"].update(listing)
    doc.update({"frames": args.frames, "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "config": str(args.config)})
    index.write_text("# background plates (trackerd plate); use with processing.plates: this folder\n"
                     + yaml.safe_dump(doc, sort_keys=False))
    if recording:
        m = yaml.safe_load((out / MANIFEST_NAME).read_text())
        for e in m.get("cameras", []):
            if e.get("name") in listing:
                e["background"] = f"{e['name']}_bg.png"
        write_manifest(out, m)
        print(f"updated the recording manifest {out / MANIFEST_NAME}")
    print(f"plates in {out} (set processing.plates: {out.absolute()})")
    return 0
