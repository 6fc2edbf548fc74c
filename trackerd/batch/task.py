"""One task of ``trackerd batch`` on a worker: ``trackerd track``'s function on one (recording,
configuration, seed), then its figures.

The worker tracks into a temporary folder of its own and returns the poses file's bytes with the
task's record; the driver stores both (trackerd.batch.plan.write_result), so that the output
folder is written by one process only and workers need no access to it. A shipped recording (the
job's blob: a tar of its files) is unpacked into that temporary folder first.
"""
from __future__ import annotations

import io
import json
import logging
import os
import socket
import tarfile
import tempfile
import time
from pathlib import Path

log = logging.getLogger(__name__)

__all__ = ["track_task", "load_kernels_once", "remove_stale_folders"]


def load_kernels_once(device: str) -> None:
    """Load (compiling where the kernel cache lacks them) the tracker's kernels for ``device`` in
    this process, one process of the machine at a time: the workers that start together on a
    fresh kernel cache (WARP_CACHE_PATH, else ~/.cache/warp) then compile the kernels once, and the
    others load them from the cache instead of compiling them again side by side."""
    import fcntl

    import warp as wp

    from trackerd.track.engine import load_kernels, resolve_device
    wp.config.log_level = logging.WARNING      # no start-up banner from every worker
    dev = resolve_device(device)
    cache = Path(wp.config.kernel_cache_dir)
    cache.mkdir(parents=True, exist_ok=True)
    with open(cache / "trackerd-compile.lock", "a") as fh:
        fcntl.flock(fh, fcntl.LOCK_EX)
        try:
            load_kernels(dev)
        finally:
            fcntl.flock(fh, fcntl.LOCK_UN)


TMP_PREFIX = "trackerd-batch-"


def remove_stale_folders(root: str | None = None) -> list[Path]:
    """Remove the temporary folders (``trackerd-batch-<pid>-...`` in ``root``, default the system's)
    of tasks whose worker process is gone: a worker killed mid-task leaves its folder behind, a
    shipped recording in it included. Returns the folders removed."""
    import re
    import shutil
    root = Path(root or tempfile.gettempdir())
    removed = []
    for p in root.glob(f"{TMP_PREFIX}*-*"):
        m = re.fullmatch(rf"{TMP_PREFIX}(\d+)-.+", p.name)
        if m is None or not p.is_dir():
            continue
        try:
            os.kill(int(m.group(1)), 0)
            continue                         # that process is alive: its task is running
        except ProcessLookupError:
            pass
        except PermissionError:
            continue                         # alive, another user's
        shutil.rmtree(p, ignore_errors=True)
        removed.append(p)
    return removed


def _fitness(poses: Path) -> dict:
    values = []
    with open(poses, encoding="utf-8") as fh:
        for line in fh:
            if line.strip():
                values.append(float(json.loads(line)["fitness"]))
    if not values:
        return {"mean": None, "median": None, "max": None}
    values.sort()
    n = len(values)
    median = values[n // 2] if n % 2 else 0.5 * (values[n // 2 - 1] + values[n // 2])
    return {"mean": sum(values) / n, "median": median, "max": values[-1]}


def track_task(payload: dict, ctx) -> dict:
    """Track one task: ``payload`` holds ``recording`` (a folder the worker can read, unless the
    job ships it) and ``options`` (TrackOptions fields). Returns {"record": ..., "poses": bytes}."""
    import warp as wp
    wp.config.log_level = logging.WARNING
    from trackerd import __version__
    from trackerd.formats.recording import Recording
    from trackerd.track.offline import TrackOptions, evaluate, track_with_options

    opts = dict(payload["options"])
    if opts.get("size") is not None:
        opts["size"] = tuple(opts["size"])
    options = TrackOptions(**opts)
    t0 = time.perf_counter()
    load_kernels_once(options.device)
    remove_stale_folders()
    with tempfile.TemporaryDirectory(prefix=f"{TMP_PREFIX}{os.getpid()}-") as tmp:
        tmp = Path(tmp)
        where = payload["recording"]
        if ctx.blob is not None:
            where = tmp / "recording"
            with tarfile.open(fileobj=io.BytesIO(ctx.blob)) as tar:
                tar.extractall(where, filter="data")
        rec = Recording.open(where)
        out = tmp / "poses.jsonl"
        done = [0]

        def observer(idx, images, obs, est):
            done[0] += 1
            ctx.progress(done[0])

        summary = track_with_options(rec, out, options, progress=False, observer=observer)
        accuracy = evaluate(rec, out).to_dict() if rec.has_ground_truth else None
        record = {
            "frames": summary["frames"], "seconds": summary["seconds"], "fps": summary["fps"],
            "states": summary["states"], "body": summary["body"], "fitness": _fitness(out), "accuracy": accuracy,
            "shipped": ctx.blob is not None, "attempt": ctx.attempt, "node": socket.gethostname(), "pid": os.getpid(),
            "wall_seconds": time.perf_counter() - t0, "trackerd": __version__,
            "warp_kernel_cache": str(wp.config.kernel_cache_dir),
            "finished": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        }
        return {"record": record, "poses": out.read_bytes()}
