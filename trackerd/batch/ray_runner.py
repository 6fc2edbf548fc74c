"""The ray backend of :mod:`trackerd.batch.runner`: each job one Ray task with its CPUs and
(fractional) GPUs as resources, on an embedded local Ray or on a cluster joined at an address.
Ray's ``max_retries=1`` with ``retry_exceptions`` gives the one retry, also when a worker process
dies; a Ray actor (:class:`_Board`) collects the running jobs' attempts and frames."""
from __future__ import annotations

import logging
import os
import socket
import time

from trackerd.batch.runner import Runner, TaskContext, error_text, require_ray
from trackerd.errors import DeviceError

log = logging.getLogger(__name__)

__all__ = ["RayRunner"]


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
        ctx = TaskContext(job_id, attempt, blob, fault, report=lambda j, n: board.frames.remote(j, n))
        return {"value": fn(payload, ctx), "attempt": attempt}

    return run_job


class RayRunner(Runner):
    """A local Ray started here (no ``address``; shut down on exit, ``cpus`` CPUs, default all of
    this machine's), or a cluster joined at ``address`` ("auto" or HOST:PORT). A Ray already
    initialised in this process is used as it is. Each job takes ``cpus_per_task`` CPUs and
    ``gpus_per_task`` GPUs (a fraction shares a card: 0.25 runs four jobs on each)."""

    def __init__(self, *, address: str | None = None, cpus: int | None = None, cpus_per_task: float = 1.0,
                 gpus_per_task: float = 0.0, progress: bool = True, label: str = "batch"):
        self.address, self.cpus = address, cpus
        self.cpus_per_task, self.gpus_per_task = float(cpus_per_task), float(gpus_per_task)
        self.progress, self.label = progress, label
        self.started = False
        self.ray = None

    def __enter__(self) -> "RayRunner":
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
                self.__exit__()
                raise DeviceError(f"each task asks for {want:g} {name}s, the Ray cluster has {have:g} "
                                  f"({'--gpus-per-task' if name == 'GPU' else '--cpus-per-task'})")
        return self

    def __exit__(self, *exc) -> None:
        if self.started:
            self.ray.shutdown()
            self.started = False

    @property
    def name(self) -> str:
        return f"ray at {self.address}" if self.address else "ray, local"

    def slots(self) -> int:
        res = self.ray.cluster_resources()
        n = int(res.get("CPU", 0) // self.cpus_per_task)
        if self.gpus_per_task > 0:
            n = min(n, int(round(res.get("GPU", 0) / self.gpus_per_task, 6)))
        return max(n, 1)

    def _run(self, fn, jobs, on_result, on_failure, blobs, fault, bar, out, t0) -> None:
        ray = self.ray
        board = ray.remote(_Board).options(num_cpus=0).remote()
        task = ray.remote(_entry(fn)).options(num_cpus=self.cpus_per_task, num_gpus=self.gpus_per_task,
                                              max_retries=1, retry_exceptions=True)
        refs = {k: ray.put(v) for k, v in blobs.items()}
        pending = {task.remote(j.id, j.payload, refs.get(j.blob) if j.blob else None, board, fault): j for j in jobs}
        snap: dict = {}

        def attempts_of(job) -> int | None:
            try:
                return ray.get(board.snapshot.remote(), timeout=10).get(job.id, {}).get("attempts")
            except Exception:   # noqa: BLE001 -- the count is a detail of the report
                return snap.get(job.id, {}).get("attempts")

        def finish(ref) -> None:
            job = pending.pop(ref)
            try:
                res = ray.get(ref)
            except (KeyboardInterrupt, SystemExit):
                raise
            except Exception as e:   # noqa: BLE001 -- a task's failure is reported, not raised
                attempts = attempts_of(job)
                out.failed += 1
                out.retried += int((attempts or 1) > 1)
                on_failure(job, error_text(e), str(e), attempts)
                return
            out.done += 1
            out.retried += int(res["attempt"] > 1)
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
                bar.show(out, len(running), out.frames + sum(v.get("frames", 0) for v in running),
                         time.monotonic() - t0)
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
