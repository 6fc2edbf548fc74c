"""rerun viewer: what is logged (read back from .rrd files), the bounded queue, sinks, CLI helpers, and
``trackerd view`` end to end over a real ZeroMQ socket."""
from __future__ import annotations

import argparse
import re
import socket
import threading
import time
from collections import defaultdict

import numpy as np
import pytest

rr = pytest.importorskip("rerun")
pa = pytest.importorskip("pyarrow")

from trackerd.model.body import DOF_INDEX, NSEG, forward_kinematics, get_body, neutral_pose  # noqa: E402
from trackerd.model.camera import Camera  # noqa: E402
from trackerd.errors import ConfigError  # noqa: E402
from trackerd.records import FrameSet, Observation, PoseEstimate  # noqa: E402
from trackerd.outputs.viewer import (CLASS_ESTIMATE, RerunViewer, add_rerun_argument, cone_mesh, cone_outlines,  # noqa: E402
                             fitness_color, parse_serve_address, viewer_from_args)

BODY = get_body("medium")


def make_cameras(w=320, h=180):
    """Four cameras around the origin, deliberately not symmetric (so R is not its own transpose)."""
    cams = []
    for i, a in enumerate(np.linspace(0.3, 0.3 + 2 * np.pi, 4, endpoint=False)):
        eye = [4.0 * np.cos(a), 3.5 * np.sin(a), 1.8 + 0.2 * i]
        cams.append(Camera.looking_at(f"cam{i}", eye, [0.2, -0.1, 1.0], w, h, fov_x_deg=55 + 3 * i))
    return cams


def make_estimates(n, tracking_from=2):
    out = []
    for f in range(n):
        s = neutral_pose(BODY, x=0.05 * f, yaw=0.1 * f)
        s[DOF_INDEX["l_shoulder_flex"]] = 0.2 * f
        s[DOF_INDEX["r_knee_flex"]] = 0.1 * f
        fk = forward_kinematics(s, BODY)
        out.append(PoseEstimate(frame=100 + f, state=s, joints=fk.joints, fitness=0.05 + 0.04 * f,
                                camera_fitness=[0.1, 0.2, 0.3, 0.4], camera_overlap=[0.9, 0.8, float("nan"), 0.7],
                                tracking_state="tracking" if f >= tracking_from else "initializing",
                                body="medium", iterations=3, particles=50,
                                gbest_history=[0.5 - 0.01 * f, 0.4 - 0.01 * f, 0.3 - 0.01 * f],
                                timings={"pso": 10.0 + f, "preprocess": 2.0}))
    return out


def read(path):
    return rr.chunk.RrdReader(path).stream().to_chunks()


def temporal(chunks, entity, column, timeline="frame"):
    """{time: value} of a temporal column across all chunks of ``entity``."""
    out = {}
    for c in chunks:
        if c.entity_path != entity or c.is_static:
            continue
        rb = c.to_record_batch()
        if column not in rb.schema.names:
            continue
        for t, v in zip(rb.column(timeline).to_pylist(), rb.column(column).to_pylist()):
            out[t] = v
    return out


def static(chunks, entity, column):
    for c in chunks:
        if c.entity_path == entity and c.is_static:
            rb = c.to_record_batch()
            if column in rb.schema.names:
                return rb.column(column).to_pylist()[-1]
    raise KeyError(f"{entity} {column}")


@pytest.fixture
def scene():
    rng = np.random.default_rng(3)
    cams = make_cameras()
    images = [rng.integers(0, 255, (c.height, c.width, 3), dtype=np.uint8) for c in cams]
    obs = [Observation(silhouette=(rng.random((90, 160)) > 0.5).astype(np.uint8), edges=np.zeros((90, 160), np.uint8),
                       distance=rng.random((90, 160)).astype(np.float32)) for _ in cams]
    return cams, images, obs


