"""``trackerd view [ENDPOINT]``: subscribe to a running daemon's pose stream and show it in rerun.

Each ``pose`` message (:func:`trackerd.outputs.protocol.decode`) becomes a :class:`~trackerd.records.PoseEstimate`
that a :class:`~trackerd.outputs.viewer.RerunViewer` logs: skeleton, body cones (FK of the state with the body
the stream names, or ``--body``), quality and timing series, tracking-state log. With
``--calibration`` the cameras appear as frusta with the projected model in each camera view. The
``meta`` message supplies the camera names (series labels) and the body. Malformed messages are
counted and skipped. See docs/viewer.md.
"""
from __future__ import annotations

import argparse
import logging
import math
import os
import signal
import sys
import threading
import time

import numpy as np

from trackerd.errors import DecodeError, InputError
from trackerd.records import PoseEstimate
from trackerd.outputs.viewer import (DEFAULT_CONNECT_URL, DEFAULT_SERVE_PORT, DEFAULT_WEB_PORT, RerunViewer,
                                     announce)

log = logging.getLogger(__name__)

DEFAULT_ENDPOINT = "tcp://127.0.0.1:5555"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("endpoint", nargs="?", default=DEFAULT_ENDPOINT,
                   help=f"the daemon's ZeroMQ PUB endpoint (default {DEFAULT_ENDPOINT})")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--spawn", action="store_true", help="start a local rerun viewer (the default)")
    g.add_argument("--save", metavar="FILE.rrd", help="write the stream to an .rrd file instead")
    g.add_argument("--serve", nargs="?", const="127.0.0.1:9876", metavar="[HOST:]PORT",
                   help="host a rerun gRPC server (default 127.0.0.1:9876); viewers run "
                        "'rerun rerun+http://HOST:PORT/relay'")
    g.add_argument("--connect", nargs="?", const=DEFAULT_CONNECT_URL, metavar="URL",
                   help=f"push to a running viewer (default {DEFAULT_CONNECT_URL})")
    g.add_argument("--web", nargs="?", const=f"127.0.0.1:{DEFAULT_WEB_PORT}", metavar="[HOST:]PORT",
                   help=f"serve rerun's web viewer (default 127.0.0.1:{DEFAULT_WEB_PORT}) and its relay "
                        "(--relay-port); open the printed URL in a browser")
    p.add_argument("--relay-port", type=int, default=DEFAULT_SERVE_PORT, metavar="PORT",
                   help=f"--web: the gRPC port the browser streams from (default {DEFAULT_SERVE_PORT}; 0: any free)")
    p.add_argument("--allow-remote", action="store_true",
                   help="--serve, --web: allow binding a non-loopback address")
    p.add_argument("--calibration", metavar="FILE", help="calibration file: cameras as frusta and camera views")
    p.add_argument("--body", default=None,
                   help="body preset for the cones (default: the one the stream names, else medium)")
    p.add_argument("--count", type=int, default=None, metavar="N", help="exit after N poses")
    p.add_argument("--idle-timeout", type=float, default=None, metavar="S",
                   help="exit when no message arrived for S seconds")
    p.add_argument("--image-every", type=int, default=1, metavar="N",
                   help="update the camera views (projected model) every N-th pose (default 1)")


def _sink(args) -> tuple[str, str | None]:
    if args.save:
        return "save", args.save
    if args.serve:
        if args.serve.startswith(("tcp://", "ipc://", "inproc://")):
            raise InputError(None, "--serve", "[HOST:]PORT (put --serve after the ZeroMQ endpoint)", args.serve)
        from trackerd.outputs.viewer import _check_port_free, _is_loopback, parse_serve_address

        # checked here, before anything is started: the viewer itself is only made with the first pose
        host, port = parse_serve_address(args.serve)
        if not _is_loopback(host) and not args.allow_remote:
            raise InputError(None, "--serve", "a loopback address (127.0.0.1, ::1), or --allow-remote to let "
                                              "other hosts connect (unencrypted, unauthenticated)", host)
        _check_port_free(host, port)
        return "serve", args.serve
    if args.web:
        if args.web.startswith(("tcp://", "ipc://", "inproc://")):
            raise InputError(None, "--web", "[HOST:]PORT (put --web after the ZeroMQ endpoint)", args.web)
        return "web", args.web
    if args.connect:
        if args.connect.startswith(("tcp://", "ipc://", "inproc://")):
            raise InputError(None, "--connect", "a rerun URL (put --connect after the ZeroMQ endpoint)",
                             args.connect)
        return "connect", args.connect
    if sys.platform.startswith("linux") and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        # rerun's spawned viewer would fail to open a window, and the stream would go nowhere.
        raise InputError(None, "--spawn", "a desktop session (DISPLAY or WAYLAND_DISPLAY set); on a headless "
                                          "host use --serve (then: rerun rerun+http://HOST:9876/relay) or --save FILE.rrd")
    return "spawn", None


