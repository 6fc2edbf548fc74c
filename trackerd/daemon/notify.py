"""systemd readiness and watchdog notification without a dependency (sd_notify(3)).

* :func:`sd_notify` sends one datagram of ``KEY=value`` lines to ``$NOTIFY_SOCKET`` (a filesystem
  path, or an abstract socket written with a leading ``@``). Outside systemd (no ``NOTIFY_SOCKET``:
  a shell, a container, CI) it does nothing and returns False.
* :func:`watchdog_interval` reads ``WATCHDOG_USEC`` / ``WATCHDOG_PID`` like sd_watchdog_enabled(3).
* :class:`Watchdog` pings ``WATCHDOG=1`` **only while the pipeline heartbeat is fresh** (the time the
  last frame completed). A timer that pings unconditionally would keep a hung pipeline alive forever;
  this way systemd kills and restarts a daemon whose frames stopped coming.

Usage in the daemon's supervisor (main) thread::

    wd = Watchdog(max_age=2.0)            # heartbeat older than 2 s -> stop pinging
    sd_notify("READY=1", "STATUS=tracking 4 cameras")
    while not stop.wait(wd.tick_interval):
        wd.tick()                         # the tracker thread calls wd.beat() after each frame
    sd_notify("STOPPING=1")
"""
from __future__ import annotations

import logging
import os
import socket
import threading
import time
from collections.abc import Callable, Mapping
from pathlib import Path

__all__ = ["sd_notify", "watchdog_interval", "Watchdog"]

log = logging.getLogger(__name__)


def sd_notify(*lines: str, env: Mapping[str, str] | None = None) -> bool:
    """Send ``lines`` (e.g. ``"READY=1"``, ``"STATUS=..."``) as one datagram to ``$NOTIFY_SOCKET``.

    Returns True when the datagram was sent, False when there is no notify socket or sending failed
    (logged; a daemon must not die because systemd went away).
    """
    env = os.environ if env is None else env
    addr = env.get("NOTIFY_SOCKET")
    if not addr or not lines:
        return False
    if addr[0] == "@":                      # abstract namespace
        addr = "\0" + addr[1:]
    elif addr[0] != "/":
        log.warning("NOTIFY_SOCKET=%r is neither a path nor an abstract socket; not notifying", addr)
        return False
    payload = "\n".join(lines).encode()
    try:
        with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC) as s:
            s.connect(addr)
            s.sendall(payload)
    except OSError as e:
        log.warning("sd_notify(%s) to %r failed: %s", ", ".join(lines), env.get("NOTIFY_SOCKET"), e)
        return False
    return True


def watchdog_interval(env: Mapping[str, str] | None = None) -> float | None:
    """The systemd watchdog timeout in seconds, or None when the watchdog is not enabled for us.

    Like sd_watchdog_enabled(3): ``WATCHDOG_USEC`` must be a positive integer, and when
    ``WATCHDOG_PID`` is set it must be our pid (it is for the main process; a child must not ping).
    Ping at least every half of this.
    """
    env = os.environ if env is None else env
    usec = env.get("WATCHDOG_USEC")
    if not usec:
        return None
    try:
        us = int(usec)
    except ValueError:
        log.warning("WATCHDOG_USEC=%r is not an integer; watchdog disabled", usec)
        return None
    if us <= 0:
        return None
    pid = env.get("WATCHDOG_PID")
    if pid:
        try:
            if int(pid) != os.getpid():
                return None
        except ValueError:
            log.warning("WATCHDOG_PID=%r is not an integer; watchdog disabled", pid)
            return None
    return us / 1e6


