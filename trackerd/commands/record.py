"""``trackerd record -c CONFIG.yaml --out DIR [--duration S]``: record what the configured sources
deliver (no tracking) as a recording folder that ``trackerd replay DIR`` plays back: one video per
camera (FFV1, lossless, by default), per-frame capture timestamps, the calibration, the background
plates when configured, and manifest.yaml (trackerd/recording.py format).

Stops after ``--duration`` seconds, ``--frames`` frame sets, the end of finite sources, or SIGTERM /
SIGINT (the recording is finalised in every case).
"""
from __future__ import annotations

import logging
import threading
import time
from pathlib import Path

log = logging.getLogger("trackerd.record")


def add_arguments(parser) -> None:
    parser.add_argument("-c", "--config", required=True, metavar="CONFIG.yaml", help="the daemon configuration")
    parser.add_argument("--out", required=True, metavar="DIR", help="recording folder to create")
    parser.add_argument("--duration", type=float, default=None, metavar="S", help="stop after S seconds")
    parser.add_argument("--frames", type=int, default=None, metavar="N", help="stop after N frame sets")
    parser.add_argument("--fourcc", default=None, help="video codec (default: record_input.fourcc, FFV1)")
    parser.add_argument("--overwrite", action="store_true", help="write into a non-empty folder")


def run(args) -> int:
    from trackerd.capture.acquisition import AcquisitionManager
    from trackerd.config import load_config
    from trackerd.errors import ConfigError
    from trackerd.capture.ringbuffer import RingBuffer
    from trackerd.capture.recorder import InputRecorder
    from trackerd.daemon.rig import build_rig, sync_mode
    from trackerd.daemon.runner import install_signal_handlers

    cfg = load_config(args.config)
    if args.duration is not None and not args.duration > 0:
        raise ConfigError(None, "--duration", "a number of seconds > 0", args.duration)
    if args.frames is not None and args.frames < 1:
        raise ConfigError(None, "--frames", "an integer >= 1", args.frames)
    rig = build_rig(cfg)
    recorder = InputRecorder(Path(args.out), rig.cameras, rig.names, fps=rig.fps,
                             fourcc=args.fourcc or cfg.record_input.fourcc, overwrite=args.overwrite,
                             plates=rig.plates, source="--out", info={"config": str(args.config)},
                             body=rig.recording.body() if rig.recording is not None else None)
    # Lossless ring: the recorder is the only consumer; live cameras still drop in their own queues
    # (counted by the sources) if the disk cannot keep up.
    ring = RingBuffer(64, "lossless")
    timeout_ms = cfg.sources.timeout_ms or (10_000.0 if rig.kind == "replay" else 200.0)
    tol = cfg.sources.tolerance_ms if cfg.sources.tolerance_ms is not None else \
        0.5 * (1000.0 / rig.fps if rig.fps else 33.3)
    acq = AcquisitionManager(rig.sources, mode=sync_mode(cfg, rig), tolerance_ms=tol, timeout_ms=timeout_ms,
                             ring=ring, silent_after_ms=cfg.sources.stall_timeout_ms)
    stop = threading.Event()
    restore = install_signal_handlers(stop)
    t_end = None if args.duration is None else time.monotonic() + args.duration
    n = 0
    why = "end of stream"
    try:
        acq.start()
        log.info("recording %d cameras (%s) into %s", len(rig.names), ", ".join(rig.names), args.out)
        while True:
            if stop.is_set():
                why = "stopped"
                break
            if t_end is not None and time.monotonic() >= t_end:
                why = f"{args.duration:g} s recorded"
                break
            if args.frames is not None and n >= args.frames:
                why = f"{n} frame sets recorded"
                break
            fs = ring.get(timeout=0.1, stop=stop)
            if fs is None:
                if ring.closed and len(ring) == 0:
                    break
                continue
            recorder.write(fs)
            n += 1
    finally:
        acq.stop(timeout=1.0)
        manifest = recorder.close(timeout=5.0)
        restore()
    status = acq.status()
    print(f"recorded {recorder.frames} frame sets ({why}); {status['incomplete']} incomplete sets, "
          f"{sum(recorder.filled)} camera frames filled by repetition, {recorder.dropped} dropped")
    if manifest is None:
        print("nothing recorded (no complete frame set)")
        return 1
    print(f"recording: {manifest.parent}  (replay: trackerd replay {manifest.parent})")
    return 0