# ----------------------------------------------------------------------------- geometry
def test_cone_mesh_is_closed_and_on_the_cones():
    fk = forward_kinematics(neutral_pose(BODY), BODY)
    n = 12
    v, nrm, tri = cone_mesh(fk.A, fk.B, fk.radii, n=n)
    assert v.shape == (NSEG * (4 * n + 2), 3) and tri.shape == (NSEG * 4 * n, 3)
    assert tri.max() < len(v) and tri.dtype == np.uint32
    np.testing.assert_allclose(np.linalg.norm(nrm, axis=1), 1.0, atol=1e-5)
    # every edge of every cone's triangles is shared by exactly two triangles (watertight, after merging
    # the duplicated cap/side ring vertices by position)
    key = {tuple(np.round(p, 5)): i for i, p in enumerate(v)}
    canon = np.array([key[tuple(np.round(p, 5))] for p in v])
    edges = defaultdict(int)
    for a, b, c in canon[tri]:
        for e in ((a, b), (b, c), (c, a)):
            edges[tuple(sorted(e))] += 1
    assert set(edges.values()) == {2}
    # side vertices lie at radius r1 (ring A) / r2 (ring B) from the axis
    for s in range(NSEG):
        A, B = fk.A[s], fk.B[s]
        u = (B - A) / np.linalg.norm(B - A)
        ring_a = v[s * (4 * n + 2): s * (4 * n + 2) + n] - A
        d = np.linalg.norm(ring_a - np.outer(ring_a @ u, u), axis=1)
        np.testing.assert_allclose(d, fk.radii[s, 0], atol=1e-5)
    # outward normals on the side: pointing away from the axis
    side_n = nrm[:n]
    assert np.all(np.einsum("ij,ij->i", side_n, v[:n] - fk.A[0]) > 0)


def test_cone_outlines_touch_the_contour():
    A, B, r = np.array([[0, 0, 0.0]]), np.array([[0, 0, 1.0]]), np.array([[0.1, 0.1]])
    rings, gens = cone_outlines(A, B, r, eye=[5.0, 0, 0.5], n=8)
    assert rings.shape == (1, 2, 9, 3) and gens.shape == (1, 2, 2, 3)
    np.testing.assert_allclose(rings[0, 0, 0], rings[0, 0, -1], atol=1e-12)   # closed circles
    np.testing.assert_allclose(np.linalg.norm(rings[0, 1, :, :2], axis=1), 0.1)
    np.testing.assert_allclose(rings[0, 1, :, 2], 1.0)
    # seen from +x, the contour generators of a vertical cylinder are at y = +-r, from z=0 to z=1
    assert sorted(gens[0, :, 0, 1]) == pytest.approx([-0.1, 0.1])
    np.testing.assert_allclose(gens[0, :, :, 2], [[0, 1], [0, 1]])


def test_fitness_colours():
    assert tuple(fitness_color(0.0)[:3]) == (40, 200, 70)
    assert tuple(fitness_color(1.0)[:3]) == (220, 40, 40)
    assert fitness_color(float("nan"))[0] == 150


