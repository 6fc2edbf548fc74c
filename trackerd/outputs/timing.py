"""WCET timing log: one JSON line per published frame, its summary and the timing diagram.

Format (docs/timing.md): every run starts with a header line ::

    {"type": "header", "format": "trackerd-timing", "version": 1, "period_ms": 16.667,
     "deadline_ms": 16.667, "t_wall": 1716.., "t_monotonic": 1234.5, "info": {...}}

followed by one line per frame ::

    {"type": "frame", "frame": 42, "seq": 41, "t_capture": 1716...,        # wall clock, s
     "ms":   {"acquisition": 1.2, "queue_wait": 0.3, "processing": 4.1, "estimation": 9.8, "publish": 0.05},
     "span": {"acquisition": [t_start, t_end], ...},                      # time.monotonic(), s
     "end_to_end_ms": 17.9, "deadline_miss": true, "overrun": false, "drops": {"publish_queue": 0}}

* ``end_to_end_ms`` runs from the (oldest valid) **capture timestamp** to the end of publishing, so
  any time a frame spends queued behind a slow stage is included (no coordinated omission).
* ``deadline_miss``: latency — ``end_to_end_ms > deadline_ms`` (default deadline: the frame period).
* ``overrun``: throughput — one pipeline stage (not a queue wait) took longer than a frame period, so
  that stage cannot keep up with the cameras and frames will be dropped upstream.
* ``drops``: cumulative drop counters per stage at the time of the line.

Each line is written by a single ``write(2)`` of the whole line on an unbuffered file, so after a
SIGKILL every complete line is valid JSON; at most the last line is cut, which :func:`summarize`
tolerates with a warning.
"""
from __future__ import annotations

import json
import logging
import math
import os
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from trackerd.errors import InputError

__all__ = ["TimingLog", "STAGES", "LANES", "summarize", "read_log", "TimingData", "format_summary",
           "draw_timing_diagram"]

log = logging.getLogger(__name__)

FORMAT = "trackerd-timing"
VERSION = 1
# The stages the daemon reports, in pipeline order. Names ending in "wait"/"queue" are queue waits:
# they count towards latency but not towards a stage overrun.
STAGES = ("acquisition", "queue_wait", "processing", "evaluation_queue", "estimation", "publish_queue", "publish")
# Lanes of the timing diagram (one thread/stage each).
LANES = ("acquisition", "processing", "estimation", "publish")


def _is_wait(stage: str) -> bool:
    return stage.endswith("wait") or stage.endswith("queue")


