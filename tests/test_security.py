"""Security: exposure of the daemon's sockets, CURVE, safe YAML, no shell, paths, unit and image hardening.

Checklist section I (docs/reliability.md). Sockets are checked where the kernel keeps them
(/proc/net/tcp and tcp6, matched to the daemon's own socket inodes), not by reading the config.
"""
from __future__ import annotations

import logging
import os
import re
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import yaml
import zmq

from trackerd.outputs import protocol
from trackerd.config import config_from_dict, load_config
from trackerd.errors import ConfigError, InputError
from trackerd.outputs.publisher import Publisher
from trackerd.daemon.pipeline import Pipeline
from trackerd.daemon.rig import build_rig

from tiny import env_for_subprocess, tiny_recording, tiny_tracker

ROOT = Path(__file__).resolve().parent.parent
PKG = ROOT / "trackerd"
FRAMES = 10
SIZE = (120, 68)
TINY_TRACKER = tiny_tracker(7)
pytestmark = pytest.mark.timeout(60)


@pytest.fixture(scope="module")
def recording(tmp_path_factory) -> Path:
    return tiny_recording(tmp_path_factory.mktemp("sec") / "rec", FRAMES, cameras=2, size=SIZE)


# ============================================================================ I1: listeners
def _socket_inodes(pid: int) -> set[int]:
    out = set()
    for fd in os.listdir(f"/proc/{pid}/fd"):
        try:
            target = os.readlink(f"/proc/{pid}/fd/{fd}")
        except OSError:
            continue
        m = re.match(r"socket:\[(\d+)\]", target)
        if m:
            out.add(int(m.group(1)))
    return out


def _hex_addr(h: str, v6: bool) -> str:
    import ipaddress
    import struct

    if not v6:
        return str(ipaddress.IPv4Address(struct.pack("<I", int(h, 16))))
    words = [int(h[i:i + 8], 16) for i in range(0, 32, 8)]
    return str(ipaddress.IPv6Address(b"".join(struct.pack("<I", w) for w in words)))


def listeners(pid: int) -> list[tuple[str, int]]:
    """(address, port) of every TCP socket in LISTEN state owned by ``pid`` (tcp and tcp6)."""
    inodes = _socket_inodes(pid)
    out = []
    for name, v6 in (("/proc/net/tcp", False), ("/proc/net/tcp6", True)):
        if not os.path.exists(name):
            continue
        for line in Path(name).read_text().splitlines()[1:]:
            f = line.split()
            local, state, inode = f[1], f[3], int(f[9])
            if state != "0A" or inode not in inodes:          # 0A = LISTEN
                continue
            addr, port = local.split(":")
            out.append((_hex_addr(addr, v6), int(port, 16)))
    return out


def _is_loopback(addr: str) -> bool:
    import ipaddress
    a = ipaddress.ip_address(addr)
    if getattr(a, "ipv4_mapped", None) is not None:
        a = a.ipv4_mapped
    return a.is_loopback


def _port_free(port: int) -> bool:
    import socket
    s = socket.socket()
    try:
        s.bind(("127.0.0.1", port))
        return True
    except OSError:
        return False
    finally:
        s.close()


