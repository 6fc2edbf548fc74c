"""``trackerd listen``: subscribe to a running daemon and print (and optionally save) its poses.

Every message is validated with :func:`trackerd.outputs.protocol.decode`: a malformed one is logged with the
decoder's error text, counted, and skipped. Gaps in the publisher's ``seq`` are printed as dropped
messages (a fresh subscriber misses what was sent before it joined; that is not counted). With
``--jsonl`` each pose is written as the same record ``trackerd track`` writes to poses.jsonl, by the
rule of every poses file (an existing file needs ``--overwrite`` or ``--append``;
trackerd.outputs.posefile). Ctrl-C and SIGTERM end it the same way: the summary, exit status 0.
"""
from __future__ import annotations

import argparse
import logging
import signal
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import zmq

from trackerd.errors import InputError
from trackerd.outputs.protocol import MAX_PAYLOAD, TOPICS, decode, pose_record
from trackerd.outputs.posefile import PoseTarget, add_mode_arguments, mode_from_args
from trackerd.outputs.publisher import DEFAULT_ENDPOINT, JsonlWriter

log = logging.getLogger("trackerd.listen")

_SHOW_JOINTS = ("pelvis", "head_top", "l_wrist", "r_wrist")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("endpoint", nargs="?", default=DEFAULT_ENDPOINT,
                   help=f"the daemon's publish endpoint (default {DEFAULT_ENDPOINT})")
    p.add_argument("--jsonl", type=Path, metavar="FILE",
                   help="write each pose to FILE as a poses.jsonl record (same shape as `trackerd track`); "
                        "an existing FILE needs --overwrite or --append")
    add_mode_arguments(p, "--jsonl")
    p.add_argument("--count", type=int, default=0, metavar="N", help="exit after N poses (default: run until Ctrl-C)")
    p.add_argument("--topic", action="append", choices=sorted(TOPICS.values()),
                   help="topic to print (repeatable; default: pose)")
    p.add_argument("--timeout", type=float, default=None, metavar="S",
                   help="exit with status 1 when no message arrives for S seconds")
    p.add_argument("--curve-server-key", type=Path, metavar="PUB",
                   help="the daemon's CURVE public key file (NAME.key from `trackerd keygen`)")
    p.add_argument("--curve-client-key", type=Path, metavar="SECRET",
                   help="this client's CURVE secret key file (NAME.key_secret); its public key must be "
                        "in the daemon's authorized_keys directory")
    p.add_argument("--quiet", action="store_true", help="print only drops, errors and the final summary")


@dataclass
class ListenStats:
    poses: int = 0
    meta: int = 0
    stats: int = 0
    bad: int = 0
    dropped: int = 0
    restarts: int = 0


def _curve_keys(server_pub: Path | None, client_secret: Path | None):
    if server_pub is None and client_secret is None:
        return None
    if server_pub is None or client_secret is None:
        raise InputError(None, "--curve-server-key/--curve-client-key", "both key files, or neither",
                         "only one")
    import zmq.auth
    for f, what in ((server_pub, "the server's public key file"), (client_secret, "a client secret key file")):
        if not f.is_file():
            raise InputError(f, "file", what, "not found")
    try:
        spub, _ = zmq.auth.load_certificate(server_pub)
        cpub, csec = zmq.auth.load_certificate(client_secret)
    except (ValueError, OSError) as e:
        raise InputError(server_pub, "certificate", "ZeroMQ certificate files (trackerd keygen)", str(e)) from None
    if not spub:
        raise InputError(server_pub, "public-key", "a public key", "none")
    if not csec:
        raise InputError(client_secret, "secret-key", "a secret key file (NAME.key_secret)", "no secret-key")
    return spub, cpub, csec


def _fmt_pose(m: dict) -> str:
    from trackerd.model.body import JOINT_INDEX
    lat = "-" if m["latency_ms"] is None else f"{m['latency_ms']:.1f}"
    fit = "-" if m["fitness"] is None else f"{m['fitness']:.3f}"
    cams = "".join("1" if v else "0" for v in m["valid"])
    js = " ".join(f"{n}=({m['joints'][JOINT_INDEX[n]][0]:+.3f},{m['joints'][JOINT_INDEX[n]][1]:+.3f},"
                  f"{m['joints'][JOINT_INDEX[n]][2]:+.3f})" for n in _SHOW_JOINTS[:2])
    return (f"frame {m['frame']:6d} seq {m['seq']:6d} {m['source']:6s} {m['tracking_state']:12s} "
            f"fit {fit} lat {lat} ms cams {cams} {js}")