class TimingLog:
    """Appends the per-frame timing records of one run to ``path`` (thread-safe); the run's header
    goes in with its first frame, so a run without frames leaves the file as it was.

    ``period_ms`` is the camera frame period; ``deadline_ms`` the end-to-end latency budget (default:
    the period). ``fsync=True`` also forces every line to disk (slower; survives power loss, not only
    a killed process).
    """

    def __init__(self, path, period_ms: float, *, deadline_ms: float | None = None, fsync: bool = False,
                 info: dict | None = None):
        if not (isinstance(period_ms, (int, float)) and math.isfinite(period_ms) and period_ms > 0):
            raise InputError(None, "timing.period_ms", "a positive number of milliseconds", period_ms)
        if deadline_ms is not None and not (math.isfinite(deadline_ms) and deadline_ms > 0):
            raise InputError(None, "timing.deadline_ms", "a positive number of milliseconds", deadline_ms)
        self.path = Path(path)
        self.period_ms = float(period_ms)
        self.deadline_ms = float(deadline_ms if deadline_ms is not None else period_ms)
        self.fsync = fsync
        self.frames = 0
        self.deadline_misses = 0
        self.overruns = 0
        self._lock = threading.Lock()
        self._cut_line = False
        if self.path.exists() and self.path.stat().st_size > 0:
            self._check_appendable()
        self.path.parent.mkdir(parents=True, exist_ok=True)
        # The header is written with the first frame: a run that never publishes (a start that
        # fails on a busy port, a stop before the first pose) adds no empty run to the log.
        self._header = {"type": "header", "format": FORMAT, "version": VERSION, "period_ms": self.period_ms,
                        "deadline_ms": self.deadline_ms, "t_wall": time.time(), "t_monotonic": time.monotonic(),
                        "pid": os.getpid(), "info": dict(info or {})}
        self._f = None
        self._closed = False

    def _open(self) -> None:
        """Open the file and write the run's header (with the lock held)."""
        # buffering=0: each write() is one system call with the whole line (no partial lines from a
        # buffer flushed halfway when the process dies).
        self._f = open(self.path, "ab", buffering=0)
        if self._cut_line:            # a previous run was killed mid-line: terminate the fragment
            self._f.write(b"\n")
        self._put(self._header)

    def _check_appendable(self) -> None:
        with open(self.path, "rb") as f:
            first = f.readline()
            f.seek(0, os.SEEK_END)
            size = f.tell()
            f.seek(max(0, size - 1))
            last = f.read(1)
        try:
            ok = json.loads(first).get("format") == FORMAT
        except (ValueError, AttributeError):
            ok = False
        if not ok:
            raise InputError(self.path, "line 1", f"a {FORMAT} header (refusing to append to another file)",
                             first[:80].decode("utf-8", "replace"))
        self._cut_line = last != b"\n"

    def _put(self, rec: dict) -> None:
        view = memoryview((json.dumps(rec, separators=(",", ":"), allow_nan=False) + "\n").encode())
        while view:
            n = self._f.write(view)
            view = view[n:]
        if self.fsync:
            os.fsync(self._f.fileno())

    def _write(self, rec: dict) -> None:
        with self._lock:
            if self._closed:
                raise ValueError(f"{self.path}: the timing log is closed")
            if self._f is None:
                self._open()
            self._put(rec)

    def record(self, *, frame: int, seq: int, spans: dict[str, tuple[float, float]],
               t_capture: float | None = None, t_publish: float | None = None,
               end_to_end_ms: float | None = None, drops: dict[str, int] | int | None = None,
               extra: dict | None = None) -> dict:
        """Write the line of one frame and return it.

        ``spans``: stage -> (t_start, t_end) in ``time.monotonic()`` seconds. A ``queue_wait`` span
        between acquisition and processing is derived when absent. ``t_capture`` and ``t_publish`` are
        wall-clock seconds; ``end_to_end_ms`` defaults to their difference.
        """
        spans = {str(k): (float(a), float(b)) for k, (a, b) in spans.items()}
        if "queue_wait" not in spans and "acquisition" in spans and "processing" in spans:
            spans["queue_wait"] = (spans["acquisition"][1], spans["processing"][0])
        order = {s: i for i, s in enumerate(STAGES)}
        names = sorted(spans, key=lambda s: (order.get(s, len(order)), s))
        ms = {s: round((spans[s][1] - spans[s][0]) * 1000.0, 4) for s in names}
        if end_to_end_ms is None and t_capture is not None and t_publish is not None:
            end_to_end_ms = (t_publish - t_capture) * 1000.0
        e2e = None if end_to_end_ms is None or not math.isfinite(end_to_end_ms) else round(float(end_to_end_ms), 4)
        miss = e2e is not None and e2e > self.deadline_ms
        work = [v for s, v in ms.items() if not _is_wait(s)]
        overrun = bool(work) and max(work) > self.period_ms
        if isinstance(drops, int):
            drops = {"total": drops}
        rec = {"type": "frame", "frame": int(frame), "seq": int(seq),
               "t_capture": None if t_capture is None or not math.isfinite(t_capture) else round(float(t_capture), 6),
               "ms": ms, "span": {s: [round(spans[s][0], 7), round(spans[s][1], 7)] for s in names},
               "end_to_end_ms": e2e, "deadline_miss": miss, "overrun": overrun,
               "drops": {str(k): int(v) for k, v in (drops or {}).items()}}
        if extra:
            rec.update({k: v for k, v in extra.items() if k not in rec})
        self._write(rec)
        with self._lock:
            self.frames += 1
            self.deadline_misses += miss
            self.overruns += overrun
        return rec

    def close(self) -> None:
        with self._lock:
            self._closed = True
            if self._f is not None and not self._f.closed:
                if self.fsync:
                    os.fsync(self._f.fileno())
                self._f.close()

    def __enter__(self) -> "TimingLog":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


# --------------------------------------------------------------------------------------------------
# reading and summarising
# --------------------------------------------------------------------------------------------------

@dataclass
class TimingData:
    """The parsed log: headers (one per run) and frame records (each tagged with its run index)."""

    path: Path
    headers: list[dict] = field(default_factory=list)
    frames: list[dict] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)
    truncated: bool = False


def _bad(path, lineno, expected, got):
    return InputError(path, f"line {lineno}", expected, got)