def test_daemon_with_defaults_listens_on_loopback_only(recording, tmp_path):
    """`trackerd run` with no publisher section (default endpoint tcp://127.0.0.1:5555) and the rerun
    server on its default bind: every listening socket of the process is on 127.0.0.1 / ::1."""
    import socket
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    rr_port = s.getsockname()[1]
    s.close()
    if not _port_free(5555):
        pytest.skip("port 5555 (the default endpoint) is taken on this machine")
    cfg = tmp_path / "defaults.yaml"
    cfg.write_text(yaml.safe_dump({"recording": str(recording), "sources": {"loop": True},
                                   "tracker": TINY_TRACKER, "body": "recording",
                                   "processing": {"tracking_size": list(SIZE)},
                                   "rerun": {"mode": "serve", "port": rr_port}}))
    proc = subprocess.Popen([sys.executable, "-m", "trackerd", "run", "-c", str(cfg)], env=env_for_subprocess(),
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        found: list[tuple[str, int]] = []
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline and proc.poll() is None:
            found = listeners(proc.pid)
            if {5555, rr_port} <= {p for _, p in found}:
                break
            time.sleep(0.1)
        alive = proc.poll() is None
    finally:
        proc.terminate()
        out = proc.communicate(timeout=15)[0]
    assert alive, out[-3000:]
    ports = {p for _, p in found}
    assert 5555 in ports and rr_port in ports, (found, out[-2000:])
    wild = [(a, p) for a, p in found if a in ("0.0.0.0", "::")]
    assert not wild, f"wildcard listeners: {wild}"
    assert all(_is_loopback(a) for a, _ in found), found
    assert "reachable from other hosts" not in out


@pytest.mark.parametrize("endpoint", ["tcp://0.0.0.0:5599", "tcp://*:5599", "tcp://[::]:5599", "tcp://eth0:5599",
                                      "tcp://192.168.1.20:5599"])
def test_binding_elsewhere_needs_allow_remote(endpoint, tmp_path):
    path = tmp_path / "c.yaml"
    path.write_text(yaml.safe_dump({"recording": str(tmp_path), "publisher": {"endpoint": endpoint}}))
    with pytest.raises(ConfigError) as ei:
        load_config(path)
    e = ei.value
    assert e.source == str(path) and e.field == "publisher.endpoint" and "allow_remote" in e.expected
    with pytest.raises(ConfigError, match="allow_remote"):
        Publisher(endpoint)


def test_explicit_remote_bind_is_logged_as_a_warning(caplog):
    with caplog.at_level(logging.WARNING, logger="trackerd.outputs.publisher"):
        pub = Publisher("tcp://0.0.0.0:*", allow_remote=True).start()
        try:
            ep = pub.endpoint
        finally:
            pub.close()
    assert ep.startswith("tcp://0.0.0.0:")
    msgs = [r.getMessage() for r in caplog.records if r.levelno >= logging.WARNING]
    assert any("reachable from other hosts" in m and "UNENCRYPTED" in m for m in msgs), msgs


def test_rerun_serve_elsewhere_needs_allow_remote(tmp_path):
    path = tmp_path / "c.yaml"
    path.write_text(yaml.safe_dump({"recording": str(tmp_path), "rerun": {"mode": "serve", "bind": "0.0.0.0"}}))
    with pytest.raises(ConfigError) as ei:
        load_config(path)
    assert ei.value.field == "rerun.bind" and ei.value.source == str(path)


# ============================================================================ I2: CURVE through the daemon
def test_curve_unauthenticated_client_gets_nothing_authorised_gets_everything(recording, tmp_path):
    from trackerd.commands.keygen import keygen

    keys = tmp_path / "keys"
    allowed = tmp_path / "allowed"
    allowed.mkdir()
    srv_pub, srv_sec = keygen(keys, "server")
    cli_pub, cli_sec = keygen(keys, "client")
    _, rogue_sec = keygen(keys, "rogue")                    # a valid key pair, not on the allow-list
    shutil.copy(cli_pub, allowed / "client.key")
    doc = {"recording": str(recording), "sources": {"pacing": "max"}, "ring_buffer": {"policy": "lossless"},
           "tracker": TINY_TRACKER, "body": "recording", "processing": {"tracking_size": list(SIZE)},
           "publisher": {"endpoint": "tcp://127.0.0.1:*",
                         "curve": {"server_secret_key": str(srv_sec), "authorized_keys": str(allowed)}}}
    cfg = config_from_dict(doc, source="<test>")
    import zmq.auth
    server_public, _ = zmq.auth.load_certificate(srv_pub)
    pipe = Pipeline(cfg).start(hold_sources=True)
    ctx = zmq.Context()
    socks = {}
    try:
        ep = pipe.publisher.endpoint
        for name, sec in (("authorised", cli_sec), ("rogue", rogue_sec), ("plain", None)):
            s = ctx.socket(zmq.SUB)
            s.setsockopt(zmq.LINGER, 0)
            if sec is not None:
                pub_k, sec_k = zmq.auth.load_certificate(sec)
                s.curve_publickey, s.curve_secretkey, s.curve_serverkey = pub_k, sec_k, server_public
            s.setsockopt(zmq.SUBSCRIBE, b"")
            s.connect(ep)
            socks[name] = s
        got = {k: [] for k in socks}
        deadline = time.monotonic() + 10
        while not got["authorised"] and time.monotonic() < deadline:        # meta = handshake done
            if socks["authorised"].poll(50):
                got["authorised"].append(socks["authorised"].recv_multipart())
        assert got["authorised"], "the authorised client never completed the CURVE handshake"
        pipe.release_sources()
        stop = threading.Event()
        th = threading.Thread(target=lambda: pipe.run_until(stop), daemon=True)
        th.start()
        poses = {k: [] for k in socks}
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline and len(poses["authorised"]) < FRAMES:
            for k, s in socks.items():
                while s.poll(10):
                    m = protocol.decode(s.recv_multipart())
                    if m["topic"] == "pose":
                        poses[k].append(m["frame"])
        time.sleep(0.3)
        for k, s in socks.items():
            while s.poll(10):
                m = protocol.decode(s.recv_multipart())
                if m["topic"] == "pose":
                    poses[k].append(m["frame"])
        stop.set()
        th.join(10)
    finally:
        for s in socks.values():
            s.close(linger=0)
        ctx.term()
        st = pipe.stop()
    assert poses["authorised"] == list(range(FRAMES)) and st.published == FRAMES
    assert poses["rogue"] == [] and poses["plain"] == []


def test_curve_requires_recent_libzmq():
    assert zmq.has("curve")
    assert zmq.zmq_version_info() >= (4, 3, 2)       # CVE-2019-13132; CurveConfig.load refuses older


# ============================================================================ I5 / C4: YAML and shell
def _sources():
    return sorted(PKG.rglob("*.py"))


def test_yaml_is_only_loaded_safely():
    bad = []
    for f in _sources():
        for n, line in enumerate(f.read_text().splitlines(), 1):
            code = line.split("#", 1)[0]
            if re.search(r"yaml\.(load|load_all)\(", code) and "SafeLoader" not in code:
                bad.append(f"{f.relative_to(ROOT)}:{n}: {line.strip()}")
            if re.search(r"yaml\.(unsafe_load|full_load|unsafe_load_all|full_load_all)\b|Loader=yaml\.(Loader|FullLoader|UnsafeLoader)|"
                         r"yaml\.(Loader|FullLoader|UnsafeLoader)\b", code):
                bad.append(f"{f.relative_to(ROOT)}:{n}: {line.strip()}")
    assert not bad, bad


def test_no_shell_with_user_strings():
    bad = []
    for f in _sources():
        for n, line in enumerate(f.read_text().splitlines(), 1):
            code = line.split("#", 1)[0]
            if re.search(r"shell\s*=\s*True|os\.system\(|os\.popen\(|subprocess\.(getoutput|getstatusoutput)\(|"
                         r"\bos\.exec[lv]p?e?\(|\beval\(|\bexec\(|pickle\.loads?\(", code):
                bad.append(f"{f.relative_to(ROOT)}:{n}: {line.strip()}")
    assert not bad, bad


@pytest.mark.parametrize("loader", ["config", "manifest", "calibration"])
def test_hostile_yaml_tags_refused_without_side_effect(tmp_path, loader):
    mark = tmp_path / "pwned"
    payload = f"!!python/object/apply:os.system ['touch {mark}']"
    if loader == "config":
        f = tmp_path / "c.yaml"
        f.write_text(f"recording: {tmp_path}\ntracker: {payload}\n")
        with pytest.raises(ConfigError) as ei:
            load_config(f)
    elif loader == "manifest":
        from trackerd.formats.recording import Recording
        (tmp_path / "manifest.yaml").write_text(f"fps: 25\ncalibration: {payload}\ncameras: []\n")
        with pytest.raises(InputError) as ei:
            Recording.open(tmp_path)
        f = tmp_path / "manifest.yaml"
    else:
        from trackerd.formats.calibration import load_calibration
        f = tmp_path / "calib.yaml"
        f.write_text(f"%YAML:1.0\n---\ncam1: {payload}\n")
        with pytest.raises(InputError) as ei:
            load_calibration(f)
    assert str(f) in str(ei.value)
    assert not mark.exists()


# ============================================================================ paths
def test_manifest_paths_cannot_escape_the_recording_without_saying_so(recording, tmp_path, caplog):
    from trackerd.formats.recording import Recording

    rec = tmp_path / "rec"
    shutil.copytree(recording, rec)
    man = yaml.safe_load((rec / "manifest.yaml").read_text())
    shutil.move(str(rec / "cam1.mp4"), str(tmp_path / "cam1.mp4"))
    man["cameras"][0]["video"] = "../cam1.mp4"
    (rec / "manifest.yaml").write_text(yaml.safe_dump(man))
    with pytest.raises(InputError) as ei:
        Recording.open(rec)
    assert ei.value.field == "cameras[0].video" and "allow_outside" in ei.value.expected
    man["allow_outside"] = True
    (rec / "manifest.yaml").write_text(yaml.safe_dump(man))
    with caplog.at_level(logging.INFO, logger="trackerd.formats.recording"):
        Recording.open(rec)
    assert any("outside the recording folder" in r.getMessage() for r in caplog.records)


@pytest.mark.parametrize("evil", ["../../evil", "a/b", "..", "x\\y"])
def test_camera_names_cannot_write_outside_the_output_folder(recording, tmp_path, evil):
    """Camera names become file names (record_input, plates): a calibration or manifest with a name
    like '../../evil' is refused before anything is opened or written."""
    from trackerd.formats.calibration import load_calibration, save_calibration

    rec = tmp_path / "rec"
    shutil.copytree(recording, rec)
    cams = load_calibration(rec / "calibration.toml")
    import dataclasses
    cams[0] = dataclasses.replace(cams[0], name=evil)
    save_calibration(cams, rec / "calibration.toml")
    man = yaml.safe_load((rec / "manifest.yaml").read_text())
    man["cameras"][0]["name"] = evil
    (rec / "manifest.yaml").write_text(yaml.safe_dump(man))
    out = tmp_path / "out" / "recorded"
    cfg = config_from_dict({"recording": str(rec), "record_input": {"path": str(out)}}, source="<test>")
    with pytest.raises(ConfigError) as ei:
        build_rig(cfg)
    assert ei.value.field == "cameras[0].name" and str(rec / "manifest.yaml") == ei.value.source
    assert not out.exists() and not list(tmp_path.glob("**/evil*"))


def test_relative_config_paths_resolve_against_the_config_folder(tmp_path):
    d = tmp_path / "etc"
    d.mkdir()
    f = d / "c.yaml"
    f.write_text(yaml.safe_dump({"recording": "rec", "timing": {"log": "../logs/t.jsonl"},
                                 "publisher": {"poses_jsonl": "poses.jsonl"}}))
    cfg = load_config(f)
    assert cfg.recording == d / "rec" and cfg.publisher.poses_jsonl == d / "poses.jsonl"
    assert cfg.timing.log == d / "../logs/t.jsonl"          # explicit '..' is the operator's choice


# ============================================================================ I3: systemd unit
UNIT = ROOT / "config" / "trackerd.service"


def _unit_settings() -> dict[str, list[str]]:
    out: dict[str, list[str]] = {}
    for line in UNIT.read_text().splitlines():
        line = line.strip()
        if not line or line.startswith(("#", ";", "[")) or "=" not in line:
            continue
        k, v = line.split("=", 1)
        out.setdefault(k.strip(), []).append(v.strip())
    return out


def test_unit_hardening_settings():
    s = _unit_settings()
    one = {k: v[-1] for k, v in s.items()}
    assert one["User"] not in ("root", "0") and one["Group"] not in ("root", "0")
    for k, v in {"NoNewPrivileges": "yes", "ProtectSystem": "strict", "ProtectHome": "yes", "PrivateTmp": "yes",
                 "ProtectKernelTunables": "yes", "ProtectKernelModules": "yes", "ProtectControlGroups": "yes",
                 "RestrictSUIDSGID": "yes", "LockPersonality": "yes", "RestrictRealtime": "yes",
                 "RestrictNamespaces": "yes", "SystemCallArchitectures": "native"}.items():
        assert one.get(k) == v, (k, one.get(k))
    assert one["CapabilityBoundingSet"] == "" and one["AmbientCapabilities"] == ""
    assert "@system-service" in one["SystemCallFilter"]
    assert set(one["RestrictAddressFamilies"].split()) <= {"AF_UNIX", "AF_INET", "AF_INET6", "AF_NETLINK"}
    assert one["RestartPreventExitStatus"] == "78" and one["Restart"] == "on-failure"
    assert float(one["RestartSec"].rstrip("s")) >= 2
    assert one["Type"] == "notify" and "WatchdogSec" in one
    # MemoryDenyWriteExecute is documented as deliberately off (Warp's LLVM JIT, libffi trampolines)
    assert "MemoryDenyWriteExecute" not in s and "MemoryDenyWriteExecute=yes" in UNIT.read_text()


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="systemd-analyze not installed")
def test_systemd_analyze_security_and_verify(tmp_path):
    r = subprocess.run(["systemd-analyze", "security", "--offline=true", str(UNIT)], capture_output=True,
                       text=True, timeout=60)
    m = re.search(r"Overall exposure level for \S+: ([\d.]+)", r.stdout + r.stderr)
    if m is None:
        pytest.skip(f"systemd-analyze security --offline unsupported here: {(r.stdout + r.stderr)[-300:]}")
    assert float(m.group(1)) <= 4.0, r.stdout[-2000:]
    # verify: with ExecStart pointing at an executable that exists here, the unit has no other problem
    unit = tmp_path / "trackerd.service"
    unit.write_text(UNIT.read_text().replace("/opt/trackerd/venv/bin/trackerd", shutil.which("true") or "/bin/true"))
    r = subprocess.run(["systemd-analyze", "verify", str(unit)], capture_output=True, text=True, timeout=60)
    problems = [ln for ln in (r.stdout + r.stderr).splitlines() if "trackerd.service" in ln]
    assert r.returncode == 0 and not problems, r.stdout + r.stderr


# ============================================================================ container
def test_dockerfile_runs_as_non_root():
    lines = [ln.strip() for ln in (ROOT / "Dockerfile").read_text().splitlines()]
    stages = [i for i, ln in enumerate(lines) if ln.upper().startswith("FROM ")]
    final = lines[stages[-1]:]
    users = [(i, ln.split(None, 1)[1]) for i, ln in enumerate(final) if ln.upper().startswith("USER ")]
    entry = [i for i, ln in enumerate(final) if ln.upper().startswith("ENTRYPOINT")]
    assert users and entry, "the final stage needs USER and ENTRYPOINT"
    last_user_before = [u for i, u in users if i < entry[0]]
    assert last_user_before and last_user_before[-1].split(":")[0] not in ("root", "0")
    assert not [u for i, u in users if i > entry[0] and u.split(":")[0] in ("root", "0")]
    assert any("127.0.0.1:5555:5555" in ln for ln in lines), "the documented docker run publishes on loopback"
