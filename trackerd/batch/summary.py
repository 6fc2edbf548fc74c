"""The summary of a batch: per recording and configuration, over its seeds, the frames, the
tracking states, the fitness and (with ground truth) the accuracy figures of ``trackerd eval``
(trackerd.track.offline.evaluate); written as DIR/summary.json and DIR/summary.md."""
from __future__ import annotations

import json
import statistics
from pathlib import Path

from trackerd.batch.plan import Plan, write_atomic

__all__ = ["summarize", "markdown", "write_summary"]

ACCURACY = ("mean_mm", "after_first_second_mean_mm", "frames_over_100mm", "after_first_second_over_100mm",
            "max_after_first_second_mm")


def _mean(values):
    values = [v for v in values if v is not None]
    return statistics.fmean(values) if values else None


def _row(plan: Plan, cid: str, label: str, failures: dict) -> dict:
    info = plan.recordings[cid]
    tasks = [t for t in plan.tasks if t.key["recording"] == cid and t.configuration == label]
    recs = [t.record for t in tasks if t.record is not None]
    states: dict[str, int] = {}
    from_backward = 0
    for r in recs:
        for k, v in r["states"].items():
            if k == "from_backward":          # passes 2: frames whose pose came from the backward pass
                from_backward += int(v)
            else:
                states[k] = states.get(k, 0) + int(v)
    row = {"recording": info.name, "path": info.path, "content_id": cid, "configuration": label,
           "config_hash": tasks[0].key["configuration"] if tasks else None,
           "seeds": [t.key["seed"] for t in tasks], "done": [t.key["seed"] for t in tasks if t.record is not None],
           "failed": [t.key["seed"] for t in tasks if t.id in failures],
           "frames": sorted({r["frames"] for r in recs}), "states": states, "from_backward": from_backward,
           "mean_fitness": _mean(r["fitness"]["mean"] for r in recs),
           "seconds_per_track": _mean(r["seconds"] for r in recs), "fps": _mean(r["fps"] for r in recs),
           "accuracy": None}
    accs = [r["accuracy"] for r in recs if r.get("accuracy")]
    if accs:
        mm = [a["mean_mm"] for a in accs]
        row["accuracy"] = {"seeds": len(accs), "mean_mm": statistics.fmean(mm), "median_mm": statistics.median(mm),
                           "best_mm": min(mm), "worst_mm": max(mm),
                           **{k: statistics.fmean(a[k] for a in accs) for k in ACCURACY[1:4]},
                           "max_after_first_second_mm": max(a["max_after_first_second_mm"] for a in accs),
                           "per_joint_mm": {j: statistics.fmean(a["per_joint_mm"][j] for a in accs)
                                            for j in accs[0]["per_joint_mm"]}}
    return row


def summarize(plan: Plan, failures: dict | None = None, outcome=None, skipped: int = 0) -> dict:
    """The summary document. ``failures``: failed.json documents by task id; ``outcome``: this
    run's :class:`~trackerd.batch.runner.Outcome`; ``skipped``: tasks finished before this run."""
    failures = failures or {}
    rows = [_row(plan, cid, c.label, failures) for cid in plan.recordings for c in plan.configurations]
    done = sum(t.record is not None for t in plan.tasks)
    return {
        "out": str(plan.out), "device": plan.device, "seeds": plan.seeds,
        "configurations": [{"label": c.label, "options": c.options, "source": c.source} for c in plan.configurations],
        "tasks": {"planned": len(plan.tasks), "finished": done, "finished_before": skipped,
                  "ran": 0 if outcome is None else outcome.done, "failed": len(failures),
                  "retried": 0 if outcome is None else outcome.retried,
                  "interrupted": bool(outcome is not None and outcome.interrupted),
                  "not_run": len(plan.tasks) - done - len(failures)},
        "this_run": None if outcome is None else {"frames": outcome.frames, "seconds": outcome.seconds,
                                                  "fps": outcome.fps},
        "recordings": rows,
        "runs": [{"recording": t.recording_name, "configuration": t.configuration, "seed": t.key["seed"],
                  "folder": str(t.folder), "frames": t.record["frames"], "states": t.record["states"],
                  "mean_fitness": t.record["fitness"]["mean"], "seconds": t.record["seconds"],
                  "attempt": t.record.get("attempt"),
                  "mean_mm": (t.record.get("accuracy") or {}).get("mean_mm")}
                 for t in plan.tasks if t.record is not None],
        "failed": list(failures.values()),
    }