def _check_frame(path, lineno, rec) -> None:
    for key, typ in (("frame", int), ("seq", int), ("ms", dict), ("span", dict), ("deadline_miss", bool),
                     ("overrun", bool), ("drops", dict)):
        if not isinstance(rec.get(key), typ) or (typ is int and isinstance(rec.get(key), bool)):
            raise _bad(path, lineno, f"a frame record with '{key}' ({typ.__name__})", rec.get(key))
    for s, v in rec["ms"].items():
        if not isinstance(v, (int, float)) or isinstance(v, bool):
            raise _bad(path, lineno, f"ms.{s}: a number", v)
    for s, v in rec["span"].items():
        if not (isinstance(v, list) and len(v) == 2 and all(isinstance(x, (int, float)) for x in v)):
            raise _bad(path, lineno, f"span.{s}: [t_start, t_end]", v)
    e = rec.get("end_to_end_ms")
    if e is not None and (not isinstance(e, (int, float)) or isinstance(e, bool)):
        raise _bad(path, lineno, "end_to_end_ms: a number or null", e)


def read_log(path) -> TimingData:
    """Parse a timing log (``.gz``: gzip-compressed). A cut last line (the process was killed) is
    skipped with a warning; any other malformed line raises :class:`InputError` naming the line."""
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "file", "an existing timing log", "not found")
    data = TimingData(path)
    raw = path.read_bytes()
    if path.suffix == ".gz":        # an archived log (docs/bench keeps them compressed)
        import gzip
        try:
            raw = gzip.decompress(raw)
        except (OSError, EOFError) as e:
            raise InputError(path, "file", "a gzip-compressed timing log", str(e)) from None
    lines = raw.split(b"\n")
    ends_clean = raw.endswith(b"\n")
    if ends_clean:
        lines = lines[:-1]
    if not lines or not lines[0].strip():
        raise _bad(path, 1, f"a {FORMAT} header line", "an empty file")
    run = -1
    for i, line in enumerate(lines, start=1):
        last = i == len(lines)
        if not line.strip():
            continue
        try:
            rec = json.loads(line)
        except (ValueError, UnicodeDecodeError) as e:
            # An unterminated last line, or a fragment terminated when a later run appended
            # (TimingLog adds the missing newline), is a killed writer's partial line.
            header_next = not last and lines[i].startswith(b'{"type":"header"')
            if i > 1 and ((last and not ends_clean) or header_next):
                data.truncated = True
                data.warnings.append(f"{path}: line {i} is incomplete (writer killed?); ignored")
                log.warning(data.warnings[-1])
                continue
            raise _bad(path, i, "a JSON object", f"{line[:60]!r} ({e})") from None
        if not isinstance(rec, dict):
            raise _bad(path, i, "a JSON object", rec)
        if i == 1 and (rec.get("type") != "header" or rec.get("format") != FORMAT):
            raise _bad(path, 1, f"a {FORMAT} header (this is not a timing log)", line[:80].decode("utf-8", "replace"))
        if rec.get("type") == "header":
            if rec.get("version") != VERSION:
                raise _bad(path, i, f"timing log version {VERSION}", rec.get("version"))
            for key in ("period_ms", "deadline_ms"):
                v = rec.get(key)
                if not isinstance(v, (int, float)) or isinstance(v, bool) or not v > 0:
                    raise _bad(path, i, f"header {key}: a positive number", v)
            data.headers.append(rec)
            run += 1
        elif rec.get("type") == "frame":
            _check_frame(path, i, rec)
            rec["_run"] = run
            data.frames.append(rec)
        else:
            raise _bad(path, i, "type 'header' or 'frame'", rec.get("type"))
    return data


def _stats(values) -> dict:
    a = np.asarray(values, dtype=np.float64)
    if a.size == 0:
        return {"count": 0, "mean": None, "p50": None, "p95": None, "p99": None, "max": None}
    p50, p95, p99 = np.percentile(a, [50, 95, 99])
    return {"count": int(a.size), "mean": float(a.mean()), "p50": float(p50), "p95": float(p95),
            "p99": float(p99), "max": float(a.max())}


