"""The ZeroMQ publisher, `trackerd listen` and `trackerd keygen` over real sockets on 127.0.0.1."""
from __future__ import annotations

import io
import json
import os
import shutil
import signal
import stat
import subprocess
import sys
import textwrap
import threading
import time

import msgpack
import numpy as np
import pytest
import zmq

from trackerd.cli import main
from trackerd.commands.keygen import keygen
from trackerd.commands.listen import listen
from trackerd.errors import ConfigError, InputError
from trackerd.outputs.protocol import TOPIC_POSE, FrameInfo, decode, encode_meta, encode_pose, meta_message, pose_record
from trackerd.outputs.publisher import BindError, CurveConfig, JsonlWriter, Publisher, check_endpoint, endpoint_is_local
from trackerd.outputs.timing import TimingLog, read_log

from trackerd.model.body import forward_kinematics, neutral_pose
from trackerd.records import PoseEstimate

EP = "tcp://127.0.0.1:*"


@pytest.fixture
def ctx():
    c = zmq.Context()
    yield c
    c.destroy(linger=0)


def make_estimate(frame=7, ncam=3, seed=0, f32_exact=False) -> PoseEstimate:
    rng = np.random.default_rng(seed)
    state = neutral_pose(x=0.3, y=-0.2, yaw=0.4)
    state[10] = 0.7
    joints = forward_kinematics(state[None]).joints[0]
    if f32_exact:            # values a float32 transport carries exactly
        joints = joints.astype(np.float32).astype(np.float64)
        state = state.astype(np.float32).astype(np.float64)
    cf = list(rng.uniform(0, 1, ncam))
    cf[-1] = float("nan")
    co = list(rng.uniform(0, 1, ncam))
    return PoseEstimate(frame=frame, state=state, joints=joints, fitness=0.25, camera_fitness=cf,
                        camera_overlap=co, tracking_state="tracking", body="medium", iterations=10,
                        particles=300, timings={"pso": 8.0})


def frame_info(i, ncam=3, source="live"):
    now = time.time()
    return FrameInfo(index=i, t_capture=[now - 0.004] * ncam, valid=[True] * ncam, source=source)


def make_sub(ctx, endpoint, topics=(b"pose", b"meta"), curve=None, rcvhwm=1000, rcvbuf=None):
    s = ctx.socket(zmq.SUB)
    s.setsockopt(zmq.LINGER, 0)
    s.setsockopt(zmq.RCVHWM, rcvhwm)
    if rcvbuf:
        s.setsockopt(zmq.RCVBUF, rcvbuf)
    if curve:
        spub, cpub, csec = curve
        s.curve_serverkey, s.curve_publickey, s.curve_secretkey = spub, cpub, csec
    for t in topics:
        s.setsockopt(zmq.SUBSCRIBE, t)
    s.connect(endpoint)
    return s


def recv(sock, timeout=2.0):
    """One decoded message or None; never a bare blocking recv."""
    if not sock.poll(int(timeout * 1000)):
        return None
    return decode(sock.recv_multipart())


def wait_topic(sock, topic, timeout=5.0):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        m = recv(sock, 0.1)
        if m is not None and m["topic"] == topic:
            return m
    return None


def drain_poses(sock, idle=0.3):
    out = []
    while sock.poll(int(idle * 1000)):
        m = decode(sock.recv_multipart())
        if m["topic"] == "pose":
            out.append(m)
    return out


# ---------------------------------------------------------------------------------------------------
# delivery
# ---------------------------------------------------------------------------------------------------

