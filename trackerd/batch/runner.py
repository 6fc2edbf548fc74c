"""Run independent jobs on workers, each job retried once, with a progress line.

Two backends, one contract (:class:`Runner`):

- ``local`` (:class:`~trackerd.batch.local.LocalRunner`): a pool of worker processes on this
  machine; needs nothing beyond trackerd itself.
- ``ray`` (:class:`~trackerd.batch.ray_runner.RayRunner`): Ray tasks on an embedded local Ray or
  on a cluster joined by address, with CPUs and (fractional) GPUs as resources; the optional
  extra ``trackerd[batch]``.

In both, a job that fails (an exception, or its worker process dying) runs once more; one that
fails twice is reported with its error, never dropped. Ctrl-C stops what is still running and
returns; what finished before is kept (the caller stored it as it came). A one-line report on
stderr counts the jobs done, running and failed and the frames per second, from what the running
jobs report (:meth:`TaskContext.progress`).

``TRACKERD_BATCH_FAULT`` (tests, and checking a cluster's retry path): ``exit:N`` ends the worker
process (``os._exit``) of each job's first attempt when the job reports frame N; ``raise:N`` raises
at frame N in every attempt. It is read by the driver and travels with the jobs.
"""
from __future__ import annotations

import abc
import logging
import os
import sys
import time
from dataclasses import dataclass
from typing import Any, Callable

from trackerd.errors import ConfigError, TrackerdError

log = logging.getLogger(__name__)

__all__ = ["Job", "TaskContext", "Runner", "Outcome", "require_ray", "ray_available", "open_runner", "BACKENDS",
           "FAULT_ENV"]

FAULT_ENV = "TRACKERD_BATCH_FAULT"
BACKENDS = ("auto", "local", "ray")
RAY_MISSING = ("Ray is not installed; the ray backend needs it: pip install 'trackerd[batch]' "
               "(in a checkout: pip install -e \".[batch]\"), or run with --backend local")


def require_ray():
    """The ``ray`` module, or a TrackerdError that names the extra to install."""
    try:
        import ray
    except ImportError:
        raise TrackerdError(RAY_MISSING) from None
    return ray


def ray_available() -> bool:
    import importlib.util
    return importlib.util.find_spec("ray") is not None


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
    retried: int = 0        # jobs that ran a second attempt
    interrupted: bool = False
    frames: int = 0
    seconds: float = 0.0

    @property
    def fps(self) -> float:
        return self.frames / self.seconds if self.seconds > 0 else 0.0


def parse_fault(text: str | None):
    """``TRACKERD_BATCH_FAULT``'s value as (mode, frame), None when unset."""
    if not text:
        return None
    mode, _, n = text.partition(":")
    if mode not in ("exit", "raise") or not n.isdigit():
        raise ConfigError(FAULT_ENV, "(value)", "exit:FRAME or raise:FRAME", text)
    return mode, int(n)


class TaskContext:
    """What a job sees of the runner: its attempt (1, then 2 on the retry), its blob, and
    :meth:`progress` to report frames done; ``report(job_id, frames)`` carries the report to the
    driver (a Ray actor's call, or a message on the local pool's queue)."""

    def __init__(self, job_id: str, attempt: int, blob: bytes | None = None, fault=None,
                 report: Callable[[str, int], None] | None = None):
        self.job_id, self.attempt, self.blob = job_id, attempt, blob
        self._fault, self._report = fault, report
        self._last = 0.0

    def progress(self, frames: int) -> None:
        """``frames`` of the job are done (passed on at most twice a second)."""
        if self._fault is not None:
            mode, at = self._fault
            if frames == at:
                if mode == "exit" and self.attempt == 1:
                    os._exit(75)
                if mode == "raise":
                    raise RuntimeError(f"{FAULT_ENV}: failure injected at frame {at} (attempt {self.attempt})")
        now = time.monotonic()
        if self._report is None or now - self._last < 0.5:
            return
        self._last = now
        self._report(self.job_id, frames)


def error_text(e: BaseException) -> str:
    """One line naming a job's error; a RayTaskError names the job's own exception."""
    cause = getattr(e, "cause", None)
    head = e if cause is None else cause
    line = f"{type(head).__name__}: {head}".strip().splitlines()
    return (line[0] if line else type(head).__name__)[:500]