def summarize(path, deadline_ms: float | None = None) -> dict:
    """Per-stage statistics of a timing log (ms): count, mean, p50, p95, p99 and max (observed WCET).

    ``deadline_ms`` re-evaluates latency misses against another deadline (default: as logged).
    Also: deadline misses, overruns, drops (summed over runs, from each run's last line), frames
    skipped (gaps in the source frame index within a run: frames that were never published, which a
    latency histogram alone would hide), frames, runs and the covered wall time.
    """
    data = read_log(path)
    stages: dict[str, list[float]] = {}
    e2e: list[float] = []
    misses = overruns = skipped = 0
    drops_by_run: dict[int, dict[str, int]] = {}
    prev: dict[int, int] = {}
    caps: list[float] = []
    for rec in data.frames:
        run = rec["_run"]
        for s, v in rec["ms"].items():
            stages.setdefault(s, []).append(float(v))
        e = rec.get("end_to_end_ms")
        if e is not None:
            e2e.append(float(e))
        if deadline_ms is None:
            misses += bool(rec["deadline_miss"])
        else:
            misses += e is not None and float(e) > deadline_ms
        overruns += bool(rec["overrun"])
        drops_by_run[run] = rec["drops"]
        if run in prev and rec["frame"] > prev[run] + 1:
            skipped += rec["frame"] - prev[run] - 1
        prev[run] = rec["frame"]
        if rec.get("t_capture") is not None:
            caps.append(rec["t_capture"])
    order = {s: i for i, s in enumerate(STAGES)}
    drops: dict[str, int] = {}
    for d in drops_by_run.values():
        for k, v in d.items():
            drops[k] = drops.get(k, 0) + int(v)
    h0 = data.headers[0]
    return {
        "path": str(data.path),
        "frames": len(data.frames),
        "runs": len(data.headers),
        "period_ms": h0["period_ms"],
        "deadline_ms": h0["deadline_ms"] if deadline_ms is None else float(deadline_ms),
        "stages": {s: _stats(stages[s]) for s in sorted(stages, key=lambda s: (order.get(s, 99), s))},
        "end_to_end": _stats(e2e),
        "deadline_misses": int(misses),
        "overruns": int(overruns),
        "drops": drops,
        "drops_total": int(sum(drops.values())),
        "frames_skipped": int(skipped),
        "duration_s": float(max(caps) - min(caps)) if len(caps) > 1 else 0.0,
        "truncated": data.truncated,
        "warnings": list(data.warnings),
    }


def format_summary(s: dict) -> str:
    """The summary as a fixed-width text table."""
    def f(x):
        return "-" if x is None else f"{x:9.3f}"
    rows = [f"{'stage':16s}{'count':>8s}{'mean':>10s}{'p50':>10s}{'p95':>10s}{'p99':>10s}{'max':>10s}   (ms)"]
    for name, st in list(s["stages"].items()) + [("end_to_end", s["end_to_end"])]:
        rows.append(f"{name:16s}{st['count']:8d} " + " ".join(f(st[k]) for k in ("mean", "p50", "p95", "p99", "max")))
    fr = max(s["frames"], 1)
    rows += ["",
             f"frames {s['frames']} in {s['runs']} run(s), {s['duration_s']:.1f} s; period {s['period_ms']:.3f} ms, "
             f"deadline {s['deadline_ms']:.3f} ms",
             f"deadline misses (end-to-end > deadline): {s['deadline_misses']} ({100.0 * s['deadline_misses'] / fr:.2f}%)",
             f"overruns (a stage > period): {s['overruns']}",
             f"drops: {s['drops_total']}" + (" (" + ", ".join(f"{k} {v}" for k, v in sorted(s['drops'].items())) + ")"
                                            if s["drops"] else ""),
             f"frames skipped (gaps in frame index): {s['frames_skipped']}"]
    if s["duration_s"] < 3600:
        rows.append("note: run shorter than 1 h; WCET figures are not representative (take them under load)")
    for w in s["warnings"]:
        rows.append(f"warning: {w}")
    return "\n".join(rows)


# --------------------------------------------------------------------------------------------------
# timing diagram (the paper's Fig. 8 style)
# --------------------------------------------------------------------------------------------------