# ----------------------------------------------------------------------------- logged content
def test_logged_content_read_back(tmp_path, scene):
    cams, images, obs = scene
    ests = make_estimates(4)
    v = RerunViewer(cams, BODY, sink="memory", image_every=2, image_scale=0.5, show_swarm=True, recording_id="t1")
    rng = np.random.default_rng(0)
    swarm = rng.normal(size=(50, 26))
    t0 = time.time() - 1.0                     # captured a second ago
    for k, e in enumerate(ests):
        fs = FrameSet(seq=k, index=e.frame, images=images, t_capture=[t0 + k * 0.04] * 4, valid=[True] * 4)
        assert v.submit(e, observations=obs, frameset=fs, swarm=swarm, ground_truth=e.joints + 0.01)
    v.close()
    assert v.stats()["logged"] == 4 and v.errors == 0
    rrd = tmp_path / "mem.rrd"
    rrd.write_bytes(v.memory.drain_as_bytes())
    reader = rr.chunk.RrdReader(rrd)
    assert len(reader.blueprints()) == 1 and reader.recordings()[0].recording_id == "t1"
    chunks = read(rrd)
    ents = {c.entity_path for c in chunks}
    for cam in cams:
        for sub in ("", "/image", "/image/silhouette", "/image/model", "/image/skeleton"):
            assert f"/world/cameras/{cam.name}{sub}" in ents
    for e in ("/world/estimate/joints", "/world/estimate/body", "/world/ground_truth/joints", "/world/optimizer/swarm",
              "/metrics/fitness", "/metrics/fps", "/metrics/overlap/cam0", "/timing/pso", "/timing/preprocess",
              "/timing/latency_ms", "/log/tracking", "/optimizer/gbest"):
        assert e in ents, e
    assert "/metrics/overlap/cam2" not in ents              # NaN overlap is not plotted

    # joints: exactly the logged float32 positions, on the frame timeline (and capture_time)
    joints = temporal(chunks, "/world/estimate/joints", "Points3D:positions")
    assert sorted(joints) == [e.frame for e in ests]
    for e in ests:
        np.testing.assert_array_equal(np.array(joints[e.frame], dtype=np.float32), e.joints.astype(np.float32))
    kp = temporal(chunks, "/world/estimate/joints", "Points3D:keypoint_ids")
    assert kp[100] == list(range(16))
    assert temporal(chunks, "/world/estimate/joints", "Points3D:class_ids")[100] == [CLASS_ESTIMATE]
    cap = {}
    for c in chunks:
        if c.entity_path == "/world/estimate/joints" and not c.is_static:
            rb = c.to_record_batch()
            ns = rb.column("capture_time").cast(pa.int64()).to_pylist()
            cap.update(zip(rb.column("frame").to_pylist(), ns))
    for k, e in enumerate(ests):                          # the oldest valid capture time of the frame set
        assert cap[e.frame] == pytest.approx((t0 + k * 0.04) * 1e9, abs=1e3)
    gt = temporal(chunks, "/world/ground_truth/joints", "Points3D:positions")
    np.testing.assert_allclose(np.array(gt[101]), ests[1].joints + 0.01, atol=1e-6)

    # the cone mesh is the FK of the state
    mesh = temporal(chunks, "/world/estimate/body", "Mesh3D:vertex_positions")
    fk = forward_kinematics(ests[3].state, BODY)
    np.testing.assert_allclose(np.array(mesh[103]), cone_mesh(fk.A, fk.B, fk.radii)[0], atol=1e-6)

    # cameras: Transform3D (ChildFromParent, the OpenCV R, t) and Pinhole at the display size (scale 0.5)
    for cam in cams:
        d = cam.scaled(cam.width // 2, cam.height // 2)
        ent = f"/world/cameras/{cam.name}"
        np.testing.assert_allclose(np.array(static(chunks, ent, "Transform3D:mat3x3")[0]).reshape(3, 3).T, cam.R,
                                   atol=1e-6)           # rerun stores matrices column-major
        np.testing.assert_allclose(static(chunks, ent, "Transform3D:translation")[0], cam.t, atol=1e-6)
        assert static(chunks, ent, "Transform3D:relation") == [rr.TransformRelation.ChildFromParent.value]
        np.testing.assert_allclose(np.array(static(chunks, ent, "Pinhole:image_from_camera")[0]).reshape(3, 3).T, d.K,
                                   rtol=1e-6)
        assert static(chunks, ent, "Pinhole:resolution")[0] == [d.width, d.height]
        # projected skeleton = Camera.project of the joints with the display camera (every 2nd estimate)
        sk = temporal(chunks, f"{ent}/image/skeleton", "Points2D:positions")
        assert sorted(sk) == [100, 102]
        np.testing.assert_allclose(np.array(sk[102]), d.project(ests[2].joints), atol=1e-3)
        img = temporal(chunks, f"{ent}/image", "Image:format")
        assert sorted(img) == [100, 102]
        model = temporal(chunks, f"{ent}/image/model", "LineStrips2D:strips")
        assert len(model[102]) == 4 * NSEG          # 2 end circles + 2 contour lines per cone, all in view

    # series
    fit = temporal(chunks, "/metrics/fitness", "Scalars:scalars")
    assert [fit[e.frame][0] for e in ests] == pytest.approx([e.fitness for e in ests])
    pso = temporal(chunks, "/timing/pso", "Scalars:scalars")
    assert [pso[e.frame][0] for e in ests] == [10.0, 11.0, 12.0, 13.0]
    lat = temporal(chunks, "/timing/latency_ms", "Scalars:scalars")
    assert all(800.0 < x[0] < 5000.0 for x in lat.values())     # now - oldest capture time
    gb = temporal(chunks, "/optimizer/gbest", "Scalars:scalars", timeline="pso_iteration")
    assert len(gb) == 12 and gb[0] == [0.5] and gb[11] == [pytest.approx(0.27)]
    assert static(chunks, "/timing/pso", "SeriesLines:names") == ["pso ms"]
    # tracking state changes as a text log
    txt = temporal(chunks, "/log/tracking", "TextLog:text")
    assert sorted(txt) == [100, 102]
    assert "start -> initializing" in txt[100][0] and "initializing -> tracking" in txt[102][0]


def test_save_sink_writes_a_complete_rrd(tmp_path, scene):
    cams, images, obs = scene
    path = tmp_path / "view.rrd"
    with RerunViewer(cams, BODY, sink="save", target=path, image_scale=1.0) as v:
        for e in make_estimates(3):
            v.submit(e, images=images)
    chunks = read(path)
    assert len(rr.chunk.RrdReader(path).blueprints()) == 1
    cam = cams[1]
    np.testing.assert_allclose(np.array(static(chunks, "/world/cameras/cam1", "Pinhole:image_from_camera")[0])
                               .reshape(3, 3).T, cam.K, rtol=1e-6)     # scale 1: the calibration itself
    assert static(chunks, "/world/cameras/cam1", "Pinhole:resolution")[0] == [cam.width, cam.height]
    assert len(temporal(chunks, "/world/estimate/joints", "Points3D:positions")) == 3
    assert rr.chunk.RrdReader(path).store() is not None      # the footer was written (LazyStore needs it)


def test_bounded_queue_drops_instead_of_blocking():
    v = RerunViewer(make_cameras(), BODY, sink="memory", queue_size=8)
    v.pause()
    est = make_estimates(1)[0]
    worst = 0.0
    t0 = time.perf_counter()
    for _ in range(1000):
        t = time.perf_counter()
        v.submit(est)
        worst = max(worst, time.perf_counter() - t)
    total = time.perf_counter() - t0
    st = v.stats()
    assert st["submitted"] == 1000 and st["accepted"] + st["dropped"] == 1000
    assert st["accepted"] <= 8 + 1 and st["dropped"] >= 1000 - 9
    assert total < 1.0 and worst < 0.05, (total, worst)
    v.resume()
    v.close()
    v.memory.drain_as_bytes()
    assert v.logged == v.accepted and v.errors == 0
    assert v.submit(est) is False                 # closed: dropped, never blocks


def test_malformed_estimate_is_dropped_not_raised():
    v = RerunViewer([], BODY, sink="memory")
    bad = PoseEstimate(frame=1, state=np.zeros(26), joints=np.zeros(5), fitness=None, camera_fitness=[],
                       camera_overlap=[], tracking_state="tracking")
    assert v.submit(bad) is False
    assert v.errors == 1 and v.dropped == 1
    assert v.submit(make_estimates(1)[0]) is True
    v.close()
    v.memory.drain_as_bytes()
    assert v.logged == 1


def test_options_inputs_jpeg_and_no_images(tmp_path, scene):
    cams, images, obs = scene
    from trackerd.config import RerunConfig
    from trackerd.outputs.viewer import viewer_from_config

    v = RerunViewer(cams, BODY, sink="memory", image_every=1, show_inputs=True, jpeg_quality=80)
    v.submit(make_estimates(1)[0], images=images, observations=obs)
    v.close()
    (tmp_path / "a.rrd").write_bytes(v.memory.drain_as_bytes())
    chunks = read(tmp_path / "a.rrd")
    ents = {c.entity_path for c in chunks}
    assert {"/inputs/cam0/distance", "/inputs/cam3/silhouette"} <= ents
    dist = temporal(chunks, "/inputs/cam1/distance", "DepthImage:format")
    assert len(dist) == 1
    assert len(temporal(chunks, "/world/cameras/cam0/image", "EncodedImage:blob")) == 1      # JPEG
    assert temporal(chunks, "/world/cameras/cam0/image", "Image:format") == {}

    cfg = RerunConfig(mode="save", path=tmp_path / "b.rrd", images=False, image_every=1)
    v = viewer_from_config(cfg, cams, BODY)
    assert viewer_from_config(RerunConfig(), cams, BODY) is None
    v.submit(make_estimates(1)[0], images=images, observations=obs)
    v.close()
    ents = {c.entity_path for c in read(tmp_path / "b.rrd")}
    assert "/world/cameras/cam0/image" not in ents                        # images: false
    assert {"/world/cameras/cam0/image/model", "/world/cameras/cam0/image/silhouette"} <= ents
    assert "/inputs/cam0/distance" not in ents                            # show_inputs off by default


# ----------------------------------------------------------------------------- sinks
def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _listeners(port: int) -> list[str]:
    """Local addresses (hex, as /proc/net/tcp{,6} writes them) listening on ``port``."""
    out = []
    for f in ("/proc/net/tcp", "/proc/net/tcp6"):
        try:
            lines = open(f).read().splitlines()[1:]
        except FileNotFoundError:
            continue
        for ln in lines:
            parts = ln.split()
            addr, p = parts[1].split(":")
            if parts[3] == "0A" and int(p, 16) == port:
                out.append(addr)
    return out


def test_serve_binds_loopback_only():
    port = _free_port()
    v = RerunViewer([], BODY, sink="serve", target=str(port))
    try:
        deadline = time.monotonic() + 5
        while not _listeners(port) and time.monotonic() < deadline:
            time.sleep(0.05)
        addrs = _listeners(port)
        assert addrs == ["0100007F"], addrs             # 127.0.0.1, no wildcard listener
        # rerun's own URI for the server: /proxy up to 0.2x, /relay later (both accepted by viewers)
        assert re.fullmatch(rf"rerun\+http://127\.0\.0\.1:{port}/(proxy|relay)", v.uri), v.uri
        with socket.create_connection(("127.0.0.1", port), timeout=2):
            pass
    finally:
        v.close()
    deadline = time.monotonic() + 5
    while _listeners(port) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert _listeners(port) == []                       # close() shuts the server down


def test_web_sink_serves_the_viewer_page_and_its_relay_on_loopback():
    """The server side of ``--rerun web`` without a browser: the page (rerun's web viewer from the
    wheel) over HTTP, the relay the page's URL names, both on 127.0.0.1 only."""
    import urllib.parse
    import urllib.request

    v = RerunViewer(make_cameras(), BODY, sink="web", target="127.0.0.1:0", relay_port=0)
    try:
        m = re.fullmatch(r"http://127\.0\.0\.1:(\d+)/\?url=(.+)", v.web_url)
        assert m, v.web_url
        web_port = int(m.group(1))
        relay = urllib.parse.unquote(m.group(2))
        assert relay == v.uri and re.fullmatch(r"rerun\+http://127\.0\.0\.1:(\d+)/(proxy|relay)", relay), relay
        relay_port = int(re.search(r":(\d+)/", relay).group(1))
        assert relay_port != web_port
        deadline = time.monotonic() + 10
        page = None
        while page is None and time.monotonic() < deadline:
            try:
                with urllib.request.urlopen(f"http://127.0.0.1:{web_port}/", timeout=5) as r:
                    page = (r.status, r.read().decode("utf-8", "replace"))
            except OSError:
                time.sleep(0.2)
        assert page is not None and page[0] == 200
        assert "<html" in page[1].lower() and "re_viewer_bg.wasm" in page[1], page[1][:300]   # the viewer app
        for port in (web_port, relay_port):
            addrs = _listeners(port)
            assert addrs == ["0100007F"], (port, addrs)
    finally:
        v.close()


def test_swarm_is_sampled_only_for_every_nth_estimate(tmp_path, scene):
    cams, images, obs = scene
    v = RerunViewer(cams, BODY, sink="memory", show_swarm=True, swarm_every=3, image_every=100)
    rng = np.random.default_rng(1)
    due = []
    for k, e in enumerate(make_estimates(7)):
        d = v.swarm_due()
        due.append(d)
        assert v.submit(e, swarm=rng.normal(size=(40, 26)) if d else None)
    v.close()
    assert due == [True, False, False, True, False, False, True]
    assert not RerunViewer([], BODY, sink="memory").swarm_due()        # show_swarm off: never read the swarm
    rrd = tmp_path / "swarm.rrd"
    rrd.write_bytes(v.memory.drain_as_bytes())
    chunks = read(rrd)
    strips = temporal(chunks, "/world/optimizer/swarm", "LineStrips3D:strips")
    assert sorted(strips) == [100, 103, 106]
    from trackerd.model.body import BONES
    assert all(len(v) == 40 * len(BONES) for v in strips.values())     # each particle's skeleton
    gbest = temporal(chunks, "/optimizer/gbest", "Scalars:scalars", timeline="pso_iteration")
    assert len(gbest) == 7 * 3                  # every estimate's gbest per iteration


def test_serve_on_a_busy_port_is_a_clear_error():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        with pytest.raises(ConfigError, match="a free port to serve on"):
            RerunViewer([], BODY, sink="serve", target=str(s.getsockname()[1]))


def test_remote_bind_needs_allow_remote_and_bad_targets():
    with pytest.raises(ConfigError, match="loopback"):
        RerunViewer([], BODY, sink="serve", target="0.0.0.0:9999")
    with pytest.raises(ConfigError, match="rerun connect"):
        RerunViewer([], BODY, sink="connect", target="http://example:9876")
    with pytest.raises(ConfigError, match="one of save"):
        RerunViewer([], BODY, sink="browser")
    with pytest.raises(ConfigError, match="loopback"):
        RerunViewer([], BODY, sink="web", target="0.0.0.0:9999")
    with pytest.raises(ConfigError, match="other than the relay"):
        RerunViewer([], BODY, sink="web", target="127.0.0.1:9999", relay_port=9999)
    with pytest.raises(ConfigError, match="unique camera names"):
        RerunViewer([make_cameras()[0], make_cameras()[0]], BODY)
    assert parse_serve_address(None) == ("127.0.0.1", 9876)
    assert parse_serve_address("0.0.0.0:1234") == ("0.0.0.0", 1234)
    assert parse_serve_address("[::1]:99") == ("::1", 99)
    with pytest.raises(ConfigError):
        parse_serve_address("host:99999")


# ----------------------------------------------------------------------------- CLI helpers
def _parser():
    p = argparse.ArgumentParser()
    p.add_argument("recording", nargs="?")
    add_rerun_argument(p)
    return p


def test_rerun_argument_parsing():
    p = _parser()
    assert p.parse_args([]).rerun is None
    assert p.parse_args(["--rerun", "save", "x.rrd"]).rerun == ("save", "x.rrd")
    assert p.parse_args(["--rerun", "serve"]).rerun == ("serve", None)
    assert p.parse_args(["rec", "--rerun", "serve", "0.0.0.0:1"]).rerun == ("serve", "0.0.0.0:1")
    assert p.parse_args(["--rerun=connect=rerun+http://h:1/proxy"]).rerun == ("connect", "rerun+http://h:1/proxy")
    assert p.parse_args(["--rerun", "spawn"]).rerun == ("spawn", None)
    web = p.parse_args(["rec", "--rerun", "web", "127.0.0.1:0", "--rerun-relay-port", "0"])
    assert web.rerun == ("web", "127.0.0.1:0") and web.rerun_relay_port == 0 and not web.rerun_allow_remote
    assert p.parse_args(["--rerun", "web"]).rerun == ("web", None)
    for bad in (["--rerun", "save"], ["--rerun", "browser"], ["--rerun", "serve", "1", "rec"],
                ["--rerun", "web", "1", "2"]):
        with pytest.raises(SystemExit):
            p.parse_args(bad)


def test_viewer_from_args_logs_to_the_file(tmp_path):
    args = _parser().parse_args(["--rerun", "save", str(tmp_path / "a.rrd"), "--rerun-swarm"])
    assert viewer_from_args(_parser().parse_args([]), [], BODY) is None
    v = viewer_from_args(args, make_cameras(), BODY)
    assert v.sink == "save" and v.show_swarm
    for e in make_estimates(2):
        v.submit(e)
    v.close()
    assert len(temporal(read(tmp_path / "a.rrd"), "/world/estimate/joints", "Points3D:positions")) == 2


# ----------------------------------------------------------------------------- trackerd view over ZeroMQ
def test_view_command_end_to_end(tmp_path):
    zmq = pytest.importorskip("zmq")
    from trackerd.outputs import protocol
    from trackerd.formats.calibration import save_calibration
    from trackerd.commands import view

    cams = make_cameras()
    calib = save_calibration(cams, tmp_path / "calib.toml")
    ests = make_estimates(40)
    ctx = zmq.Context()
    pub = ctx.socket(zmq.PUB)
    pub.setsockopt(zmq.LINGER, 0)
    port = pub.bind_to_random_port("tcp://127.0.0.1")
    stop = threading.Event()
    sent = {}

    def publish():
        seq = 0
        while not stop.is_set() and seq < len(ests):
            if seq % 10 == 0:
                pub.send_multipart(protocol.encode_meta(protocol.meta_message([c.name for c in cams], body="medium")))
            e = ests[seq]
            t = time.time()
            info = protocol.FrameInfo(index=e.frame, t_capture=[t - 0.03] * 4, valid=[True] * 4)
            pub.send_multipart(protocol.encode_pose(e, info, seq=seq))
            sent[e.frame] = e
            pub.send_multipart([b"pose", b"\x93garbage"])      # malformed: counted and skipped
            seq += 1
            time.sleep(0.03)

    th = threading.Thread(target=publish, daemon=True)
    th.start()
    rrd = tmp_path / "view.rrd"
    p = argparse.ArgumentParser()
    view.add_arguments(p)
    args = p.parse_args([f"tcp://127.0.0.1:{port}", "--save", str(rrd), "--count", "5", "--calibration", str(calib),
                         "--idle-timeout", "10", "--body", "large"])
    try:
        assert view.run(args) == 0
    finally:
        stop.set()
        th.join(5)
        pub.close()
        ctx.term()
    chunks = read(rrd)
    joints = temporal(chunks, "/world/estimate/joints", "Points3D:positions")
    assert len(joints) == 5
    for frame, pos in joints.items():
        np.testing.assert_array_equal(np.array(pos, dtype=np.float32), sent[frame].joints.astype(np.float32))
    assert "/world/cameras/cam3/image/model" in {c.entity_path for c in chunks}
    np.testing.assert_allclose(np.array(static(chunks, "/world/cameras/cam2", "Transform3D:translation")[0]),
                               cams[2].t, atol=1e-6)
    lat = temporal(chunks, "/timing/latency_ms", "Scalars:scalars")
    assert len(lat) == 5 and all(20.0 < x[0] < 5000.0 for x in lat.values())
    # --body large: the cones are the FK of the received state with that body
    mesh = temporal(chunks, "/world/estimate/body", "Mesh3D:vertex_positions")
    frame = min(mesh)
    fk = forward_kinematics(sent[frame].state.astype(np.float32).astype(np.float64), get_body("large"))
    np.testing.assert_allclose(np.array(mesh[frame]), cone_mesh(fk.A, fk.B, fk.radii)[0], atol=1e-5)


def test_view_command_idle_timeout_and_bad_options(capsys):
    from trackerd.commands import view
    from trackerd.errors import InputError

    p = argparse.ArgumentParser()
    view.add_arguments(p)
    port = _free_port()               # nobody publishes there
    t = time.monotonic()
    assert view.run(p.parse_args([f"tcp://127.0.0.1:{port}", "--save", "/dev/null", "--idle-timeout", "0.5"])) == 0
    assert time.monotonic() - t < 5
    assert "received 0 poses" in capsys.readouterr().out
    with pytest.raises(InputError, match="--serve"):
        view.run(p.parse_args(["--serve", "tcp://127.0.0.1:5555"]))
    with pytest.raises(InputError, match="--count"):
        view.run(p.parse_args(["--save", "/dev/null", "--count", "0"]))


def test_view_spawn_needs_a_display(monkeypatch):
    from trackerd.commands import view
    from trackerd.errors import InputError

    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    monkeypatch.setattr(view.sys, "platform", "linux")
    p = argparse.ArgumentParser()
    view.add_arguments(p)
    with pytest.raises(InputError, match="headless"):
        view.run(p.parse_args([]))


def test_render_overlay_script(tmp_path):
    """scripts/render_overlay.py (the docs figure) runs headless and writes a PNG."""
    import subprocess
    import sys
    from pathlib import Path

    script = Path(__file__).resolve().parent.parent / "scripts" / "render_overlay.py"
    out = tmp_path / "fig.png"
    from tiny import env_for_subprocess
    r = subprocess.run([sys.executable, str(script), "--headless", "--out", str(out), "--camera", "1"],
                       env=env_for_subprocess(), capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    data = out.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 20_000


def test_replay_with_rerun_swarm_logs_the_sampled_particles(tmp_path, capsys):
    """The pipeline reads the swarm only for the viewer's sampled estimates and logs their skeletons."""
    import json

    from tiny import tiny_recording, tiny_tracker

    from trackerd.cli import main
    from trackerd.model.body import BONES

    rec = tiny_recording(tmp_path / "rec", frames=8, cameras=3, size=(120, 68))
    rrd = tmp_path / "swarm.rrd"
    rc = main(["replay", str(rec), "--speed", "max", "--tracker", json.dumps(tiny_tracker(3)), "--device", "cpu",
               "--endpoint", "tcp://127.0.0.1:*", "--rerun", "save", str(rrd), "--rerun-swarm"])
    assert rc == 0
    chunks = read(rrd)
    strips = temporal(chunks, "/world/optimizer/swarm", "LineStrips3D:strips")
    fitness = temporal(chunks, "/metrics/fitness", "Scalars:scalars")
    assert strips and set(strips) < set(fitness)               # some estimates, not all
    assert all(0 < len(v) <= 32 * len(BONES) and len(v) % len(BONES) == 0 for v in strips.values())
    assert temporal(chunks, "/optimizer/gbest", "Scalars:scalars", timeline="pso_iteration")


def test_linger_keeps_a_serving_viewer_until_stopped(capsys):
    from trackerd.daemon.runner import linger_viewer

    v = RerunViewer([], BODY, sink="serve", target=str(_free_port()))
    try:
        stop = threading.Event()
        threading.Timer(0.5, stop.set).start()
        t = time.monotonic()
        linger_viewer(v, 60.0, stop)
        assert 0.4 < time.monotonic() - t < 5.0
        assert f"stays up for 60 s at {v.uri}" in capsys.readouterr().out
        t = time.monotonic()
        linger_viewer(v, 0.0, threading.Event())                # no linger: returns at once
        assert time.monotonic() - t < 0.5
    finally:
        v.close()
    mem = RerunViewer([], BODY, sink="memory")
    linger_viewer(mem, 60.0, threading.Event())                 # nothing serves: nothing to wait for
    mem.close()
