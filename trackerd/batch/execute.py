"""A planned batch, run: its unfinished tasks through a :class:`~trackerd.batch.runner.Runner`,
each result stored as it comes, then the summary."""
from __future__ import annotations

import logging
from typing import Callable

from trackerd.batch.plan import BatchTask, Plan, pack_recording, write_failure, write_result
from trackerd.batch.runner import Job, Outcome, Runner
from trackerd.batch.summary import write_summary
from trackerd.batch.task import track_task

log = logging.getLogger(__name__)

__all__ = ["run_plan"]


def run_plan(plan: Plan, runner: Runner | None, *, after_result: Callable[[BatchTask], None] | None = None
             ) -> tuple[Outcome, dict]:
    """Run the plan's unfinished tasks (seed by seed, so that a batch stopped early has its first
    seeds on every recording), store each result (trackerd.batch.plan.write_result) and each failure
    (failed.json), and write DIR/summary.json and DIR/summary.md, also after Ctrl-C. Returns this
    run's outcome and the summary document. ``after_result(task)``: called once a task is stored."""
    from trackerd.formats.recording import Recording
    todo = sorted(plan.todo, key=lambda t: plan.seeds.index(t.key["seed"]))
    skipped = len(plan.tasks) - len(todo)
    by_id = {t.id: t for t in todo}
    blobs = {cid: pack_recording(Recording.open(info.path, check_media=False))
             for cid, info in plan.recordings.items() if info.ship and any(t.key["recording"] == cid for t in todo)}
    jobs = [Job(t.id, t.label, {"recording": t.recording, "options": t.options},
                blob=t.key["recording"] if t.ship else None) for t in todo]
    failures: dict[str, dict] = {}

    def on_result(job: Job, value: dict, attempt: int) -> int:
        task = by_id[job.id]
        write_result(task, value["record"], value["poses"])
        if after_result is not None:
            after_result(task)
        return int(value["record"]["frames"])

    def on_failure(job: Job, line: str, detail: str, attempts: int | None) -> None:
        task = by_id[job.id]
        failures[task.id] = write_failure(task, line, detail, attempts)
        log.error("%s: failed (%s attempts): %s", task.label, attempts or "?", line)

    if jobs and runner is None:
        raise ValueError(f"run_plan: {len(jobs)} tasks to run and no runner")
    outcome = runner.run(track_task, jobs, on_result, on_failure, blobs) if jobs else Outcome()
    _, _, doc = write_summary(plan, failures, outcome, skipped)
    return outcome, doc
