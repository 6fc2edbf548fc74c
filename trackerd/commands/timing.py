"""``trackerd timing LOG``: summarize a WCET timing log (per stage count, mean, p50, p95, p99, max;
deadline misses, overruns, drops) and optionally draw the timing diagram as a PNG."""
from __future__ import annotations

import argparse
import json
from pathlib import Path

from trackerd.outputs.timing import draw_timing_diagram, format_summary, summarize


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("log", type=Path, help="timing log (JSON lines written by the daemon)")
    p.add_argument("--deadline", type=float, metavar="MS",
                   help="count latency misses against this deadline instead of the logged one")
    p.add_argument("--png", type=Path, metavar="FILE", help="draw the timing diagram (Gantt + latency histogram)")
    p.add_argument("--start", type=int, metavar="FRAME", help="first frame of the diagram's window")
    p.add_argument("--frames", type=int, default=8, metavar="N", help="frames in the diagram's window (default 8)")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")


def run(args) -> int:
    if args.deadline is not None and not args.deadline > 0:
        from trackerd.errors import InputError
        raise InputError(None, "--deadline", "a positive number of milliseconds", args.deadline)
    s = summarize(args.log, deadline_ms=args.deadline)
    print(json.dumps(s, indent=2) if args.json else format_summary(s))
    if args.png:
        out = draw_timing_diagram(args.log, args.png, start=args.start, frames=args.frames,
                                  deadline_ms=args.deadline)
        print(f"timing diagram: {out}")
    return 0