def test_subscriber_receives_every_pose_in_order(ctx):
    with Publisher(EP, hwm=1000, queue_size=1000, cameras=["a", "b", "c"], body="medium",
                   meta_interval=60.0) as pub:
        assert pub.endpoint.startswith("tcp://127.0.0.1:") and not pub.endpoint.endswith("*")
        sub = make_sub(ctx, pub.endpoint)
        meta = wait_topic(sub, "meta")          # slow-joiner wait: meta arrives on subscribe
        assert meta is not None and meta["cameras"] == ["a", "b", "c"]
        est = make_estimate()
        n = 300
        for i in range(n):
            pub.publish(est, frame_info(i))
        got = []
        end = time.monotonic() + 10
        while len(got) < n and time.monotonic() < end:
            m = recv(sub, 0.5)
            if m is not None and m["topic"] == "pose":
                got.append(m)
        assert [m["seq"] for m in got] == list(range(n))        # contiguous, in order, none lost
        assert [m["frame"] for m in got] == list(range(n))
        assert all(0 <= m["latency_ms"] < 5000 for m in got)
        np.testing.assert_allclose(got[-1]["joints"], est.joints, atol=1e-6)
        assert "publish_queue" in got[0]["timings"]
        end = time.monotonic() + 2                # counters are updated just after each send
        while pub.stats().published < n and time.monotonic() < end:
            time.sleep(0.005)
        st = pub.stats()
        assert st.published == n and st.dropped_queue == 0 and st.connections == 1


def _publish_and_drain(pub, n, est):
    infos = [frame_info(i) for i in range(n)]
    durations = np.empty(n)
    t0 = time.perf_counter()
    for i in range(n):
        a = time.perf_counter()
        pub.publish(est, infos[i])
        durations[i] = time.perf_counter() - a
    end = time.monotonic() + 30
    while pub.stats().published < n and time.monotonic() < end:
        time.sleep(0.005)
    return durations, time.perf_counter() - t0


def test_slow_subscriber_does_not_block_publish(ctx):
    n = 5000
    est = make_estimate()
    with Publisher(EP, hwm=100, queue_size=n + 10, meta_interval=60.0) as pub:
        base_calls, base_total = _publish_and_drain(pub, n, est)
        assert pub.stats().published == n
    with Publisher(EP, hwm=100, queue_size=n + 10, meta_interval=60.0, sndbuf=65536) as pub:
        stalled = make_sub(ctx, pub.endpoint, rcvhwm=10, rcvbuf=8192)
        assert wait_topic(stalled, "meta") is not None    # subscribed; from now on it never reads
        calls, total = _publish_and_drain(pub, n, est)
        assert pub.stats().published == n                 # every pose went out despite the stalled reader
        # publish() is a put_nowait: fast with or without a stalled subscriber
        assert np.percentile(calls, 99) < 2e-3 and np.percentile(base_calls, 99) < 2e-3
        assert total < 3 * base_total + 1.0, (total, base_total)
        # libzmq dropped for the stalled subscriber at its HWM; it counts the loss from seq gaps
        got = drain_poses(stalled)
        assert 0 < len(got) < n / 2
        pub.publish(est, frame_info(n))                   # the subscriber reads again: the next pose
        nxt = wait_topic(stalled, "pose")                 # arrives and shows the gap
        assert nxt is not None and nxt["seq"] == n
        seqs = [m["seq"] for m in got] + [nxt["seq"]]
        assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs)
        gaps = sum(b - a - 1 for a, b in zip(seqs, seqs[1:]))
        assert gaps == n + 1 - len(seqs) > n / 2
    print(f"5000 publishes: no subscriber {base_total:.3f} s (p99 call {np.percentile(base_calls, 99) * 1e6:.1f} us), "
          f"stalled subscriber {total:.3f} s (p99 call {np.percentile(calls, 99) * 1e6:.1f} us), "
          f"stalled one received {len(got)}")


def test_full_queue_drops_oldest_and_counts(ctx):
    est = make_estimate()
    with Publisher(EP, hwm=10_000, queue_size=4, meta_interval=60.0) as pub:
        sub = make_sub(ctx, pub.endpoint)
        assert wait_topic(sub, "meta") is not None
        results = [pub.publish(est, frame_info(i)) for i in range(3000)]   # far faster than it can send
        time.sleep(0.3)
        st = pub.stats()
        assert st.queued == 3000 and st.dropped_queue > 0
        assert results.count(False) == st.dropped_queue
        assert st.published + st.dropped_queue == 3000
        got = drain_poses(sub)
        assert len(got) == st.published and got[-1]["seq"] == 2999        # the newest one always goes out
        assert pub.drops() == {"publish_queue": st.dropped_queue}


