"""Run independent jobs through Ray: an embedded local Ray on this machine, or an existing cluster.

Each job is one Ray task with its CPUs and (fractional) GPUs as resources. A job that fails (an
exception, or its worker process dying) runs once more (Ray's ``max_retries`` and
``retry_exceptions``); one that fails twice is reported with its error, never dropped. Ctrl-C
cancels what is still running and returns; what finished before is kept (the caller stored it as it
came). A one-line progress report on stderr counts the jobs done, running and failed and the frames
per second, from what the running jobs report (:meth:`TaskContext.progress`).

``inline``: the jobs run one after another in this process, with the same retry and reporting,
and Ray is not needed (scripts/accuracy_sweep.py with one worker).

``TRACKERD_BATCH_FAULT`` (tests, and checking a cluster's retry path): ``exit:N`` ends the worker
process (``os._exit``) of each job's first attempt when the job reports frame N; ``raise:N`` raises
at frame N in every attempt. It is read by the driver and travels with the jobs.
"""
from __future__ import annotations

import logging
import os
import socket
import sys
import time
import traceback
from dataclasses import dataclass
from typing import Any, Callable

from trackerd.errors import ConfigError, DeviceError, TrackerdError

log = logging.getLogger(__name__)

__all__ = ["Job", "TaskContext", "Runner", "Outcome", "require_ray", "FAULT_ENV"]

FAULT_ENV = "TRACKERD_BATCH_FAULT"
RAY_MISSING = ("Ray is not installed; the batch runner needs it: pip install 'trackerd[batch]' "
               "(in a checkout: pip install -e \".[batch]\")")


def require_ray():
    """The ``ray`` module, or a TrackerdError that names the extra to install."""
    try:
        import ray
    except ImportError:
        raise TrackerdError(RAY_MISSING) from None
    return ray


@dataclass
class Job:
    id: str                 # unique within a run
    label: str              # for progress and errors
    payload: Any
    blob: str | None = None  # key into Runner.run's blobs: bytes stored once, handed to every job naming it


@dataclass
class Outcome:
    done: int = 0
    failed: int = 0
    retried: int = 0
    interrupted: bool = False
    frames: int = 0
    seconds: float = 0.0

    @property
    def fps(self) -> float:
        return self.frames / self.seconds if self.seconds > 0 else 0.0


def _parse_fault(text: str | None):
    if not text:
        return None
    mode, _, n = text.partition(":")
    if mode not in ("exit", "raise") or not n.isdigit():
        raise ConfigError(FAULT_ENV, "(value)", "exit:FRAME or raise:FRAME", text)
    return mode, int(n)


class TaskContext:
    """What a job sees of the runner: its attempt (1, then 2 on the retry), its blob, and
    :meth:`progress` to report frames done."""

    def __init__(self, job_id: str, attempt: int, blob: bytes | None = None, board=None, fault=None,
                 on_frames: Callable[[str, int], None] | None = None):
        self.job_id, self.attempt, self.blob = job_id, attempt, blob
        self._board, self._fault, self._on_frames = board, fault, on_frames
        self._last = 0.0

    def progress(self, frames: int) -> None:
        """``frames`` of the job are done (reported at most twice a second)."""
        if self._fault is not None:
            mode, at = self._fault
            if frames == at:
                if mode == "exit" and self.attempt == 1:
                    os._exit(75)
                if mode == "raise":
                    raise RuntimeError(f"{FAULT_ENV}: failure injected at frame {at} (attempt {self.attempt})")
        now = time.monotonic()
        if now - self._last < 0.5:
            return
        self._last = now
        if self._board is not None:
            self._board.frames.remote(self.job_id, frames)
        elif self._on_frames is not None:
            self._on_frames(self.job_id, frames)


class _Board:
    """A Ray actor the running jobs report to: their attempts and frames, for the progress line."""

    def __init__(self):
        self.jobs: dict[str, dict] = {}

    def start(self, job_id: str, node: str, pid: int) -> int:
        j = self.jobs.setdefault(job_id, {"attempts": 0})
        j.update(attempts=j["attempts"] + 1, node=node, pid=pid, frames=0)
        return j["attempts"]

    def frames(self, job_id: str, frames: int) -> None:
        if job_id in self.jobs:
            self.jobs[job_id]["frames"] = frames

    def snapshot(self) -> dict:
        return self.jobs


def _entry(fn):
    """The Ray task around ``fn``: one remote function per run, so that a worker loads ``fn`` once
    and keeps its module state (caches) from job to job."""

    def run_job(job_id, payload, blob, board, fault):
        import ray
        attempt = ray.get(board.start.remote(job_id, socket.gethostname(), os.getpid()))
        ctx = TaskContext(job_id, attempt, blob, board, fault)
        return {"value": fn(payload, ctx), "attempt": attempt}

    return run_job