def listen(endpoint: str, *, topics=("pose",), count: int = 0, timeout: float | None = None,
           jsonl: Path | PoseTarget | None = None, curve=None, quiet: bool = False, out=None,
           context: zmq.Context | None = None) -> tuple[int, ListenStats]:
    """The body of the command; returns (exit status, counters). ``jsonl``: the poses file (a path is
    appended to). In the main thread SIGTERM ends it like Ctrl-C: the summary, status 0."""
    out = out or sys.stdout
    target = jsonl if isinstance(jsonl, PoseTarget) or jsonl is None else PoseTarget(jsonl, "append", "--jsonl")
    stop = threading.Event()
    previous = None
    if threading.current_thread() is threading.main_thread():
        previous = signal.signal(signal.SIGTERM, lambda signum, frame: stop.set())
    ctx = context or zmq.Context()
    sock = ctx.socket(zmq.SUB)
    sock.setsockopt(zmq.LINGER, 0)
    sock.setsockopt(zmq.MAXMSGSIZE, 4 * MAX_PAYLOAD)    # a peer sending huge messages is cut off
    sock.setsockopt(zmq.RCVHWM, 1000)
    if curve is not None:
        spub, cpub, csec = curve
        sock.curve_serverkey = spub
        sock.curve_publickey = cpub
        sock.curve_secretkey = csec
    for t in topics:
        sock.setsockopt(zmq.SUBSCRIBE, t.encode())
    st = ListenStats()
    last_seq: int | None = None
    status = 0
    try:
        sock.connect(endpoint)
    except zmq.ZMQError as e:
        sock.close(linger=0)
        if context is None:
            ctx.term()
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)
        raise InputError(None, "endpoint", "a ZeroMQ endpoint such as tcp://127.0.0.1:5555", f"{endpoint} ({e})") from None
    writer = JsonlWriter(target.write_path) if target is not None else None
    last_msg = time.monotonic()
    ended = False
    try:
        if not quiet:
            print(f"listening on {endpoint} (topics: {', '.join(topics)}{', CURVE' if curve else ''}); "
                  "Ctrl-C to stop", file=out, flush=True)
        while (count <= 0 or st.poses < count) and not stop.is_set():
            if not sock.poll(200):
                if timeout is not None and time.monotonic() - last_msg > timeout:
                    print(f"no message from {endpoint} for {timeout:g} s", file=out)
                    status = 1
                    break
                continue
            frames = sock.recv_multipart()
            last_msg = time.monotonic()
            try:
                m = decode(frames)
            except InputError as e:
                st.bad += 1
                log.warning("bad message #%d: %s", st.bad, e)
                continue
            if m["topic"] == "meta":
                st.meta += 1
                if not quiet and "meta" in topics:
                    print(f"meta: schema v{m['v']} {len(m['joint_names'])} joints, {len(m['dof_names'])} dof, "
                          f"cameras {m['cameras']}, body {m['body']!r}, source {m['source']}", file=out)
                continue
            if m["topic"] == "stats":
                st.stats += 1
                if not quiet and "stats" in topics:
                    drops = ", ".join(f"{k} {v}" for k, v in sorted(m["drops"].items())) or "none"
                    print(f"stats: {m['fps']:.1f} fps, drops: {drops}, connections {m['connections']}", file=out)
                continue
            st.poses += 1
            seq = m["seq"]
            if last_seq is not None:
                if seq > last_seq + 1:
                    n = seq - last_seq - 1
                    st.dropped += n
                    print(f"dropped seq {last_seq + 1}" + (f"..{seq - 1}" if n > 1 else "") + f" ({n})", file=out)
                elif seq <= last_seq:
                    st.restarts += 1
                    print(f"seq went back from {last_seq} to {seq}: publisher restarted", file=out)
            last_seq = seq
            if not quiet:
                print(_fmt_pose(m), file=out)
            if writer is not None:
                writer.write(pose_record(m))
        ended = True
    except KeyboardInterrupt:
        status, ended = 0, True
    finally:
        sock.close(linger=0)
        if context is None:
            ctx.term()
        if writer is not None:
            writer.close()
            if ended:                 # Ctrl-C, SIGTERM, --count, --timeout: each is an end of the stream
                target.commit()
            else:
                target.abandon()
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)
    print(f"received {st.poses} poses, {st.dropped} dropped (seq gaps), {st.bad} bad messages"
          + (f", {st.restarts} publisher restarts" if st.restarts else ""), file=out)
    out.flush()
    return status, st


def run(args) -> int:
    curve = _curve_keys(args.curve_server_key, args.curve_client_key)
    topics = tuple(dict.fromkeys(args.topic or ["pose"]))
    target = PoseTarget(args.jsonl, mode_from_args(args), "--jsonl") if args.jsonl else None
    status, _ = listen(args.endpoint, topics=topics, count=args.count, timeout=args.timeout, jsonl=target,
                       curve=curve, quiet=args.quiet)
    return status