def test_stats_and_meta(ctx):
    with Publisher(EP, stats_interval=0.1, meta_interval=60.0, cameras=["c0"], source="replay",
                   stats_provider=lambda: {"drops": {"acquisition": 3}, "fps_in": np.float64(60.0),
                                           "bad": float("nan")}) as pub:
        sub = make_sub(ctx, pub.endpoint, topics=(b"stats", b"meta"))
        t = time.monotonic()
        meta = wait_topic(sub, "meta")
        assert meta is not None and time.monotonic() - t < 1.0       # on subscribe, not at 1 Hz
        assert meta["source"] == "replay" and meta["publisher"]["hwm"] == 100
        pub.publish(make_estimate(ncam=1), frame_info(0, ncam=1))
        s = wait_topic(sub, "stats")
        assert s is not None and s["drops"] == {"publish_queue": 0, "acquisition": 3}
        assert s["connections"] == 1 and s["state"] == "running"
        assert s["pipeline"] == {"fps_in": 60.0, "bad": None}
        assert isinstance(s["publish_ms"]["max"], float)


def test_encode_errors_are_counted_not_fatal(ctx):
    with Publisher(EP, meta_interval=60.0) as pub:
        sub = make_sub(ctx, pub.endpoint)
        assert wait_topic(sub, "meta") is not None
        bad = make_estimate()
        bad.joints = np.full((16, 3), np.nan)
        pub.publish(bad, frame_info(0))
        pub.publish(make_estimate(), frame_info(1))
        m = wait_topic(sub, "pose")
        assert m["frame"] == 1 and m["seq"] == 1            # seq 0 never went out: a visible gap
        assert pub.stats().encode_errors == 1


def test_close_is_fast_and_flushes(ctx):
    pub = Publisher(EP, queue_size=64, meta_interval=60.0).start()
    sub = make_sub(ctx, pub.endpoint, topics=(b"pose", b"meta", b"stats"))
    assert wait_topic(sub, "meta") is not None
    for i in range(50):
        pub.publish(make_estimate(), frame_info(i))
    t = time.perf_counter()
    pub.close()
    assert time.perf_counter() - t < 1.0
    msgs = []
    while sub.poll(300):
        msgs.append(decode(sub.recv_multipart()))
    assert len([m for m in msgs if m["topic"] == "pose"]) == 50
    assert msgs[-1]["topic"] == "stats" and msgs[-1]["state"] == "stopping"
    with pytest.raises(RuntimeError):
        pub.publish(make_estimate(), frame_info(99))


# ---------------------------------------------------------------------------------------------------
# endpoints
# ---------------------------------------------------------------------------------------------------

@pytest.mark.parametrize("ep", ["tcp://0.0.0.0:5555", "tcp://*:5555", "tcp://192.168.1.20:5555",
                                "tcp://eth0:5555", "tcp://[::]:5555"])
def test_nonlocal_bind_needs_allow_remote(ep):
    with pytest.raises(ConfigError) as ei:
        Publisher(ep)
    assert ei.value.field == "publisher.endpoint" and "allow_remote" in str(ei.value)
    assert check_endpoint(ep, allow_remote=True) is False
    Publisher(ep, allow_remote=True)        # accepted (not started: no wildcard listener in tests)


@pytest.mark.parametrize("ep", ["tcp://127.0.0.1:5555", "tcp://localhost:*", "tcp://[::1]:5555",
                                "tcp://127.0.0.2:7", "ipc:///tmp/trackerd.sock", "inproc://poses"])
def test_local_endpoints(ep):
    assert endpoint_is_local(ep) is True


@pytest.mark.parametrize("ep", ["127.0.0.1:5555", "udp://127.0.0.1:5555", "tcp://127.0.0.1", "tcp://127.0.0.1:x",
                                "tcp://:5555", 5555])
