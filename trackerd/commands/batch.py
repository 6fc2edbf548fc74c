"""``trackerd batch RECORDINGS... --out DIR``: every (recording, configuration, seed) tracked as
``trackerd track`` tracks it, on a pool of worker processes here or as Ray tasks on this machine or a
cluster, resumable (docs/batch.md)."""
from __future__ import annotations

import argparse
import sys


def _gpus(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        v = -1.0
    if not 0.0 <= v <= 64:
        raise argparse.ArgumentTypeError(f"a number of GPUs per task, e.g. 1 or 0.25 (got {text!r})")
    return v


def add_arguments(p: argparse.ArgumentParser) -> None:
    from trackerd.batch.plan import parse_seeds
    from trackerd.batch.runner import BACKENDS
    p.add_argument("recordings", nargs="+", metavar="RECORDING", help="recording folders (or their manifest.yaml)")
    p.add_argument("--out", "-o", required=True, help="output folder: runs/ per task, summary.json, summary.md")
    p.add_argument("--config", default=None, metavar="C.yaml",
                   help="batch configurations: 'configurations: {LABEL: {tracker: {...}, processing: {...}, "
                        "passes: 2, ...}}' (the options of trackerd track; docs/batch.md)")
    p.add_argument("--tracker", action="append", default=[], metavar="JSON",
                   help="a configuration of tracker settings, as trackerd track --tracker "
                        "(LABEL=JSON to name it); repeat for several")
    p.add_argument("--seeds", type=parse_seeds, default=[0], help="seeds, e.g. 1-8 or 1,3,5 (default 0, as trackerd track)")
    p.add_argument("--frames", type=int, default=None, help="frames per track, for configurations that set none")
    p.add_argument("--device", default="cpu", help="Warp device of every task: cpu or cuda:0 (a task's GPU, as Ray "
                   "assigns it, is its cuda:0)")
    p.add_argument("--backend", choices=BACKENDS, default="auto",
                   help="local: worker processes on this machine; ray: Ray tasks (pip install 'trackerd[batch]'); "
                        "auto (default): ray when --address is given or Ray is installed, else local")
    p.add_argument("--address", default=None, metavar="auto|HOST:PORT",
                   help="join a running Ray cluster (ray start --head); default: a local Ray on this machine")
    p.add_argument("--gpus-per-task", type=_gpus, default=None, metavar="F",
                   help="ray: GPUs each task takes, 0.25 runs four tasks per card (default: 1 with a cuda device, else 0)")
    p.add_argument("--cpus-per-task", type=float, default=1.0, help="CPUs each task takes (default 1)")
    p.add_argument("--cpus", type=int, default=None,
                   help="CPUs of this machine to use (local: CPUs / cpus-per-task workers; ray: the local Ray's CPUs); "
                        "default all")
    p.add_argument("--ship", choices=("auto", "always", "never"), default="auto",
                   help="send recordings with their tasks: auto (those up to 64 MB, when joining a cluster), "
                        "always, never (workers read the folders where they are)")
    p.add_argument("--force", action="store_true", help="track finished tasks again")
    p.add_argument("--quiet", action="store_true", help="no progress line")


def run(args) -> int:
    from trackerd.batch.execute import run_plan
    from trackerd.batch.plan import Configuration, load_configurations, plan_batch, tracker_configurations
    from trackerd.batch.runner import open_runner
    from trackerd.errors import ConfigError
    if args.frames is not None and args.frames < 1:
        raise ConfigError("--frames", "(value)", "a number of frames >= 1", args.frames)
    confs = (load_configurations(args.config) if args.config else []) + tracker_configurations(args.tracker)
    if not confs:
        confs = [Configuration("default")]
    labels = [c.label for c in confs]
    dup = sorted({x for x in labels if labels.count(x) > 1})
    if dup:
        raise ConfigError(args.config or "--tracker", "configurations", "distinct labels", dup)
    gpus = args.gpus_per_task
    if gpus is None:
        gpus = 1.0 if args.device.startswith("cuda") else 0.0
    # before any work: a bad choice of backend (or a missing Ray) is named at once
    runner = open_runner(args.backend, address=args.address, cpus=args.cpus, cpus_per_task=args.cpus_per_task,
                         gpus_per_task=gpus, progress=not args.quiet)
    ship = {"always": "always", "never": "never"}.get(args.ship, "small" if args.address else "never")
    plan = plan_batch(args.recordings, confs, args.seeds, args.device, args.out, frames=args.frames, ship=ship,
                      force=args.force)
    todo = len(plan.todo)
    print(f"{len(plan.tasks)} tasks ({len(plan.recordings)} recordings x {len(confs)} configurations x "
          f"{len(args.seeds)} seeds on {args.device}): {len(plan.tasks) - todo} finished before, {todo} to run"
          + (f" ({runner.name})" if todo else ""), flush=True)
    if todo:
        with runner:
            outcome, doc = run_plan(plan, runner)
    else:       # nothing to run: no workers started, the summary written again
        outcome, doc = run_plan(plan, None)
    from trackerd.batch.summary import markdown
    print(markdown(doc), end="")
    print(f"summary: {plan.out / 'summary.json'}, {plan.out / 'summary.md'}")
    if outcome.interrupted:
        print("interrupted: the finished tasks are kept; run the same command again to go on", file=sys.stderr)
        return 130
    return 1 if doc["tasks"]["failed"] else 0