def _f(v, fmt="{:.1f}") -> str:
    return "-" if v is None else fmt.format(v)


def _seeds(seeds: list[int]) -> str:
    """[1, 2, 3, 5] -> "1-3,5"."""
    out, run = [], []
    for s in sorted(seeds):
        if run and s == run[-1] + 1:
            run.append(s)
            continue
        if run:
            out.append(f"{run[0]}-{run[-1]}" if len(run) > 1 else str(run[0]))
        run = [s]
    if run:
        out.append(f"{run[0]}-{run[-1]}" if len(run) > 1 else str(run[0]))
    return ",".join(out)


def markdown(doc: dict) -> str:
    t = doc["tasks"]
    lines = [f"# trackerd batch: {doc['out']}", "",
             f"{t['finished']} of {t['planned']} tasks finished ({t['finished_before']} before this run), "
             f"{t['failed']} failed" + (f", {t['retried']} retried" if t["retried"] else "")
             + (f", {t['not_run']} not run (interrupted)" if t["interrupted"] else "")
             + f"; device {doc['device']}; seeds {_seeds(doc['seeds'])}."]
    if doc["this_run"] and doc["this_run"]["frames"]:
        r = doc["this_run"]
        lines.append(f"This run: {r['frames']} frames in {r['seconds']:.1f} s ({r['fps']:.1f} frames/s).")
    lines += ["", "| recording | configuration | seeds done | frames per track | states (all seeds) | mean fitness "
              "| mean error (mm) | best-worst seed (mm) | after 1 s (mm) | frames > 100 mm | s per track |",
              "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in doc["recordings"]:
        a = r["accuracy"] or {}
        states = ", ".join(f"{k} {v}" for k, v in sorted(r["states"].items(), key=lambda kv: -kv[1])) or "-"
        seeds = f"{len(r['done'])}/{len(r['seeds'])}" + (f" ({len(r['failed'])} failed)" if r["failed"] else "")
        lines.append(f"| {r['recording']} | {r['configuration']} | {seeds} | {', '.join(map(str, r['frames'])) or '-'} "
                     f"| {states} | {_f(r['mean_fitness'], '{:.4f}')} | {_f(a.get('mean_mm'))} "
                     f"| {_f(a.get('best_mm'))}-{_f(a.get('worst_mm'))} | {_f(a.get('after_first_second_mean_mm'))} "
                     f"| {_f(None if not a else 100 * a['frames_over_100mm'], '{:.1f} %')} "
                     f"| {_f(r['seconds_per_track'])} |")
    if doc["failed"]:
        lines += ["", "## Failed tasks", "", "| recording | configuration | seed | attempts | error |",
                  "|---|---|---|---|---|"]
        for f in doc["failed"]:
            err = f["error"].replace("|", "\\|").replace("\n", " ")
            lines.append(f"| {f['recording_name']} | {f['configuration']} | {f['seed']} | {f['attempts'] or '-'} "
                         f"| {err} |")
    return "\n".join(lines) + "\n"


def write_summary(plan: Plan, failures: dict | None = None, outcome=None, skipped: int = 0) -> tuple[Path, Path, dict]:
    """Write DIR/summary.json and DIR/summary.md (each atomically); returns their paths and the document."""
    doc = summarize(plan, failures, outcome, skipped)
    js, md = plan.out / "summary.json", plan.out / "summary.md"
    write_atomic(js, json.dumps(doc, indent=1).encode())
    write_atomic(md, markdown(doc).encode())
    return js, md, doc