def draw_timing_diagram(path, png, *, start: int | None = None, frames: int = 8,
                        deadline_ms: float | None = None, title: str | None = None) -> Path:
    """Draw a Gantt chart (one lane per pipeline stage, one bar per frame, colour = frame) of
    ``frames`` consecutive records from frame index ``start`` (default: the first of the last run),
    above a histogram of the end-to-end latency of the whole log. Returns the PNG path."""
    # Figure + the Agg canvas directly: no pyplot, so no global backend or figure state is touched.
    try:
        import matplotlib  # noqa: F401
    except ImportError:
        raise RuntimeError("the timing plot needs matplotlib: pip install 'trackerd[plots]'") from None
    from matplotlib import colormaps
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    from matplotlib.ticker import MaxNLocator

    data = read_log(path)
    if not data.frames:
        raise InputError(path, "frames", "at least one frame record to draw", "none")
    last_run = data.frames[-1]["_run"]
    recs = [r for r in data.frames if r["_run"] == last_run]
    if start is not None:
        recs = [r for r in recs if r["frame"] >= start]
        if not recs:
            raise InputError(path, "frame", f"a frame >= {start} in the last run", "none")
    recs = recs[:max(1, frames)]
    hdr = data.headers[last_run]
    dl = hdr["deadline_ms"] if deadline_ms is None else deadline_ms
    lanes = [s for s in LANES if any(s in r["span"] for r in recs)]
    lanes += sorted({s for r in recs for s in r["span"] if s not in lanes and not _is_wait(s)})
    offset = hdr.get("t_wall", 0.0) - hdr.get("t_monotonic", 0.0)     # wall - monotonic, this run
    caps = [r["t_capture"] - offset for r in recs if r.get("t_capture") is not None] if "t_wall" in hdr else []
    t0 = min([v[0] for r in recs for v in r["span"].values()] + caps)

    t_end = max(v[1] for r in recs for v in r["span"].values())
    min_w = max((t_end - t0) * 1e3 * 0.003, 0.01)      # sub-ms stages (publish) stay visible
    fig = Figure(figsize=(11, 6.5), dpi=110)
    FigureCanvasAgg(fig)
    gs = fig.add_gridspec(2, 1, height_ratios=[2.2, 1.0], hspace=0.38)
    ax = fig.add_subplot(gs[0])
    cmap = colormaps["tab10"]
    for k, r in enumerate(recs):
        color = cmap(k % 10)
        for li, lane in enumerate(lanes):
            if lane in r["span"]:
                a, b = r["span"][lane]
                ax.broken_barh([((a - t0) * 1e3, max((b - a) * 1e3, min_w))], (li - 0.38, 0.76),
                               facecolors=color, edgecolors="black", linewidth=0.5)
                if (b - a) * 1e3 > 0.08 * hdr["period_ms"]:
                    ax.text((a - t0) * 1e3 + (b - a) * 5e2, li, str(r["frame"]), ha="center", va="center",
                            fontsize=7)
        # the frame's waits as thin lines, so queueing is visible between the lanes
        # (drawn on the lane of the stage the frame waits for: the one starting closest to the wait's end)
        work = [(x, v) for x, v in r["span"].items() if x in lanes]
        for s, (a, b) in r["span"].items():
            if _is_wait(s) and b > a and work:
                nxt = min(work, key=lambda xv: abs(xv[1][0] - b))[0]
                li = lanes.index(nxt)
                ax.plot([(a - t0) * 1e3, (b - t0) * 1e3], [li, li], color=color, linewidth=1.5, alpha=0.9)
    # capture instants (wall clock mapped to monotonic through the run header) as markers: the
    # end-to-end latency runs from here, so the gap before the acquisition bar is visible too
    if "acquisition" in lanes and "t_wall" in hdr and "t_monotonic" in hdr:
        li = lanes.index("acquisition")
        for k, r in enumerate(recs):
            if r.get("t_capture") is not None:
                ax.plot([(r["t_capture"] - offset - t0) * 1e3], [li - 0.45], marker="v", color=cmap(k % 10),
                        markeredgecolor="black", markersize=6, linestyle="none")
    period = hdr["period_ms"]
    xmax = ax.get_xlim()[1]
    for k in range(int(xmax // period) + 1):
        ax.axvline(k * period, color="grey", linewidth=0.4, linestyle=":")
    ax.set_yticks(range(len(lanes)))
    ax.set_yticklabels(lanes)
    ax.invert_yaxis()
    ax.set_xlabel("time [ms] (dotted: frame period %.2f ms; triangles: capture time; thin lines: queue waits)" % period)
    ax.set_title(title or f"trackerd timing: frames {recs[0]['frame']}-{recs[-1]['frame']} ({data.path.name})")

    hx = fig.add_subplot(gs[1])
    e2e = [r["end_to_end_ms"] for r in data.frames if r.get("end_to_end_ms") is not None]
    if e2e:
        top = max(max(e2e), dl) * 1.05
        hx.hist(e2e, bins=np.linspace(0.0, top, 81), color="#4c72b0", edgecolor="white", linewidth=0.3)
        hx.axvline(dl, color="red", linewidth=1.2, label=f"deadline {dl:.2f} ms")
        p99 = float(np.percentile(e2e, 99))
        hx.axvline(p99, color="orange", linewidth=1.0, linestyle="--", label=f"p99 {p99:.2f} ms")
        hx.axvline(max(e2e), color="black", linewidth=1.0, linestyle=":", label=f"max {max(e2e):.2f} ms")
        hx.legend(fontsize=8)
    else:
        hx.text(0.5, 0.5, "no end-to-end latencies in the log", ha="center", va="center", transform=hx.transAxes)
    hx.set_xlim(left=0)
    hx.yaxis.set_major_locator(MaxNLocator(integer=True))
    hx.set_xlabel("end-to-end latency, capture -> published [ms] (all frames of the log)")
    hx.set_ylabel("frames")
    png = Path(png)
    png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(png, format="png")
    return png
