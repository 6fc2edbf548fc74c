"""The local backend of :mod:`trackerd.batch.runner`: a pool of worker processes on this machine,
started with ``spawn`` (a fresh interpreter each, no state copied from the driver: Warp and CUDA are
never forked). Each worker takes one job at a time from its own queue and answers on a queue shared
by all; a worker that dies (its process ends mid-job) is replaced and its job runs again.

Workers ignore SIGINT: Ctrl-C reaches the driver alone, which stops them (SIGTERM, on which a worker
leaves through SystemExit, so that its temporary folders are removed) and returns."""
from __future__ import annotations

import logging
import multiprocessing as mp
import queue as queue_mod
import signal
import sys
import time
import traceback
from collections import deque
from dataclasses import dataclass

from trackerd.batch.runner import Job, Runner, TaskContext, error_text

log = logging.getLogger(__name__)

__all__ = ["LocalRunner"]


def _worker_main(fn, inbox, outbox, wid: int) -> None:
    """A worker process: run ``fn`` on each (job id, attempt, payload, blob, fault) from ``inbox``
    until None; answer ("frames"|"done"|"error", wid, job id, ...) on ``outbox``."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, lambda sig, frame: sys.exit(128 + sig))

    def report(job_id: str, frames: int) -> None:
        outbox.put(("frames", wid, job_id, frames))

    while True:
        msg = inbox.get()
        if msg is None:
            return
        job_id, attempt, payload, blob, fault = msg
        try:
            value = fn(payload, TaskContext(job_id, attempt, blob, fault, report))
        except Exception as e:   # noqa: BLE001 -- every failure goes to the driver, which retries or reports it
            outbox.put(("error", wid, job_id, error_text(e), traceback.format_exc()))
        else:
            outbox.put(("done", wid, job_id, value))


@dataclass
class _Worker:
    proc: mp.process.BaseProcess
    inbox: object
    job: Job | None = None
    attempt: int = 0
    frames: int = 0


class LocalRunner(Runner):
    """``workers`` worker processes on this machine, started when :meth:`run` runs, stopped when
    it returns."""

    def __init__(self, *, workers: int, progress: bool = True, label: str = "batch"):
        if workers < 1:
            raise ValueError(f"workers must be >= 1, not {workers!r}")
        self.workers, self.progress, self.label = int(workers), progress, label

    @property
    def name(self) -> str:
        return f"local, {self.workers} worker process{'es' if self.workers > 1 else ''}"

    def slots(self) -> int:
        return self.workers

    def _run(self, fn, jobs, on_result, on_failure, blobs, fault, bar, out, t0) -> None:
        ctx = mp.get_context("spawn")
        outbox = ctx.Queue()
        todo: deque[tuple[Job, int]] = deque((j, 1) for j in jobs)
        pool: dict[int, _Worker] = {}
        next_wid = [0]

        def start_worker() -> None:
            wid = next_wid[0]
            next_wid[0] += 1
            inbox = ctx.Queue()
            proc = ctx.Process(target=_worker_main, args=(fn, inbox, outbox, wid), daemon=True,
                               name=f"trackerd-batch-{wid}")
            proc.start()
            pool[wid] = _Worker(proc, inbox)

        def attempt_failed(w: _Worker, line: str, detail: str) -> None:
            job, attempt = w.job, w.attempt
            w.job, w.frames = None, 0
            if attempt == 1:
                log.warning("%s: attempt 1 failed (%s); retrying", job.label, line)
                out.retried += 1
                todo.appendleft((job, 2))
            else:
                out.failed += 1
                on_failure(job, line, detail, attempt)

        def handle(msg) -> None:
            kind, wid, job_id = msg[:3]
            w = pool.get(wid)
            if w is None or w.job is None or w.job.id != job_id:
                return
            if kind == "frames":
                w.frames = msg[3]
            elif kind == "done":
                job, attempt = w.job, w.attempt
                w.job, w.frames = None, 0
                out.done += 1
                out.frames += on_result(job, msg[3], attempt) or 0
            elif kind == "error":
                attempt_failed(w, msg[3], msg[4])

        def drain() -> None:
            while True:
                try:
                    handle(outbox.get_nowait())
                except queue_mod.Empty:
                    return

        interrupted = False
        try:
            for _ in range(min(self.workers, len(jobs))):
                start_worker()
            while todo or any(w.job is not None for w in pool.values()):
                for w in pool.values():
                    if w.job is None and todo:
                        w.job, w.attempt = todo.popleft()
                        w.frames = 0
                        blob = blobs.get(w.job.blob) if w.job.blob else None
                        w.inbox.put((w.job.id, w.attempt, w.job.payload, blob, fault))
                try:
                    handle(outbox.get(timeout=0.5))
                except queue_mod.Empty:
                    pass
                dead = [wid for wid, w in pool.items() if not w.proc.is_alive()]
                if dead:
                    drain()                  # what a worker said before it ended counts
                    for wid in dead:
                        w = pool.pop(wid)
                        if w.job is not None:
                            attempt_failed(w, f"worker process {w.proc.pid} ended with exit code "
                                              f"{w.proc.exitcode} while tracking", "")
                        w.proc.join()
                    busy = sum(w.job is not None for w in pool.values())
                    for _ in range(min(self.workers - len(pool), max(len(todo) - (len(pool) - busy), 0))):
                        start_worker()
                running = [w for w in pool.values() if w.job is not None]
                bar.show(out, len(running), out.frames + sum(w.frames for w in running), time.monotonic() - t0)
        except KeyboardInterrupt:
            interrupted = True
            raise
        finally:
            self._stop(pool.values(), interrupted)
            outbox.close()
            outbox.join_thread()

    @staticmethod
    def _stop(workers, now: bool) -> None:
        """End the workers: idle ones asked to leave, busy ones (or all, ``now``) terminated."""
        workers = list(workers)
        for w in workers:
            if w.proc.is_alive():
                if now or w.job is not None:
                    w.proc.terminate()
                else:
                    w.inbox.put(None)
        for w in workers:
            w.proc.join(timeout=10)
            if w.proc.is_alive():
                w.proc.kill()
                w.proc.join()
            w.inbox.cancel_join_thread()     # a terminated worker reads nothing more
            w.inbox.close()
