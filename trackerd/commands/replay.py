"""``trackerd replay RECORDING``: play a recording folder through the daemon's pipeline as if it were
live (same threads, ring buffer, publisher, timing log), optionally on top of a configuration file.

``--lossless`` tracks every frame set in order (the readers wait for the tracker); without it the
replay is live: frames are released on their timestamps and when the tracker falls behind the latest
frame set wins and the overwritten ones are counted as drops. A live replay whose tracker cannot keep
the recording's pace says so once, early, with the measured rate and what to change (:class:`PaceCheck`).

``--poses OUT`` (or the ``-c`` configuration's ``publisher.poses_jsonl``) follows the rule of every
poses file (trackerd.outputs.posefile): an existing OUT needs ``--overwrite`` (the new file replaces
it when the replay ends) or ``--append``; a Ctrl-C or
SIGTERM is the normal end of a replay (exit 0, as for the daemon). A camera that ends before the
others is left out of the frame sets after its end, and the replay goes on until the last camera
ends (the same rule as ``trackerd track``).
"""
from __future__ import annotations

import argparse
import logging
import sys
import threading
import time
from pathlib import Path

from trackerd import schema
from trackerd.commands import json_option
from trackerd.outputs.posefile import PoseTarget, add_mode_arguments, mode_from_args

log = logging.getLogger("trackerd.replay")


def _speed(text: str):
    if text == "max":
        return "max"
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a speed factor > 0 or 'max', got {text!r}") from None
    if not v > 0:
        raise argparse.ArgumentTypeError(f"expected a speed factor > 0 or 'max', got {text!r}")
    return v


