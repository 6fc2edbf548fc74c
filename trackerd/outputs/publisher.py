"""ZeroMQ pose publisher: one thread owns the socket, the tracker hands estimates over a bounded queue.

Design (docs/protocol.md):

* The tracker thread calls :meth:`Publisher.publish`, which only does ``put_nowait`` on a bounded
  ``queue.Queue``: it never blocks. When the queue is full (the publisher thread is stalled, e.g. by
  a slow disk under the JSONL writer) the *oldest* queued pose is dropped and counted, so what goes
  out is always the freshest pose.
* The publisher thread owns an XPUB socket (a PUB that also sees subscriptions): it encodes
  (:mod:`trackerd.outputs.protocol`) and sends, with ``LINGER=0`` and ``SNDHWM=hwm``. Per subscriber, libzmq
  drops messages once that subscriber's queue holds ``hwm`` messages, so a stalled subscriber never
  blocks the daemon; clients see the loss as gaps in ``seq``.
* ``meta`` (the schema) goes out at start, every ``meta_interval`` seconds and whenever a
  subscription that matches ``b"meta"`` arrives, so late joiners learn the schema at once; ``stats``
  (fps, drops, connections, publish time) every ``stats_interval`` seconds.
* Optional: a poses.jsonl writer (one ``write(2)`` per whole line, so after SIGKILL every written line
  is valid JSON), a :class:`~trackerd.outputs.timing.TimingLog` record per published frame, and CURVE
  encryption with an allow-list of client public keys (``trackerd keygen``).
* Binding anything but loopback / ipc / inproc requires ``allow_remote=True`` and is logged as a
  warning (no wildcard listener by default).
"""
from __future__ import annotations

import collections
import errno
import ipaddress
import itertools
import json
import logging
import math
import os
import queue
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import zmq

from trackerd.outputs import protocol
from trackerd.errors import ConfigError, TrackerdError
from trackerd.outputs.protocol import FrameInfo
from trackerd.records import FrameSet, PoseEstimate

__all__ = ["Publisher", "CurveConfig", "JsonlWriter", "PublisherStats", "BindError", "check_endpoint",
           "endpoint_is_local", "DEFAULT_ENDPOINT"]

log = logging.getLogger(__name__)

DEFAULT_ENDPOINT = "tcp://127.0.0.1:5555"
_LOCAL_HOSTS = {"localhost", "127.0.0.1", "::1"}
_FIELD = "publisher.endpoint"


class BindError(TrackerdError, OSError):
    """The endpoint could not be bound (address in use, no such interface...). Not a config error:
    systemd may restart us and the port may be free by then."""


# --------------------------------------------------------------------------------------------------
# endpoints
# --------------------------------------------------------------------------------------------------

def _split_tcp(endpoint: str) -> tuple[str, str]:
    rest = endpoint[len("tcp://"):]
    host, sep, port = rest.rpartition(":")
    if not sep or not host:
        raise ConfigError(None, _FIELD, "tcp://HOST:PORT (PORT a number or *)", endpoint)
    if not (port.isdigit() and int(port) < 65536) and port not in ("*", "!"):
        raise ConfigError(None, _FIELD, "a port number (0-65535) or * after the host", endpoint)
    if host.startswith("[") and host.endswith("]"):
        host = host[1:-1]
    return host, port


def endpoint_is_local(endpoint: str) -> bool:
    """True for loopback TCP (127.0.0.0/8, ::1, localhost), ``ipc://`` and ``inproc://`` endpoints."""
    if not isinstance(endpoint, str) or "://" not in endpoint:
        raise ConfigError(None, _FIELD, "tcp://HOST:PORT, ipc://PATH or inproc://NAME", endpoint)
    scheme = endpoint.split("://", 1)[0]
    if scheme in ("ipc", "inproc"):
        return True
    if scheme != "tcp":
        raise ConfigError(None, _FIELD, "a tcp://, ipc:// or inproc:// endpoint", endpoint)
    host, _ = _split_tcp(endpoint)
    if host in _LOCAL_HOSTS:
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False            # "*", an interface name or a host name: reachable from outside


def check_endpoint(endpoint: str, allow_remote: bool = False) -> bool:
    """Validate ``endpoint``; a non-local one without ``allow_remote`` raises ConfigError.
    Returns whether it is local."""
    local = endpoint_is_local(endpoint)
    if not local and not allow_remote:
        raise ConfigError(None, _FIELD, "a loopback (127.0.0.1, ::1, localhost), ipc:// or inproc:// "
                          "endpoint; binding other interfaces needs allow_remote: true (and CURVE keys "
                          "outside a trusted network)", endpoint)
    return local