def _error_text(e: BaseException) -> tuple[str, str]:
    """(one line, full text) of a job's error; a RayTaskError names the job's own exception."""
    cause = getattr(e, "cause", None)
    head = e if cause is None else cause
    line = f"{type(head).__name__}: {head}".strip().splitlines()
    return (line[0] if line else type(head).__name__)[:500], str(e)


class _ProgressLine:
    def __init__(self, total: int, label: str, enabled: bool):
        self.total, self.label, self.enabled = total, label, enabled
        self.tty = sys.stderr.isatty()
        self.last_text, self.last_t, self.last_counts = "", 0.0, None

    def show(self, done: int, running: int, failed: int, retried: int, frames: int, seconds: float,
             force: bool = False) -> None:
        if not self.enabled:
            return
        fps = frames / seconds if seconds > 0 else 0.0
        text = (f"{self.label}: {done}/{self.total} done, {running} running, {failed} failed"
                + (f" ({retried} retried)" if retried else "") + f" | {frames} frames, {fps:.1f} fps")
        now = time.monotonic()
        counts = (done, failed, retried)
        if self.tty:
            if text != self.last_text and (force or now - self.last_t >= 0.5):
                sys.stderr.write("\r" + text.ljust(len(self.last_text)))
                sys.stderr.flush()
                self.last_text, self.last_t = text, now
        elif force or counts != self.last_counts or now - self.last_t >= 30:
            sys.stderr.write(text + "\n")
            sys.stderr.flush()
            self.last_text, self.last_t, self.last_counts = text, now, counts

    def close(self) -> None:
        if self.enabled and self.tty and self.last_text:
            sys.stderr.write("\n")
            sys.stderr.flush()