def _size(text: str):
    try:
        w, h = (int(x) for x in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected WIDTHxHEIGHT such as 240x135, got {text!r}") from None
    return [w, h]


def add_replay_arguments(parser, *, recording: bool = True) -> None:
    """The options shared by replay and demo."""
    from trackerd.outputs.viewer import add_rerun_argument

    if recording:
        parser.add_argument("recording", metavar="RECORDING", help="recording folder (or its manifest.yaml)")
        parser.add_argument("-c", "--config", metavar="CONFIG.yaml",
                            help="base configuration; the recording replaces its sources and calibration")
    parser.add_argument("--speed", type=_speed, default=None, metavar="X|max",
                        help="replay speed factor, or 'max' (as fast as the pipeline goes; default 1.0)")
    parser.add_argument("--lossless", action="store_true", default=None,
                        help="track every frame set, in order (the ring buffer waits instead of dropping); "
                             "the default with --speed max")
    parser.add_argument("--live", action="store_true", default=None,
                        help="latest frame set wins, overwritten sets are counted as drops (the default "
                             "except with --speed max)")
    parser.add_argument("--loop", action="store_true", default=None, help="start again at the end")
    parser.add_argument("--frames", type=int, default=None, metavar="N", help="stop after N frame sets")
    parser.add_argument("--particles", type=int, default=None, metavar="N", help="PSO particles per device")
    parser.add_argument("--iterations", type=int, default=None, metavar="K", help="PSO iterations per frame")
    parser.add_argument("--seed", type=int, default=None, help="random seed of the swarm")
    parser.add_argument("--tracker", default=None, metavar="JSON",
                        help="JSON object of extra tracker settings (TrackerConfig fields), e.g. "
                             "'{\"advanced\": {\"init_slice\": 2}}'")
    parser.add_argument("--device", action="append", default=None, metavar="DEV",
                        help="compute device: cpu, cuda, cuda:N (repeat for several)")
    parser.add_argument("--fallback-to-cpu", action="store_true", default=None,
                        help="run on the CPU when a CUDA device is missing (instead of exiting)")
    parser.add_argument("--tracking-size", type=_size, default=None, metavar="WxH",
                        help="tracking resolution, e.g. 480x270")
    parser.add_argument("--processing-device", default=None, metavar="host|auto|DEV",
                        help="where image processing runs: host (OpenCV threads), auto (the tracker's CUDA "
                             "device when there is one) or a device (processing.device)")
    parser.add_argument("--body", default=None, metavar="PRESET", help="body preset (or 'recording')")
    parser.add_argument("--height", default=None, metavar="M|auto", help="subject height in metres, or auto")
    parser.add_argument("--poses", default=None, metavar="OUT.jsonl",
                        help="write every pose to this file; an existing one needs --overwrite or --append")
    add_mode_arguments(parser, "--poses")
    parser.add_argument("--timing", default=None, metavar="LOG.jsonl", help="write the WCET timing log here")
    parser.add_argument("--deadline-ms", type=float, default=None, help="end-to-end latency budget")
    parser.add_argument("--endpoint", default=None, metavar="ZMQ",
                        help="publisher endpoint (default tcp://127.0.0.1:5555, which a second instance "
                             "finds taken; tcp://127.0.0.1:* picks a free port)")
    parser.add_argument("--record-input", default=None, metavar="DIR", help="also record the raw input here")
    add_rerun_argument(parser)


def rerun_doc(spec, args=None) -> dict | None:
    """The config's ``rerun`` section that ``--rerun MODE [ARG]`` (and its companion options) ask for."""
    if not spec:
        return None
    mode, target = spec
    remote = {"allow_remote": True} if getattr(args, "rerun_allow_remote", False) else {}
    if getattr(args, "rerun_linger", 0.0):
        remote["linger_s"] = float(args.rerun_linger)
    if mode == "save":
        return {"mode": "save", "path": str(Path(target).absolute())}
    if mode == "connect":
        from trackerd.outputs.viewer import DEFAULT_CONNECT_URL
        return {"mode": "connect", "address": target or DEFAULT_CONNECT_URL}
    if mode == "serve":
        from trackerd.outputs.viewer import parse_serve_address
        host, port = parse_serve_address(target)
        return {"mode": "serve", "bind": host, "port": port, **remote}
    if mode == "web":
        from trackerd.outputs.viewer import DEFAULT_SERVE_PORT, DEFAULT_WEB_PORT, parse_serve_address
        host, port = parse_serve_address(target, DEFAULT_WEB_PORT, field="--rerun web", allow_zero=True)
        return {"mode": "web", "bind": host, "web_port": port,
                "port": int(getattr(args, "rerun_relay_port", DEFAULT_SERVE_PORT)), **remote}
    return {"mode": mode}


def replay_doc(args, base: dict | None = None, recording=None) -> dict:
    """The configuration mapping for a replay: ``base`` (a config file's mapping) with the recording and
    the command-line options applied. Paths from the command line are made absolute (cwd-relative)."""
    doc = {k: (dict(v) if isinstance(v, dict) else v) for k, v in (base or {}).items()}
    rec = recording if recording is not None else getattr(args, "recording", None)
    if rec is not None:
        doc["recording"] = str(Path(rec).absolute())
        doc.pop("calibration", None)
        src = dict(doc.get("sources") or {})
        src.pop("cameras", None)
        doc["sources"] = src
    src = dict(doc.get("sources") or {})
    if args.speed == "max":
        src["pacing"] = "max"
    elif args.speed is not None:
        src["pacing"] = "realtime"
        src["speed"] = args.speed
    if args.loop:
        src["loop"] = True
    if args.frames is not None:
        src["max_frames"] = args.frames
    doc["sources"] = src
    if args.lossless and getattr(args, "live", None):
        from trackerd.errors import ConfigError
        raise ConfigError(None, "--lossless/--live", "at most one of the two", "both")
    lossless = args.lossless or (args.speed == "max" and not getattr(args, "live", None))
    if lossless:
        doc["ring_buffer"] = {**(doc.get("ring_buffer") or {}), "policy": "lossless"}
    elif getattr(args, "live", None):
        doc["ring_buffer"] = {**(doc.get("ring_buffer") or {}), "policy": "live"}
    trk = dict(doc.get("tracker") or {})
    if getattr(args, "tracker", None):
        trk = schema.merge(trk, json_option(args.tracker, "--tracker", "tracker settings"))
    for k in ("particles", "iterations", "seed"):
        if getattr(args, k) is not None:
            trk[k] = getattr(args, k)
    if trk:
        doc["tracker"] = trk
    dev = doc.get("devices")
    dev = {"use": dev} if isinstance(dev, (list, str)) else dict(dev or {})
    if args.device:
        dev["use"] = list(args.device)
    if args.fallback_to_cpu:
        dev["fallback_to_cpu"] = True
    if dev:
        doc["devices"] = dev
    if args.tracking_size is not None:
        doc["processing"] = {**(doc.get("processing") or {}), "tracking_size": args.tracking_size}
    if getattr(args, "processing_device", None) is not None:
        doc["processing"] = {**(doc.get("processing") or {}), "device": args.processing_device}
    body = doc.get("body")
    body = {"preset": body} if isinstance(body, str) else dict(body or {})
    if args.body is not None:
        body["preset"] = args.body
    if args.height is not None:
        body["height"] = args.height if args.height == "auto" else float(args.height)
    if body:
        doc["body"] = body
    pub = dict(doc.get("publisher") or {})
    if args.endpoint is not None:
        pub["endpoint"] = args.endpoint
    if args.poses is not None:
        pub["poses_jsonl"] = str(Path(args.poses).absolute())
    if pub:
        doc["publisher"] = pub
    tim = doc.get("timing")
    tim = {"log": tim} if isinstance(tim, str) else dict(tim or {})
    if args.timing is not None:
        tim["log"] = str(Path(args.timing).absolute())
    if args.deadline_ms is not None:
        tim["deadline_ms"] = args.deadline_ms
    if tim:
        doc["timing"] = tim
    if args.record_input is not None:
        doc["record_input"] = {"path": str(Path(args.record_input).absolute())}
    rr = rerun_doc(getattr(args, "rerun", None), args)
    if rr is not None:
        doc["rerun"] = rr
    return doc


class PaceCheck:
    """``on_estimate`` of a live replay: says once, early, when the tracker cannot keep the pace at
    which the frame sets arrive (``arrival_fps``), with the measured rates and what to change.
    Called in the evaluation thread.

    Two causes, one warning each: the automatic start (from ``t_ready``, when the sources started,
    to the first estimate) taking longer than ``start_sets`` frame periods, and, once ``window``
    estimates after the start are measured, a tracking rate below ``margin`` times the arrival rate.
    """

    def __init__(self, arrival_fps: float, what: str, *, window: int = 5, margin: float = 0.9,
                 start_sets: int = 10):
        self.arrival_fps = float(arrival_fps)
        self.what = what
        self.window = max(2, int(window))
        self.margin = margin
        self.start_sets = start_sets
        self.t_ready: float | None = None    # time.monotonic() when the sources started
        self.start_s: float | None = None    # the first estimate's delay after t_ready, once seen
        self.start_warned = False
        self.timer: threading.Timer | None = None
        self.times: list[float] = []
        self.rate: float | None = None       # estimates per second after the start, once measured
        self._lock = threading.Lock()

    def _warn_start(self, seconds: float, running: bool, progress=None) -> None:
        """The start's warning (with the lock held), once."""
        if self.start_warned:
            return
        self.start_warned = True
        done = f" (search {progress[0]} of {progress[1]})" if progress else ""
        log.warning("the automatic start %s %.1f s%s, %d frame periods of this recording (%.1f frame sets/s): "
                    "a live replay drops the frame sets that arrive meanwhile. To track every frame set: "
                    "--lossless; to spread the start over frames: --tracker '{\"advanced\": {\"init_slice\": 2}}' (%s)",
                    "has been running for" if running else "took", seconds, done,
                    int(seconds * self.arrival_fps), self.arrival_fps, self.what)

    def arm(self, progress=None) -> None:
        """Start the clock (the sources have started) and a timer that warns while the start is
        still running after ``start_sets`` frame periods; ``progress()`` gives (done, planned)."""
        self.t_ready = time.monotonic()
        if self.arrival_fps <= 0:
            return

        def fire() -> None:
            with self._lock:
                if self.start_s is None:
                    self._warn_start(time.monotonic() - self.t_ready, True, progress() if progress else None)

        self.timer = threading.Timer(max(1.0, self.start_sets / self.arrival_fps), fire)
        self.timer.daemon = True
        self.timer.start()

    def cancel(self) -> None:
        if self.timer is not None:
            self.timer.cancel()

    def __call__(self, est, fs=None) -> None:
        now = time.monotonic()
        with self._lock:
            if self.start_s is None and self.t_ready is not None:
                self.start_s = now - self.t_ready
                if self.arrival_fps > 0 and self.start_s * self.arrival_fps > self.start_sets:
                    self._warn_start(self.start_s, False)
            if self.rate is not None or est.tracking_state == "initializing":
                return
            self.times.append(now)
            if len(self.times) < self.window:
                return
            span = self.times[-1] - self.times[0]
            self.rate = (len(self.times) - 1) / span if span > 0 else float("inf")
        if self.rate < self.margin * self.arrival_fps:
            drop = 100.0 * (1.0 - self.rate / self.arrival_fps)
            log.warning("the tracker keeps up with %.1f frame sets/s (%s); the recording delivers %.1f/s, so this "
                        "live replay tracks the newest frame set and drops the others (about %.0f %%). To track "
                        "every frame set: --lossless (slower than real time); to keep the pace: fewer particles or "
                        "iterations (e.g. --particles 100 --iterations 5), a smaller --tracking-size, or a GPU "
                        "(--device cuda)", self.rate, self.what, self.arrival_fps, drop)


def pace_check_for(cfg):
    """The ``on_ready`` hook that arms a :class:`PaceCheck` for a live, real-time replay, and the
    check itself (None, None when the replay is lossless or as fast as possible)."""
    if cfg.lossless or cfg.sources.pacing != "realtime":
        return None, None
    check = PaceCheck(0.0, "")

    def on_ready(pipe) -> None:
        trk = pipe.trackers[0].config
        check.arrival_fps = 1000.0 / pipe.frame_period_ms * cfg.sources.speed
        check.what = f"{trk.particles} particles x {trk.iterations} iterations on {'+'.join(pipe.devices)}"
        check.arm(lambda: getattr(pipe.trackers[0], "start_progress", None))

    return check, on_ready


def poses_target(args) -> PoseTarget | None:
    """The ``--poses`` file by the poses-file rule, checked before anything starts; ``args.poses`` is
    pointed at the file the pipeline writes (``OUT.partial`` with ``--overwrite``)."""
    if args.poses is None:
        return None
    target = PoseTarget(args.poses, mode_from_args(args), "--poses")
    args.poses = str(target.write_path)
    return target


def config_poses_target(args, doc: dict, base_dir: Path) -> PoseTarget | None:
    """The same rule for a poses file that the ``-c`` configuration names (``publisher.poses_jsonl``,
    relative to the configuration's folder); ``doc`` is pointed at the file the pipeline writes."""
    pub = doc.get("publisher")
    name = pub.get("poses_jsonl") if isinstance(pub, dict) else None
    if not isinstance(name, (str, Path)) or not str(name):
        return None             # absent, or a wrong type that the configuration check reports
    target = PoseTarget(Path(base_dir) / name, mode_from_args(args), "publisher.poses_jsonl")
    doc["publisher"] = {**pub, "poses_jsonl": str(target.write_path)}
    return target


def finish_poses(target: PoseTarget | None, res) -> Path | None:
    """Put the poses in place after a replay that ended (end of stream, --frames, a stop signal);
    after a failure leave an earlier file as it was. Returns the poses file to report."""
    if target is None:
        return None
    if res is not None and res.reason != "failed":
        return target.commit()
    kept = target.abandon()
    if kept is not None:
        log.error("the replay failed: %s is as it was; this run's poses are in %s", target.path, kept)
    return kept


def run_replay(cfg, target: PoseTarget | None, viewer_options=None):
    """run_pipeline with the pace check and the poses-file rule; returns (RunResult, poses file)."""
    from trackerd.daemon.runner import run_pipeline

    check, on_ready = pace_check_for(cfg)
    res = None
    try:
        res = run_pipeline(cfg, viewer_options=viewer_options, on_estimate=check, on_ready=on_ready)
    finally:
        if check is not None:
            check.cancel()
        poses = finish_poses(target, res)
    return res, poses


def print_summary(res, cfg, out=sys.stdout, poses: Path | None = None) -> None:
    """The end-of-run report: counts, drops (and where), the timing summary, where the files are."""
    st = res.stats
    print(f"\nreplay finished ({res.reason}): {st.produced} frame sets produced, {st.tracked} tracked, "
          f"{st.published} poses published in {st.elapsed_s:.1f} s", file=out)
    d = {k: v for k, v in st.drops.items() if v}
    print(f"drops (produced - tracked): {st.drops_total}" + (f" {d}" if d else "")
          + (f"; {st.unfinished} in flight at stop" if st.unfinished else ""), file=out)
    if st.incomplete_sets:
        print(f"frame sets with a camera missing: {st.incomplete_sets}", file=out)
    if cfg.timing.log is not None and Path(cfg.timing.log).exists():
        from trackerd.outputs.timing import format_summary, summarize
        try:
            print("\n" + format_summary(summarize(cfg.timing.log)), file=out)
        except Exception as e:  # noqa: BLE001 - the summary is a report, never a failure
            print(f"(timing summary unavailable: {e})", file=out)
        print(f"timing log: {cfg.timing.log}", file=out)
    poses = poses if poses is not None else cfg.publisher.poses_jsonl
    if poses is not None:
        print(f"poses: {poses}", file=out)
    if res.endpoint:
        print(f"published on: {res.endpoint}", file=out)


def add_arguments(parser) -> None:
    add_replay_arguments(parser)


def run(args) -> int:
    from trackerd.config import config_from_dict, read_config_doc

    base, base_dir, source = {}, Path.cwd(), "<trackerd replay arguments>"
    if args.config:
        base = read_config_doc(args.config)
        base_dir = Path(args.config).resolve().parent
        source = args.config
    target = poses_target(args)
    doc = replay_doc(args, base)
    if target is None:
        target = config_poses_target(args, doc, base_dir)
    cfg = config_from_dict(doc, source=source, base_dir=base_dir)
    res, poses = run_replay(cfg, target, {"show_swarm": True} if getattr(args, "rerun_swarm", False) else None)
    print_summary(res, cfg, poses=poses)
    return res.exit_code