# --------------------------------------------------------------------------------------------------
# CURVE
# --------------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class CurveConfig:
    """CURVE encryption + client allow-list for the publisher.

    ``server_secret_key``: the server's secret key file (``NAME.key_secret`` from ``trackerd keygen``).
    ``authorized_keys``: a directory holding the *public* key files (``*.key``) of allowed clients.
    """

    server_secret_key: Path
    authorized_keys: Path

    def load(self) -> tuple[bytes, bytes, int]:
        """Validate and return (server public key, server secret key, number of client keys)."""
        import zmq.auth

        if not zmq.has("curve") or zmq.zmq_version_info() < (4, 3, 2):
            raise ConfigError(None, "publisher.curve", "libzmq >= 4.3.2 built with CURVE (CVE-2019-13132)",
                              zmq.zmq_version())
        f = Path(self.server_secret_key)
        if not f.is_file():
            raise ConfigError(f, "publisher.curve.server_secret_key", "an existing secret key file", "not found")
        try:
            public, secret = zmq.auth.load_certificate(f)
        except (ValueError, OSError) as e:
            raise ConfigError(f, "publisher.curve.server_secret_key", "a ZeroMQ certificate file", str(e)) from None
        if not secret or not public:
            raise ConfigError(f, "publisher.curve.server_secret_key",
                              "a secret key file (NAME.key_secret), not a public one", "no secret-key")
        d = Path(self.authorized_keys)
        if not d.is_dir():
            raise ConfigError(d, "publisher.curve.authorized_keys", "a directory of client public key files", "not a directory")
        n = 0
        for kf in sorted(d.glob("*.key")):
            try:
                pk, _ = zmq.auth.load_certificate(kf)
            except (ValueError, OSError) as e:
                raise ConfigError(kf, "public-key", "a ZeroMQ public certificate", str(e)) from None
            if not pk:
                raise ConfigError(kf, "public-key", "a public key", "none")
            n += 1
        if n == 0:
            raise ConfigError(d, "publisher.curve.authorized_keys", "at least one client public key (*.key)", "none")
        return public, secret, n


# --------------------------------------------------------------------------------------------------
# JSONL
# --------------------------------------------------------------------------------------------------