def test_malformed_endpoints(ep):
    with pytest.raises(ConfigError):
        Publisher(ep)


def test_bind_conflict_raises_binderror():
    with Publisher(EP) as a:
        with pytest.raises(BindError):
            Publisher(a.endpoint).start()


def test_inproc_with_shared_context(ctx):
    with Publisher("inproc://poses-test", context=ctx, meta_interval=60.0) as pub:
        sub = make_sub(ctx, "inproc://poses-test")
        assert wait_topic(sub, "meta") is not None
        pub.publish(make_estimate(), frame_info(0))
        assert wait_topic(sub, "pose")["seq"] == 0
        sub.close(linger=0)


# ---------------------------------------------------------------------------------------------------
# JSONL and timing log
# ---------------------------------------------------------------------------------------------------

def test_jsonl_and_timing_log(tmp_path):
    jl, tl_path = tmp_path / "poses.jsonl", tmp_path / "timing.jsonl"
    tl = TimingLog(tl_path, 1000 / 60)
    ests = [make_estimate(frame=i, seed=i) for i in range(10)]
    with Publisher(EP, jsonl=jl, timing_log=tl, meta_interval=60.0) as pub:
        for i, est in enumerate(ests):
            m = time.monotonic()
            pub.publish(est, frame_info(i), spans={"acquisition": (m - 0.004, m - 0.003),
                                                   "processing": (m - 0.002, m - 0.001),
                                                   "estimation": (m - 0.001, m)})
    tl.close()
    lines = jl.read_text().splitlines()
    assert len(lines) == 10
    for line, est in zip(lines, ests):
        rec = json.loads(line)
        ref = est.to_record()
        ref["camera_fitness"] = [None if v != v else v for v in ref["camera_fitness"]]
        ref["camera_overlap"] = [None if v != v else v for v in ref["camera_overlap"]]
        assert rec == ref
    d = read_log(tl_path)
    assert len(d.frames) == 10
    r = d.frames[3]
    assert r["frame"] == 3 and r["seq"] == 3 and r["drops"] == {"publish_queue": 0}
    assert {"acquisition", "queue_wait", "processing", "estimation", "publish_queue", "publish"} <= set(r["span"])
    assert r["span"]["publish"][0] >= r["span"]["publish_queue"][1] - 1e-6
    assert 3.0 < r["end_to_end_ms"] < 1000


def test_jsonl_survives_sigkill(tmp_path):
    p = tmp_path / "poses.jsonl"
    code = textwrap.dedent(f"""
        from trackerd.outputs.publisher import JsonlWriter
        w = JsonlWriter({str(p)!r})
        i = 0
        while True:
            w.write({{"frame": i, "joints": {{"pelvis": [0.1, 0.2, 0.3]}}, "pad": "x" * 500, "nan": float("nan")}})
            if i == 300:
                print("go", flush=True)
            i += 1
    """)
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE)
    assert proc.stdout.readline().strip() == b"go"
    time.sleep(0.05)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait(timeout=10)
    raw = p.read_bytes()
    lines = raw.split(b"\n")
    complete = lines[:-1]
    assert len(complete) > 300
    for i, line in enumerate(complete):
        rec = json.loads(line)
        assert rec["frame"] == i and rec["nan"] is None
    # a writer reopening after a cut line starts on a fresh line
    with open(p, "ab") as f:
        f.write(b'{"frame": 9')
    w = JsonlWriter(p)
    w.write({"frame": -1})
    w.close()
    assert json.loads(p.read_bytes().split(b"\n")[-2]) == {"frame": -1}


# ---------------------------------------------------------------------------------------------------
# CURVE and keygen
# ---------------------------------------------------------------------------------------------------

@pytest.fixture
def curve_keys(tmp_path):
    keys = tmp_path / "keys"
    allowed = tmp_path / "authorized"
    allowed.mkdir()
    spub, ssec = keygen(keys, "server")
    gpub, gsec = keygen(keys, "good")
    bpub, bsec = keygen(keys, "bad")
    shutil.copy(gpub, allowed / "good.key")
    return {"server": (spub, ssec), "good": (gpub, gsec), "bad": (bpub, bsec), "allowed": allowed}