class ProgressLine:
    """The batch's progress on stderr: rewritten in place on a terminal (at most twice a second),
    else a line whenever a job finishes or fails and every 30 s."""

    def __init__(self, total: int, label: str, enabled: bool):
        self.total, self.label, self.enabled = total, label, enabled
        self.tty = sys.stderr.isatty()
        self.last_text, self.last_t, self.last_counts = "", 0.0, None

    def show(self, out: Outcome, running: int, frames: int, seconds: float, force: bool = False) -> None:
        if not self.enabled:
            return
        fps = frames / seconds if seconds > 0 else 0.0
        text = (f"{self.label}: {out.done}/{self.total} done, {running} running, {out.failed} failed"
                + (f" ({out.retried} retried)" if out.retried else "") + f" | {frames} frames, {fps:.1f} fps")
        now = time.monotonic()
        counts = (out.done, out.failed, out.retried)
        if self.tty:
            if text != self.last_text and (force or now - self.last_t >= 0.5):
                sys.stderr.write("\r" + text.ljust(len(self.last_text)))
                sys.stderr.flush()
                self.last_text, self.last_t = text, now
        elif counts != self.last_counts or now - self.last_t >= 30 or (force and now - self.last_t >= 1):
            sys.stderr.write(text + "\n")
            sys.stderr.flush()
            self.last_text, self.last_t, self.last_counts = text, now, counts

    def close(self) -> None:
        if self.enabled and self.tty and self.last_text:
            sys.stderr.write("\n")
            sys.stderr.flush()


OnResult = Callable[[Job, Any, int], "int | None"]
OnFailure = Callable[[Job, str, str, "int | None"], None]


class Runner(abc.ABC):
    """Where jobs run (a context manager: workers or the Ray connection live inside ``with``)."""

    label = "batch"
    progress = True

    def __enter__(self) -> "Runner":
        return self

    def __exit__(self, *exc) -> None:
        return None

    @property
    @abc.abstractmethod
    def name(self) -> str:
        """The backend, in words (for the command's first line)."""

    @abc.abstractmethod
    def slots(self) -> int:
        """How many jobs run at once."""

    def run(self, fn: Callable[[Any, TaskContext], Any], jobs: list[Job], on_result: OnResult,
            on_failure: OnFailure, blobs: dict[str, bytes] | None = None) -> Outcome:
        """Run ``fn(job.payload, ctx)`` for every job (``fn`` a module-level function, so that
        workers import it). ``on_result(job, value, attempt)`` (in this process, as each job
        finishes) stores the value and returns the frames it tracked (or None);
        ``on_failure(job, error line, full error, attempts)`` records a job that failed twice.
        A KeyboardInterrupt (Ctrl-C, or raised by a callback) stops the jobs still running and
        returns with ``interrupted`` set."""
        fault = parse_fault(os.environ.get(FAULT_ENV))
        bar = ProgressLine(len(jobs), self.label, self.progress)
        out = Outcome()
        t0 = time.monotonic()
        try:
            if jobs:
                self._run(fn, jobs, on_result, on_failure, blobs or {}, fault, bar, out, t0)
        except KeyboardInterrupt:
            out.interrupted = True
        out.seconds = time.monotonic() - t0
        bar.show(out, 0, out.frames, out.seconds, force=True)
        bar.close()
        return out

    @abc.abstractmethod
    def _run(self, fn, jobs, on_result, on_failure, blobs, fault, bar: ProgressLine, out: Outcome,
             t0: float) -> None:
        """Run the jobs, counting into ``out`` and showing ``bar``; a KeyboardInterrupt stops the
        jobs still running and is raised again."""


def open_runner(backend: str = "auto", *, address: str | None = None, cpus: int | None = None,
                cpus_per_task: float = 1.0, gpus_per_task: float = 0.0, progress: bool = True,
                label: str = "batch") -> Runner:
    """The runner for ``backend``: "local" (a pool of ``cpus // cpus_per_task`` worker processes,
    ``cpus`` defaulting to this machine's), "ray" (a local Ray with ``cpus``, or the cluster at
    ``address``), or "auto" (ray when an address is given or Ray is installed, else local)."""
    if backend not in BACKENDS:
        raise ConfigError("--backend", "(value)", f"one of {', '.join(BACKENDS)}", backend)
    if cpus_per_task <= 0 or gpus_per_task < 0:
        raise ConfigError("command line", "--cpus-per-task/--gpus-per-task", "CPUs > 0 and GPUs >= 0 per task",
                          (cpus_per_task, gpus_per_task))
    if cpus is not None and cpus < 1:
        raise ConfigError("command line", "--cpus", "a number of CPUs >= 1", cpus)
    if backend == "auto":
        backend = "ray" if address or ray_available() else "local"
    if backend == "local":
        if address:
            raise ConfigError("command line", "--address", "no cluster address with --backend local", address)
        from trackerd.batch.local import LocalRunner
        workers = max(1, int((cpus or os.cpu_count() or 1) // cpus_per_task))
        return LocalRunner(workers=workers, progress=progress, label=label)
    require_ray()
    from trackerd.batch.ray_runner import RayRunner
    return RayRunner(address=address, cpus=cpus, cpus_per_task=cpus_per_task, gpus_per_task=gpus_per_task,
                     progress=progress, label=label)