def _json_safe(x):
    """Non-finite floats -> None (JSON has no NaN); recursively."""
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    if isinstance(x, dict):
        return {k: _json_safe(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_json_safe(v) for v in x]
    return x


class JsonlWriter:
    """Appends one JSON object per line. Each line goes out as one ``write(2)`` on an unbuffered file,
    so a killed process leaves only complete lines behind (plus at most one partial last line).
    ``fsync=True`` also survives power loss, at a cost per line."""

    def __init__(self, path, *, fsync: bool = False):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.fsync = fsync
        self.lines = 0
        self._f = open(self.path, "ab", buffering=0)
        if self._f.tell() > 0:      # a previous writer died mid-line: start on a fresh line
            with open(self.path, "rb") as r:
                r.seek(-1, os.SEEK_END)
                if r.read(1) != b"\n":
                    self._f.write(b"\n")

    def write(self, record: dict) -> None:
        data = memoryview((json.dumps(_json_safe(record), allow_nan=False) + "\n").encode())
        while data:
            data = data[self._f.write(data):]
        if self.fsync:
            os.fsync(self._f.fileno())
        self.lines += 1

    def close(self) -> None:
        if not self._f.closed:
            if self.fsync:
                os.fsync(self._f.fileno())
            self._f.close()


# --------------------------------------------------------------------------------------------------
# the publisher
# --------------------------------------------------------------------------------------------------

@dataclass
class PublisherStats:
    """A snapshot of the publisher's counters."""

    queued: int = 0             # publish() calls
    published: int = 0          # poses sent
    dropped_queue: int = 0      # dropped because the hand-over queue was full
    encode_errors: int = 0      # estimates that could not be encoded (shape/NaN: a bug upstream)
    send_errors: int = 0
    meta_sent: int = 0
    stats_sent: int = 0
    connections: int | None = None   # current TCP/IPC peers (from the socket monitor)
    publish_ms_last: float = 0.0     # encode + send of the last pose
    publish_ms_max: float = 0.0


class Publisher:
    """Publishes pose estimates on a ZeroMQ XPUB socket from its own thread.

    Args:
        endpoint: where to bind (``tcp://127.0.0.1:*`` picks a free port; see :attr:`endpoint`).
        hwm: SNDHWM, messages queued per subscriber before libzmq drops for that subscriber.
        queue_size: hand-over queue length between the tracker and the publisher thread.
        curve: CURVE encryption + client allow-list, or None.
        allow_remote: permit binding non-loopback interfaces (logged as a warning).
        cameras, body, source: announced in ``meta``; tracker: the tracker's budget, announced there too.
        jsonl: append each published pose's ``PoseEstimate.to_record()`` to this file.
        timing_log: a :class:`~trackerd.outputs.timing.TimingLog` to receive one record per published frame.
        stats_provider: called in the publisher thread for each stats message (and, with a timing
            log, for each frame: keep it cheap); its ``drops`` (stage -> count) are merged into the
            published and logged drops, the rest goes under ``pipeline`` in ``stats``.
        on_published: called in the publisher thread after each pose with a small dict (seq, frame,
            t_publish_ns, publish_ms, latency_ms). Must be quick.
        sndbuf: kernel send buffer per connection (bytes; default: the OS's, which autotunes up to
            megabytes). Together with ``hwm`` it bounds how much stale data a slow subscriber can have
            queued towards it.
        context: a zmq.Context to use (inproc peers need the same one); default: a private one.
    """

    def __init__(self, endpoint: str = DEFAULT_ENDPOINT, *, hwm: int = 100, queue_size: int = 32,
                 curve: CurveConfig | None = None, allow_remote: bool = False,
                 cameras: list[str] | tuple[str, ...] = (), body: str = "", source: str = "live",
                 tracker: dict | None = None,
                 jsonl=None, fsync: bool = False, timing_log=None,
                 meta_interval: float = 1.0, stats_interval: float = 1.0,
                 stats_provider: Callable[[], dict] | None = None,
                 on_published: Callable[[dict], None] | None = None,
                 sndbuf: int | None = None, context: zmq.Context | None = None):
        self.local = check_endpoint(endpoint, allow_remote)
        if not (isinstance(hwm, int) and hwm > 0):
            raise ConfigError(None, "publisher.hwm", "a positive integer", hwm)
        if not (isinstance(queue_size, int) and queue_size > 0):
            raise ConfigError(None, "publisher.queue_size", "a positive integer", queue_size)
        if source not in protocol.SOURCES:
            raise ConfigError(None, "publisher.source", f"one of {protocol.SOURCES}", source)
        self._curve_keys = curve.load() if curve is not None else None
        self.curve = curve
        self.requested_endpoint = endpoint
        self.hwm = hwm
        self.sndbuf = sndbuf
        self.cameras = [str(c) for c in cameras]
        self.body = body
        self.tracker_info = dict(tracker or {})
        self.source = source
        self.meta_interval = float(meta_interval)
        self.stats_interval = float(stats_interval)
        self._jsonl_path = jsonl
        self._fsync = fsync
        self.timing_log = timing_log
        self._stats_provider = stats_provider
        self._on_published = on_published
        self._ctx_given = context
        self._q: queue.Queue = queue.Queue(maxsize=queue_size)
        self._seq = itertools.count()
        self._lock = threading.Lock()
        self._st = PublisherStats()
        self._stop = threading.Event()
        self._started = threading.Event()
        self._start_error: BaseException | None = None
        self._thread: threading.Thread | None = None
        self._endpoint: str | None = None
        self._jsonl: JsonlWriter | None = None
        self._window: collections.deque = collections.deque()   # (t_monotonic, publish_ms) this stats window
        self._t_start = 0.0
        self._provider_t = -1e9                                  # last stats_provider call (monotonic)
        self._provider_drops: dict[str, int] = {}

    # -- public API ---------------------------------------------------------------------------------

    @property
    def endpoint(self) -> str:
        """The bound endpoint (with the real port when ``*`` was asked for)."""
        if self._endpoint is None:
            raise RuntimeError("Publisher not started")
        return self._endpoint

    def start(self, timeout: float = 5.0) -> "Publisher":
        """Bind and start the publisher thread; raises BindError / ConfigError if binding fails."""
        if self._thread is not None:
            return self
        if self._jsonl_path is not None:
            self._jsonl = JsonlWriter(self._jsonl_path, fsync=self._fsync)
        self._thread = threading.Thread(target=self._run, name="zmq-pub", daemon=True)
        self._thread.start()
        if not self._started.wait(timeout):
            raise BindError(f"publisher did not start within {timeout} s")
        if self._start_error is not None:
            self._thread.join(timeout=1.0)
            self._thread = None
            if self._jsonl:
                self._jsonl.close()
            raise self._start_error
        if not self.local:
            log.warning("publishing poses on %s: reachable from other hosts%s", self._endpoint,
                        " (CURVE-encrypted, %d authorised client keys)" % self._curve_keys[2]
                        if self._curve_keys else " UNENCRYPTED and unauthenticated")
        else:
            log.info("publishing poses on %s%s", self._endpoint, " (CURVE)" if self._curve_keys else "")
        return self

    def publish(self, est: PoseEstimate, info: FrameInfo | FrameSet | None = None,
                spans: dict[str, tuple[float, float]] | None = None) -> bool:
        """Hand an estimate to the publisher thread; never blocks.

        ``info``: the frame set it came from (capture times, validity, source). ``spans``: stage ->
        (t_start, t_end) in ``time.monotonic()`` seconds, for the timing log. Returns False when an
        older queued pose had to be dropped to make room (the new one is always queued).
        """
        if self._thread is None or self._stop.is_set():
            raise RuntimeError("Publisher is not running")
        if isinstance(info, FrameSet):      # keep only the metadata: the images are freed at once
            info = FrameInfo.from_frameset(info)
        item = (next(self._seq), est, info, spans, time.monotonic())
        dropped = False
        while True:
            try:
                self._q.put_nowait(item)
                break
            except queue.Full:
                try:
                    self._q.get_nowait()
                    dropped = True
                    with self._lock:
                        self._st.dropped_queue += 1
                except queue.Empty:
                    pass
        with self._lock:
            self._st.queued += 1
        return not dropped

    def stats(self) -> PublisherStats:
        with self._lock:
            return PublisherStats(**vars(self._st))

    def drops(self) -> dict[str, int]:
        with self._lock:
            return {"publish_queue": self._st.dropped_queue}

    def close(self, timeout: float = 1.5) -> None:
        """Send what is queued, a last ``stats`` with state "stopping", and close: at most 0.5 s for
        the queue and 0.3 s of socket linger, so this returns within about 1 s."""
        if self._thread is None:
            if self._jsonl:
                self._jsonl.close()
            return
        self._stop.set()
        self._thread.join(timeout)
        if self._thread.is_alive():
            log.warning("publisher thread did not stop within %.1f s", timeout)
        self._thread = None
        if self._jsonl:
            self._jsonl.close()

    def __enter__(self) -> "Publisher":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()

    # -- publisher thread ---------------------------------------------------------------------------

    def _setup(self):
        ctx = self._ctx_given or zmq.Context()
        auth = sock = mon = None
        try:
            sock = ctx.socket(zmq.XPUB)
            sock.setsockopt(zmq.LINGER, 0)
            sock.setsockopt(zmq.SNDHWM, self.hwm)
            if self.sndbuf:
                sock.setsockopt(zmq.SNDBUF, self.sndbuf)
            sock.setsockopt(zmq.XPUB_VERBOSE, 1)        # see every subscription: send meta to newcomers
            if self.requested_endpoint.startswith("tcp://") and ":" in _split_tcp(self.requested_endpoint)[0]:
                sock.setsockopt(zmq.IPV6, 1)
            if self._curve_keys is not None:
                from zmq.auth.thread import ThreadAuthenticator
                auth = ThreadAuthenticator(ctx, log=logging.getLogger(__name__ + ".auth"))
                auth.start()
                auth.configure_curve(domain="*", location=str(self.curve.authorized_keys))
                public, secret, _ = self._curve_keys
                sock.curve_secretkey = secret
                sock.curve_publickey = public
                sock.curve_server = True
            if not self.requested_endpoint.startswith("inproc://"):
                mon = sock.get_monitor_socket(zmq.EVENT_ACCEPTED | zmq.EVENT_DISCONNECTED)
                with self._lock:
                    self._st.connections = 0
            try:
                sock.bind(self.requested_endpoint)
            except zmq.ZMQError as e:
                hint = ""
                if e.errno == errno.EADDRINUSE:
                    hint = (" (another program, or a second trackerd, holds that port: choose another with "
                            "--endpoint on the command line or publisher.endpoint in the configuration, e.g. "
                            "tcp://127.0.0.1:5556, or tcp://127.0.0.1:* for any free port)")
                raise BindError(f"cannot bind {self.requested_endpoint}: {e}{hint}") from None
            self._endpoint = sock.getsockopt(zmq.LAST_ENDPOINT).decode()
        except BaseException:
            self._teardown(ctx, auth, sock, mon)
            raise
        return ctx, auth, sock, mon

    def _teardown(self, ctx, auth, sock, mon, linger_ms: int = 0) -> None:
        if mon is not None:
            try:
                sock.disable_monitor()
            except zmq.ZMQError:
                pass
            mon.close(linger=0)
        if sock is not None:
            # linger_ms > 0 on a normal stop: the last poses and the "stopping" stats still reach
            # subscribers that keep up; a stalled one costs at most linger_ms.
            sock.close(linger=linger_ms)
        if auth is not None:
            auth.stop()
        if self._ctx_given is None:
            ctx.term()

    def _run(self) -> None:
        try:
            ctx, auth, sock, mon = self._setup()
        except BaseException as e:
            self._start_error = e
            self._started.set()
            return
        self._started.set()
        self._t_start = time.monotonic()
        try:
            self._send(sock, protocol.encode_meta(self._meta()), "meta")
            now = time.monotonic()
            next_meta, next_stats = now + self.meta_interval, now + self.stats_interval
            while True:
                wait = max(0.0, min(next_meta, next_stats, now + 0.02) - now)
                try:
                    item = self._q.get(timeout=wait) if wait > 0 else self._q.get_nowait()
                except queue.Empty:
                    item = None
                if item is not None:
                    self._send_pose(sock, item)
                self._service(sock, mon)
                now = time.monotonic()
                if now >= next_meta:
                    self._send(sock, protocol.encode_meta(self._meta()), "meta")
                    next_meta = now + self.meta_interval
                if now >= next_stats:
                    self._send(sock, protocol.encode_stats(self._stats_msg("running")), "stats")
                    next_stats = now + self.stats_interval
                if self._stop.is_set():
                    break
            deadline = time.monotonic() + 0.5       # flush what the tracker already handed over
            while time.monotonic() < deadline:
                try:
                    self._send_pose(sock, self._q.get_nowait())
                except queue.Empty:
                    break
            self._send(sock, protocol.encode_stats(self._stats_msg("stopping")), "stats")
        except Exception:
            log.exception("publisher thread failed")
        finally:
            self._teardown(ctx, auth, sock, mon, linger_ms=300)

    def _meta(self) -> dict:
        return protocol.meta_message(self.cameras, body=self.body, source=self.source,
                                     extra={"publisher": {"hwm": self.hwm, "curve": self._curve_keys is not None},
                                            **({"tracker": self.tracker_info} if self.tracker_info else {})})

    def _send(self, sock, frames: list[bytes], kind: str) -> bool:
        try:
            sock.send_multipart(frames, flags=zmq.DONTWAIT)
        except zmq.Again:           # XPUB drops at HWM instead; only an odd state gets here
            with self._lock:
                self._st.send_errors += 1
            return False
        except zmq.ZMQError as e:
            log.warning("sending %s failed: %s", kind, e)
            with self._lock:
                self._st.send_errors += 1
            return False
        with self._lock:
            if kind == "meta":
                self._st.meta_sent += 1
            elif kind == "stats":
                self._st.stats_sent += 1
        return True

    def _send_pose(self, sock, item) -> None:
        seq, est, info, spans, t_enq = item
        t0 = time.monotonic()
        t_pub_ns = time.time_ns()
        try:
            frames = protocol.encode_pose(est, info, seq=seq, t_publish_ns=t_pub_ns,
                                          timings={"publish_queue": (t0 - t_enq) * 1e3})
        except (ValueError, TypeError, AttributeError) as e:
            log.error("cannot encode the estimate of frame %s (seq %d): %s", getattr(est, "frame", "?"), seq, e)
            with self._lock:
                self._st.encode_errors += 1
            return
        ok = self._send(sock, frames, "pose")
        t1 = time.monotonic()
        t_sent_wall = time.time()
        ms = (t1 - t0) * 1e3
        with self._lock:
            self._st.published += ok
            self._st.publish_ms_last = ms
            self._st.publish_ms_max = max(self._st.publish_ms_max, ms)
        self._window.append((t1, ms))
        cap = info.t_capture_oldest if info is not None else None
        if self._jsonl is not None:
            try:
                self._jsonl.write(est.to_record())
            except (OSError, ValueError) as e:
                log.error("cannot write %s: %s", self._jsonl.path, e)
        if self.timing_log is not None:
            allspans = dict(spans or {})
            allspans["publish_queue"] = (t_enq, t0)
            allspans["publish"] = (t0, t1)
            try:
                self.timing_log.record(frame=info.index if info is not None else est.frame, seq=seq,
                                       spans=allspans, t_capture=cap, t_publish=t_sent_wall,
                                       drops=self._all_drops())
            except (OSError, ValueError) as e:
                log.error("cannot write the timing log: %s", e)
        if self._on_published is not None:
            try:
                self._on_published({"seq": seq, "frame": est.frame, "t_publish_ns": t_pub_ns, "publish_ms": ms,
                                    "latency_ms": None if cap is None else (t_sent_wall - cap) * 1e3})
            except Exception:
                log.exception("on_published callback failed")

    def _all_drops(self, fresh: bool = False) -> dict[str, int]:
        """Our queue drops plus the daemon's (from ``stats_provider``). The provider is asked at most
        every 0.1 s for per-frame timing records (``fresh=False``), so a costly provider cannot slow
        the publisher thread down at high frame rates."""
        drops = self.drops()
        if self._stats_provider is not None:
            now = time.monotonic()
            if fresh or now - self._provider_t >= 0.1:
                try:
                    extra = self._stats_provider() or {}
                except Exception:
                    log.exception("stats_provider failed")
                    extra = {}
                self._provider_drops = {str(k): int(v) for k, v in (extra.get("drops") or {}).items()}
                self._provider_t = now
            drops.update(self._provider_drops)
        return drops

    def _service(self, sock, mon) -> None:
        """Handle subscription messages (meta on subscribe) and monitor events; never blocks."""
        send_meta = False
        while True:
            try:
                msg = sock.recv(zmq.DONTWAIT)
            except zmq.Again:
                break
            if msg[:1] == b"\x01" and protocol.TOPIC_META.startswith(msg[1:]):
                send_meta = True
        if send_meta:
            self._send(sock, protocol.encode_meta(self._meta()), "meta")
        if mon is not None:
            from zmq.utils.monitor import recv_monitor_message
            while True:
                try:
                    ev = recv_monitor_message(mon, zmq.DONTWAIT)
                except zmq.Again:
                    break
                with self._lock:
                    c = self._st.connections or 0
                    if ev["event"] == zmq.EVENT_ACCEPTED:
                        c += 1
                    elif ev["event"] == zmq.EVENT_DISCONNECTED:
                        c = max(0, c - 1)
                    self._st.connections = c

    def _stats_msg(self, state: str) -> dict:
        now = time.monotonic()
        while self._window and self._window[0][0] < now - self.stats_interval:
            self._window.popleft()
        span = min(self.stats_interval, max(now - self._t_start, 1e-3))
        pms = [m for _, m in self._window]
        st = self.stats()
        msg = {
            "fps": len(pms) / span,
            "drops": self._all_drops(fresh=True),
            "connections": st.connections,
            "published": st.published,
            "encode_errors": st.encode_errors,
            "send_errors": st.send_errors,
            "queue_depth": self._q.qsize(),
            "publish_ms": {"mean": sum(pms) / len(pms) if pms else 0.0, "max": max(pms) if pms else 0.0},
            "state": state,
            "uptime_s": now - self._t_start,
        }
        if self._stats_provider is not None:
            try:
                extra = dict(self._stats_provider() or {})
            except Exception:
                log.exception("stats_provider failed")
                extra = {}
            extra.pop("drops", None)
            if extra:
                msg["pipeline"] = _msgpack_safe(extra)
        return msg


def _msgpack_safe(x):
    """Make a stats_provider result msgpack-friendly (numpy scalars -> Python, NaN -> None)."""
    if isinstance(x, dict):
        return {str(k): _msgpack_safe(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_msgpack_safe(v) for v in x]
    if hasattr(x, "item") and callable(x.item):
        x = x.item()
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if isinstance(x, (str, int, float, bool)) or x is None:
        return x
    return str(x)