def _client(keys, name):
    import zmq.auth
    spub, _ = zmq.auth.load_certificate(keys["server"][0])
    cpub, csec = zmq.auth.load_certificate(keys[name][1])
    return spub, cpub, csec


def test_keygen_files(tmp_path, capsys):
    d = tmp_path / "k"
    assert main(["keygen", str(d), "--name", "viewer1"]) == 0
    pub, sec = d / "viewer1.key", d / "viewer1.key_secret"
    assert pub.is_file() and sec.is_file() and "viewer1.key_secret" in capsys.readouterr().out
    assert stat.S_IMODE(sec.stat().st_mode) == 0o600
    import zmq.auth
    p1, s1 = zmq.auth.load_certificate(sec)
    p2, s2 = zmq.auth.load_certificate(pub)
    assert p1 == p2 and s1 and s2 is None and len(p1) == 40
    before = sec.read_bytes()
    assert main(["keygen", str(d), "--name", "viewer1"]) == 78         # never overwrite silently
    assert sec.read_bytes() == before
    assert main(["keygen", str(d), "--name", "viewer1", "--force"]) == 0
    assert sec.read_bytes() != before
    assert main(["keygen", str(d), "--name", "../evil"]) == 78


def test_curve_config_validation(tmp_path, curve_keys):
    with pytest.raises(ConfigError):
        CurveConfig(tmp_path / "nope", curve_keys["allowed"]).load()
    with pytest.raises(ConfigError):            # a public key where the secret one belongs
        CurveConfig(curve_keys["server"][0], curve_keys["allowed"]).load()
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(ConfigError):
        CurveConfig(curve_keys["server"][1], empty).load()
    (empty / "junk.key").write_text("not a key\n")
    with pytest.raises(ConfigError):
        CurveConfig(curve_keys["server"][1], empty).load()


def test_curve_authorised_client_receives_unauthorised_does_not(ctx, curve_keys):
    curve = CurveConfig(curve_keys["server"][1], curve_keys["allowed"])
    with Publisher(EP, curve=curve, meta_interval=60.0) as pub:
        good = make_sub(ctx, pub.endpoint, curve=_client(curve_keys, "good"))
        bad = make_sub(ctx, pub.endpoint, curve=_client(curve_keys, "bad"))
        plain = make_sub(ctx, pub.endpoint)
        est = make_estimate()
        got, bad_got, plain_got = [], [], []
        end = time.monotonic() + 8
        i = 0
        while len(got) < 20 and time.monotonic() < end:
            pub.publish(est, frame_info(i))
            i += 1
            for s, acc in ((good, got), (bad, bad_got), (plain, plain_got)):
                while s.poll(0):
                    m = decode(s.recv_multipart())
                    if m["topic"] == "pose":
                        acc.append(m)
            time.sleep(0.01)
        time.sleep(0.2)
        for s, acc in ((bad, bad_got), (plain, plain_got)):
            while s.poll(50):
                acc.append(s.recv_multipart())
        assert len(got) >= 20
        assert bad_got == [] and plain_got == []