class Runner:
    """Where jobs run: ``inline`` (this process), a local Ray started here (no ``address``; shut
    down on exit), or a cluster joined at ``address`` ("auto" or HOST:PORT). A Ray already
    initialised in this process is used as it is.

    Each job takes ``cpus_per_task`` CPUs and ``gpus_per_task`` GPUs (a fraction shares a card:
    0.25 runs four jobs on each). ``cpus``: the local Ray's CPUs (default: all of this machine's)."""

    def __init__(self, *, address: str | None = None, cpus: int | None = None, cpus_per_task: float = 1.0,
                 gpus_per_task: float = 0.0, inline: bool = False, progress: bool = True, label: str = "batch"):
        if cpus_per_task <= 0 or gpus_per_task < 0:
            raise ConfigError("command line", "--cpus-per-task/--gpus-per-task", "CPUs > 0 and GPUs >= 0 per task",
                              (cpus_per_task, gpus_per_task))
        self.address, self.cpus = address, cpus
        self.cpus_per_task, self.gpus_per_task = float(cpus_per_task), float(gpus_per_task)
        self.inline, self.progress, self.label = inline, progress, label
        self.started = False
        self.ray = None

    # ------------------------------------------------------------------------------- connection
    def __enter__(self) -> "Runner":
        if self.inline:
            return self
        ray = self.ray = require_ray()
        verbose = logging.getLogger().isEnabledFor(logging.DEBUG)
        if not ray.is_initialized():
            common = {"logging_level": logging.DEBUG if verbose else logging.ERROR, "log_to_driver": verbose}
            if self.address:
                ray.init(address=self.address, **common)
            else:
                ray.init(num_cpus=self.cpus or os.cpu_count(), include_dashboard=False, **common)
            self.started = True
        res = ray.cluster_resources()
        for name, want in (("CPU", self.cpus_per_task), ("GPU", self.gpus_per_task)):
            have = float(res.get(name, 0.0))
            if want > have:
                raise DeviceError(f"each task asks for {want:g} {name}s, the Ray cluster has {have:g} "
                                  f"({'--gpus-per-task' if name == 'GPU' else '--cpus-per-task'})")
        return self

    def __exit__(self, *exc) -> None:
        if self.started:
            self.ray.shutdown()
            self.started = False

    def slots(self) -> int:
        """How many jobs run at once on the whole cluster (inline: 1)."""
        if self.inline:
            return 1
        res = self.ray.cluster_resources()
        n = int(res.get("CPU", 0) // self.cpus_per_task)
        if self.gpus_per_task > 0:
            n = min(n, int(round(res.get("GPU", 0) / self.gpus_per_task, 6)))
        return max(n, 1)

    # -------------------------------------------------------------------------------------- run
    def run(self, fn: Callable[[Any, TaskContext], Any], jobs: list[Job],
            on_result: Callable[[Job, Any, int], int | None], on_failure: Callable[[Job, str, str, int | None], None],
            blobs: dict[str, bytes] | None = None) -> Outcome:
        """Run ``fn(job.payload, ctx)`` for every job. ``on_result(job, value, attempt)`` (in this
        process, as each job finishes) stores the value and returns the frames it tracked (or None);
        ``on_failure(job, error line, full error, attempts)`` records a job that failed twice.
        A KeyboardInterrupt (Ctrl-C, or raised by a callback) cancels the jobs still running and
        returns with ``interrupted`` set."""
        fault = _parse_fault(os.environ.get(FAULT_ENV))
        bar = _ProgressLine(len(jobs), self.label, self.progress)
        out = Outcome()
        t0 = time.monotonic()
        try:
            if self.inline:
                self._run_inline(fn, jobs, on_result, on_failure, blobs or {}, fault, bar, out, t0)
            else:
                self._run_ray(fn, jobs, on_result, on_failure, blobs or {}, fault, bar, out, t0)
        except KeyboardInterrupt:
            out.interrupted = True
        out.seconds = time.monotonic() - t0
        bar.show(out.done, 0, out.failed, out.retried, out.frames, out.seconds, force=True)
        bar.close()
        return out

    def _run_inline(self, fn, jobs, on_result, on_failure, blobs, fault, bar, out, t0) -> None:
        if fault is not None and fault[0] == "exit":
            log.warning("%s=%s is ignored by the inline runner (it would end this process)", FAULT_ENV, fault)
            fault = None
        live: dict[str, int] = {}

        def frames(job_id: str, n: int) -> None:
            live[job_id] = n
            bar.show(out.done, 1, out.failed, out.retried, out.frames + n, time.monotonic() - t0)

        for job in jobs:
            for attempt in (1, 2):
                ctx = TaskContext(job.id, attempt, blobs.get(job.blob) if job.blob else None, fault=fault,
                                  on_frames=frames)
                try:
                    value = fn(job.payload, ctx)
                except Exception as e:   # noqa: BLE001 -- every failure is retried once, then reported
                    if attempt == 1:
                        log.warning("%s: attempt 1 failed (%s); retrying", job.label, e)
                        out.retried += 1
                        continue
                    line, _ = _error_text(e)
                    out.failed += 1
                    on_failure(job, line, traceback.format_exc(), attempt)
                else:
                    out.done += 1
                    out.frames += on_result(job, value, attempt) or 0
                break
            live.pop(job.id, None)
            bar.show(out.done, 0, out.failed, out.retried, out.frames, time.monotonic() - t0)

    def _run_ray(self, fn, jobs, on_result, on_failure, blobs, fault, bar, out, t0) -> None:
        ray = self.ray
        board = ray.remote(_Board).options(num_cpus=0).remote()
        task = ray.remote(_entry(fn)).options(num_cpus=self.cpus_per_task, num_gpus=self.gpus_per_task,
                                              max_retries=1, retry_exceptions=True)
        refs = {k: ray.put(v) for k, v in blobs.items()}
        pending = {task.remote(j.id, j.payload, refs.get(j.blob) if j.blob else None, board, fault): j for j in jobs}
        snap: dict = {}

        def finish(ref) -> None:
            job = pending.pop(ref)
            try:
                res = ray.get(ref)
            except (KeyboardInterrupt, SystemExit):
                raise
            except Exception as e:   # noqa: BLE001 -- a task's failure is reported, not raised
                line, full = _error_text(e)
                attempts = snap.get(job.id, {}).get("attempts")
                try:
                    attempts = ray.get(board.snapshot.remote(), timeout=10).get(job.id, {}).get("attempts", attempts)
                except Exception:   # noqa: BLE001 -- the count is a detail of the report
                    pass
                out.failed += 1
                on_failure(job, line, full, attempts)
                return
            out.done += 1
            if res["attempt"] > 1:
                out.retried += 1
            out.frames += on_result(job, res["value"], res["attempt"]) or 0

        try:
            while pending:
                ready, _ = ray.wait(list(pending), num_returns=len(pending), timeout=0.5)
                for ref in ready:
                    finish(ref)
                try:
                    snap = ray.get(board.snapshot.remote(), timeout=5)
                except Exception:   # noqa: BLE001 -- progress only
                    pass
                ids = {j.id for j in pending.values()}
                running = [v for k, v in snap.items() if k in ids]
                bar.show(out.done, len(running), out.failed, out.retried,
                         out.frames + sum(v.get("frames", 0) for v in running), time.monotonic() - t0)
        except KeyboardInterrupt:
            # keep what came in meanwhile; stop the rest
            try:
                ready, _ = ray.wait(list(pending), num_returns=len(pending), timeout=0)
                for ref in ready:
                    finish(ref)
            finally:
                for ref in list(pending):
                    ray.cancel(ref, force=True)
            raise