def estimate_from_message(msg: dict) -> PoseEstimate:
    """A decoded ``pose`` message as a PoseEstimate (None values -> NaN)."""
    def f(v):
        return math.nan if v is None else float(v)

    return PoseEstimate(frame=int(msg["frame"]), state=np.asarray(msg["state"], dtype=np.float64),
                        joints=np.asarray(msg["joints"], dtype=np.float64), fitness=f(msg.get("fitness")),
                        camera_fitness=[f(v) for v in msg.get("camera_fitness", [])],
                        camera_overlap=[f(v) for v in msg.get("camera_overlap", [])],
                        tracking_state=str(msg.get("tracking_state", "")), body=str(msg.get("body", "")),
                        iterations=int(msg.get("iterations", 0)), particles=int(msg.get("particles", 0)),
                        timings=dict(msg.get("timings", {})))


def _capture_time(msg: dict) -> float | None:
    ts = [t for t, v in zip(msg.get("t_capture_ns", []), msg.get("valid", [])) if v and t is not None]
    return min(ts) / 1e9 if ts else None


def run(args: argparse.Namespace) -> int:
    import zmq

    from trackerd.model.body import get_body
    from trackerd.outputs.protocol import MAX_PAYLOAD, TOPIC_META, TOPIC_POSE, decode

    sink, target = _sink(args)
    if args.count is not None and args.count < 1:
        raise InputError(None, "--count", "a positive number of poses", args.count)
    if args.image_every < 1:
        raise InputError(None, "--image-every", "an integer >= 1", args.image_every)
    cameras = None
    if args.calibration:
        from trackerd.formats.calibration import load_calibration
        cameras = load_calibration(args.calibration)
    fixed_body = get_body(args.body) if args.body else None

    stop = threading.Event()
    old_term = None
    if threading.current_thread() is threading.main_thread():
        old_term = signal.signal(signal.SIGTERM, lambda *_: stop.set())

    ctx = zmq.Context()
    sock = ctx.socket(zmq.SUB)
    sock.setsockopt(zmq.LINGER, 0)
    sock.setsockopt(zmq.RCVHWM, 100)
    sock.setsockopt(zmq.MAXMSGSIZE, MAX_PAYLOAD + 1024)
    sock.setsockopt(zmq.SUBSCRIBE, TOPIC_POSE)
    sock.setsockopt(zmq.SUBSCRIBE, TOPIC_META)
    viewer: RerunViewer | None = None
    meta_cameras: list[str] | None = None
    stream_body = ""
    poses = bad = 0
    last_msg = time.monotonic()
    try:
        sock.connect(args.endpoint)
    except zmq.ZMQError as e:
        sock.close()
        ctx.term()
        raise InputError(None, "ENDPOINT", "a ZeroMQ endpoint such as tcp://127.0.0.1:5555", f"{args.endpoint}: {e}") \
            from None
    log.info("subscribed to %s", args.endpoint)

    def make_viewer(body_name: str) -> RerunViewer:
        body = fixed_body or get_body(body_name or "medium")
        if cameras is not None and meta_cameras is not None and [c.name for c in cameras] != meta_cameras:
            log.warning("calibration cameras %s differ from the stream's %s", [c.name for c in cameras],
                        meta_cameras)
        extra = {"relay_port": args.relay_port} if sink == "web" else {}
        v = RerunViewer(cameras, body, sink=sink, target=target, allow_remote=args.allow_remote,
                        image_every=args.image_every, camera_labels=meta_cameras, queue_size=32, **extra)
        if v.web_url:
            announce(v)
        elif v.uri:
            print(f"rerun: {sink} {v.uri}", flush=True)
        return v

    try:
        while not stop.is_set():
            if not sock.poll(200):
                if args.idle_timeout is not None and time.monotonic() - last_msg > args.idle_timeout:
                    log.info("no message for %.1f s; exiting", args.idle_timeout)
                    break
                continue
            frames = sock.recv_multipart()
            last_msg = time.monotonic()
            try:
                msg = decode(frames)
            except DecodeError as e:
                bad += 1
                if bad == 1 or bad % 100 == 0:
                    log.warning("skipped %d malformed message(s); latest: %s", bad, e)
                continue
            if msg["topic"] == "meta":
                if meta_cameras is None:
                    meta_cameras = list(msg["cameras"])
                    stream_body = msg.get("body", "") or stream_body
                continue
            est = estimate_from_message(msg)
            if viewer is None:
                viewer = make_viewer(est.body or stream_body)
            now_ns = time.time_ns()
            est.timings.setdefault("publish_to_view", (now_ns - int(msg["t_publish_ns"])) / 1e6)
            viewer.submit(est, latency_ms=msg.get("latency_ms"), t_capture=_capture_time(msg))
            poses += 1
            if args.count is not None and poses >= args.count:
                break
    except KeyboardInterrupt:
        pass
    finally:
        sock.close()
        ctx.term()
        if viewer is not None:
            viewer.close()
        if old_term is not None:
            signal.signal(signal.SIGTERM, old_term)
    st = viewer.stats() if viewer is not None else {"dropped": 0, "logged": 0}
    print(f"received {poses} poses ({bad} malformed messages skipped); logged {st['logged']}, "
          f"dropped {st['dropped']} in the viewer", flush=True)
    return 0