def test_listen_cli_with_curve(tmp_path, curve_keys, capsys):
    curve = CurveConfig(curve_keys["server"][1], curve_keys["allowed"])
    jl = tmp_path / "listened.jsonl"
    stop = threading.Event()
    with Publisher(EP, curve=curve, meta_interval=60.0) as pub:
        est = make_estimate(f32_exact=True)

        def feed():
            i = 0
            while not stop.is_set():
                pub.publish(est, frame_info(i))
                i += 1
                time.sleep(0.01)

        th = threading.Thread(target=feed)
        th.start()
        try:
            rc = main(["listen", pub.endpoint, "--count", "5", "--timeout", "10", "--jsonl", str(jl),
                       "--curve-server-key", str(curve_keys["server"][0]),
                       "--curve-client-key", str(curve_keys["good"][1])])
        finally:
            stop.set()
            th.join()
    assert rc == 0
    out = capsys.readouterr().out
    assert out.count("frame ") >= 5 and "received 5 poses" in out
    recs = [json.loads(line) for line in jl.read_text().splitlines()]
    assert len(recs) == 5
    ref = est.to_record()
    ref["camera_fitness"] = [None if v != v else v for v in ref["camera_fitness"]]
    ref["camera_overlap"] = [None if v != v else v for v in ref["camera_overlap"]]
    for r in recs:
        assert {k: v for k, v in r.items() if k not in ("frame", "timings")} == \
               {k: v for k, v in ref.items() if k not in ("frame", "timings")}
    # only one of the two key options is an input error (exit 78)
    assert main(["listen", pub.endpoint, "--curve-server-key", str(curve_keys["server"][0])]) == 78


def test_listen_reports_gaps_and_bad_messages(ctx, tmp_path):
    """A hand-made publisher sends a gap and a corrupted message; listen logs, counts and goes on."""
    xpub = ctx.socket(zmq.XPUB)
    xpub.setsockopt(zmq.LINGER, 0)
    xpub.bind(EP)
    ep = xpub.getsockopt(zmq.LAST_ENDPOINT).decode()
    out = io.StringIO()
    result = {}
    jl = tmp_path / "l.jsonl"
    th = threading.Thread(target=lambda: result.update(r=listen(ep, topics=("pose", "meta"), count=3, timeout=5,
                                                                jsonl=jl, out=out)))
    th.start()
    subs = set()
    end = time.monotonic() + 5
    while len(subs) < 2 and time.monotonic() < end:            # both subscriptions arrived
        if xpub.poll(100):
            subs.add(xpub.recv())
    assert subs == {b"\x01pose", b"\x01meta"}
    est = make_estimate()
    xpub.send_multipart(encode_meta(meta_message(["a", "b", "c"])))
    xpub.send_multipart(encode_pose(est, frame_info(10), seq=0))
    xpub.send_multipart([TOPIC_POSE, b"\xc1garbage"])
    good = encode_pose(est, frame_info(11), seq=1)
    m = msgpack.unpackb(good[1])
    m["v"] = 99
    xpub.send_multipart([TOPIC_POSE, msgpack.packb(m)])       # a future schema: rejected, not guessed
    xpub.send_multipart(good)
    xpub.send_multipart(encode_pose(est, frame_info(15), seq=5))
    th.join(timeout=10)
    status, st = result["r"]
    text = out.getvalue()
    assert status == 0 and st.poses == 3 and st.bad == 2 and st.dropped == 3 and st.meta == 1
    assert "dropped seq 2..4 (3)" in text and "received 3 poses, 3 dropped (seq gaps), 2 bad messages" in text
    assert "meta: schema v1" in text
    recs = [json.loads(line) for line in jl.read_text().splitlines()]
    assert [r["frame"] for r in recs] == [10, 11, 15]
    assert recs[0] == pose_record(decode(encode_pose(est, frame_info(10), seq=0)))
    xpub.close(linger=0)


def test_listen_timeout_exits_1(ctx):
    out = io.StringIO()
    status, st = listen("tcp://127.0.0.1:1", timeout=0.3, out=out, context=ctx)
    assert status == 1 and "no message" in out.getvalue() and st.poses == 0
    with pytest.raises(InputError):
        listen("nonsense", timeout=0.1, out=out, context=ctx)


def test_listen_ctrl_c_exits_0():
    # a suite started in the background by a non-interactive shell has SIGINT ignored, and a child
    # inherits that (Python then installs no KeyboardInterrupt handler): give the child the default
    proc = subprocess.Popen([sys.executable, "-m", "trackerd", "listen", "tcp://127.0.0.1:1"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    try:
        line = proc.stdout.readline()
        assert "listening on tcp://127.0.0.1:1" in line
        time.sleep(0.2)
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=10)
    finally:
        proc.kill()
    assert proc.returncode == 0, err
    assert "received 0 poses" in out