class Watchdog:
    """Heartbeat-gated systemd watchdog.

    ``beat()`` records progress (call it when a frame set has been fully processed). ``tick()`` (call
    it periodically, e.g. every ``tick_interval`` s from the supervisor loop) sends ``WATCHDOG=1`` when
    the last beat is younger than ``max_age`` (at most one ping per ``tick_interval/2``).

    ``interval`` defaults to :func:`watchdog_interval` (None: watchdog disabled, ``tick`` never pings;
    STATUS lines still go out). ``max_age`` defaults to half the interval (or 5 s). A beat is
    considered fresh only once the first beat arrived: before READY the pipeline has not proven itself.
    ``heartbeat_file``, if given, is rewritten (atomically) with the ping time on every ping, for a
    container HEALTHCHECK that has no systemd.
    """

    def __init__(self, max_age: float | None = None, *, interval: float | None = None,
                 env: Mapping[str, str] | None = None, clock: Callable[[], float] = time.monotonic,
                 notify: Callable[..., bool] | None = None, heartbeat_file: str | os.PathLike | None = None):
        self._env = dict(os.environ if env is None else env)
        self.interval = watchdog_interval(self._env) if interval is None else float(interval)
        self.max_age = float(max_age) if max_age is not None else (self.interval / 2 if self.interval else 5.0)
        self._clock = clock
        self._notify = notify or (lambda *lines: sd_notify(*lines, env=self._env))
        self.heartbeat_file = Path(heartbeat_file) if heartbeat_file else None
        self._last_beat: float | None = None
        self._last_ping: float | None = None
        self.pings = 0
        self.skipped = 0          # ticks at which the heartbeat was stale
        self._stale_logged = False
        self._lock = threading.Lock()
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()

    @property
    def enabled(self) -> bool:
        return self.interval is not None and self.interval > 0

    @property
    def tick_interval(self) -> float:
        """How often to call :meth:`tick`: a quarter of the watchdog interval (at most 1 s)."""
        return min(1.0, self.interval / 4) if self.enabled else 1.0

    def beat(self, t: float | None = None) -> None:
        """Record pipeline progress (thread-safe, cheap: called once per frame)."""
        with self._lock:
            self._last_beat = self._clock() if t is None else t

    def age(self) -> float | None:
        """Seconds since the last beat (None before the first)."""
        with self._lock:
            lb = self._last_beat
        return None if lb is None else self._clock() - lb

    def fresh(self) -> bool:
        a = self.age()
        return a is not None and a <= self.max_age

    def tick(self) -> bool:
        """Ping if due and the heartbeat is fresh; returns True when ``WATCHDOG=1`` was sent."""
        if not self.enabled:
            return False
        now = self._clock()
        if not self.fresh():
            self.skipped += 1
            if not self._stale_logged:
                a = self.age()
                log.warning("pipeline heartbeat %s; not pinging the watchdog",
                            "not seen yet" if a is None else f"stale for {a:.1f} s")
                self._stale_logged = True
            return False
        if self._stale_logged:
            log.info("pipeline heartbeat fresh again; pinging the watchdog")
            self._stale_logged = False
        # Rate limit for callers that tick in a fast loop; well below interval/2, so a ping is never late.
        if self._last_ping is not None and now - self._last_ping < self.tick_interval / 2:
            return False
        self._last_ping = now
        self.pings += 1
        if self.heartbeat_file is not None:
            self._write_heartbeat()
        return bool(self._notify("WATCHDOG=1"))

    def _write_heartbeat(self) -> None:
        try:
            tmp = self.heartbeat_file.with_name(self.heartbeat_file.name + ".tmp")
            tmp.write_text(f"{time.time():.3f}\n")
            os.replace(tmp, self.heartbeat_file)
        except OSError as e:
            log.warning("cannot write heartbeat file %s: %s", self.heartbeat_file, e)

    def status(self, text: str) -> bool:
        """``STATUS=<text>`` (one line, shown by ``systemctl status``)."""
        return bool(self._notify("STATUS=" + " ".join(str(text).splitlines())))

    def ready(self, status: str | None = None) -> bool:
        lines = ["READY=1"] + ([f"STATUS={status}"] if status else [])
        return bool(self._notify(*lines))

    def stopping(self, status: str | None = None) -> bool:
        lines = ["STOPPING=1"] + ([f"STATUS={status}"] if status else [])
        return bool(self._notify(*lines))

    # Optional background thread, for callers without a supervisor loop. It is still gated by the
    # heartbeat, so it cannot hide a hung pipeline.
    def start(self) -> "Watchdog":
        if self._thread is None:
            self._stop.clear()
            self._thread = threading.Thread(target=self._run, name="watchdog", daemon=True)
            self._thread.start()
        return self

    def _run(self) -> None:
        while not self._stop.wait(self.tick_interval):
            try:
                self.tick()
            except Exception:       # never let the watchdog thread die silently
                log.exception("watchdog tick failed")

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
