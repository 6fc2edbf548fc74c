"""sd_notify over real AF_UNIX datagram sockets, and the heartbeat-gated watchdog."""
from __future__ import annotations

import os
import socket
import tempfile
import threading
import time
import uuid
from pathlib import Path

import pytest

from trackerd.daemon.notify import Watchdog, sd_notify, watchdog_interval
from tiny import FakeClock


@pytest.fixture
def notify_socket(tmp_path):
    """A bound AF_UNIX SOCK_DGRAM socket (a filesystem path) standing in for systemd."""
    path = tmp_path / "notify.sock"
    if len(str(path)) > 100:                       # sun_path is 108 bytes
        path = Path(tempfile.mkdtemp(dir="/tmp")) / "n.sock"
    s = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    s.bind(str(path))
    s.settimeout(2.0)
    yield s, {"NOTIFY_SOCKET": str(path)}
    s.close()


def recv_all(s: socket.socket, wait: float = 0.05) -> list[str]:
    out = []
    s.settimeout(wait)
    try:
        while True:
            out.append(s.recv(4096).decode())
    except (socket.timeout, BlockingIOError):
        pass
    return out


def test_sd_notify_path_socket(notify_socket):
    s, env = notify_socket
    assert sd_notify("READY=1", "STATUS=tracking 4 cameras", env=env) is True
    assert s.recv(4096) == b"READY=1\nSTATUS=tracking 4 cameras"


def test_sd_notify_abstract_socket():
    name = f"trackerd-test-{uuid.uuid4().hex}"
    s = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    s.bind("\0" + name)
    s.settimeout(2.0)
    try:
        assert sd_notify("WATCHDOG=1", env={"NOTIFY_SOCKET": "@" + name}) is True
        assert s.recv(4096) == b"WATCHDOG=1"
    finally:
        s.close()


def test_sd_notify_without_systemd_is_a_noop(tmp_path):
    assert sd_notify("READY=1", env={}) is False
    # socket gone (systemd restarted): logged, False, no exception
    assert sd_notify("READY=1", env={"NOTIFY_SOCKET": str(tmp_path / "absent.sock")}) is False
    assert sd_notify("READY=1", env={"NOTIFY_SOCKET": "relative/path"}) is False


def test_sd_notify_uses_environment(notify_socket, monkeypatch):
    s, env = notify_socket
    monkeypatch.setenv("NOTIFY_SOCKET", env["NOTIFY_SOCKET"])
    assert sd_notify("STOPPING=1") is True
    assert s.recv(4096) == b"STOPPING=1"
    monkeypatch.delenv("NOTIFY_SOCKET")
    assert sd_notify("STOPPING=1") is False


def test_watchdog_interval():
    assert watchdog_interval({}) is None
    assert watchdog_interval({"WATCHDOG_USEC": "10000000"}) == 10.0
    assert watchdog_interval({"WATCHDOG_USEC": "2000000", "WATCHDOG_PID": str(os.getpid())}) == 2.0
    assert watchdog_interval({"WATCHDOG_USEC": "2000000", "WATCHDOG_PID": str(os.getpid() + 1)}) is None
    assert watchdog_interval({"WATCHDOG_USEC": "ten"}) is None
    assert watchdog_interval({"WATCHDOG_USEC": "0"}) is None
    assert watchdog_interval({"WATCHDOG_USEC": "1000", "WATCHDOG_PID": "x"}) is None


def test_watchdog_pings_only_while_heartbeat_is_fresh(notify_socket, tmp_path):
    s, env = notify_socket
    env = dict(env, WATCHDOG_USEC="4000000")         # 4 s -> tick every 1 s
    clock = FakeClock()
    hb = tmp_path / "heartbeat"
    wd = Watchdog(max_age=2.0, env=env, clock=clock, heartbeat_file=hb)
    assert wd.enabled and wd.interval == 4.0 and wd.tick_interval == 1.0
    assert wd.tick() is False                        # no heartbeat yet: the pipeline has not proven itself
    assert recv_all(s) == []
    wd.beat()
    assert wd.tick() is True
    assert recv_all(s) == ["WATCHDOG=1"]
    assert hb.exists() and float(hb.read_text()) == pytest.approx(time.time(), abs=5)
    clock.t += 0.1
    assert wd.tick() is False                        # rate limit within one tick interval
    for _ in range(3):                               # pipeline keeps beating: pings go out
        clock.t += 1.0
        wd.beat()
        assert wd.tick() is True
    assert recv_all(s) == ["WATCHDOG=1"] * 3
    clock.t += 2.5                                   # pipeline hung: heartbeat 2.5 s old
    assert wd.tick() is False
    clock.t += 1.0
    assert wd.tick() is False
    assert recv_all(s) == [] and wd.skipped >= 2
    wd.beat()                                        # recovers
    assert wd.tick() is True and recv_all(s) == ["WATCHDOG=1"]


def test_watchdog_disabled_without_watchdog_usec(notify_socket):
    s, env = notify_socket
    wd = Watchdog(env=env)
    wd.beat()
    assert not wd.enabled and wd.tick() is False
    assert wd.ready("up") is True and wd.status("40 fps\nsecond line") is True and wd.stopping() is True
    assert recv_all(s) == ["READY=1\nSTATUS=up", "STATUS=40 fps second line", "STOPPING=1"]


def test_watchdog_thread_stops_pinging_when_heartbeat_goes_stale(notify_socket):
    s, env = notify_socket
    wd = Watchdog(max_age=0.15, interval=0.2, env=env).start()     # ticks every 50 ms
    stop = threading.Event()

    def pipeline():
        while not stop.is_set():
            wd.beat()
            time.sleep(0.01)

    th = threading.Thread(target=pipeline)
    th.start()
    time.sleep(0.5)
    fresh = recv_all(s, wait=0.02)
    stop.set()                                      # the pipeline hangs
    th.join()
    time.sleep(0.3)                                 # heartbeat goes stale after 0.15 s
    recv_all(s, wait=0.02)                          # discard the pings of the last fresh 0.15 s
    time.sleep(0.4)
    stale = recv_all(s, wait=0.02)
    wd.stop()
    assert len(fresh) >= 4 and set(fresh) == {"WATCHDOG=1"}
    assert stale == []
