"""Live view of the tracker in rerun: skeleton, body cones, cameras, overlays, metrics.

:class:`RerunViewer` owns an explicit :class:`rerun.RecordingStream` and **one logging thread** fed by a
bounded queue. :meth:`RerunViewer.submit` never blocks: when the queue is full the item is dropped and
counted (the tracker must never wait for a viewer; docs/reliability.md). All per-frame logging,
including ``set_time`` (which is per thread in rerun), happens on that thread; the static data (view
coordinates, annotation context, camera frusta, blueprint) is logged once at construction.

Entity layout (world Z up, metres, as the calibration)::

    /world                               ViewCoordinates RIGHT_HAND_Z_UP, AnnotationContext (static)
    /world/cameras/<name>                Transform3D (OpenCV R, t: ChildFromParent) + Pinhole RDF (static)
    /world/cameras/<name>/image          the downscaled camera image (every image_every-th estimate)
    /world/cameras/<name>/image/silhouette   SegmentationImage (class 2, tinted)
    /world/cameras/<name>/image/model    LineStrips2D: projected cone outlines, coloured by fitness
    /world/cameras/<name>/image/skeleton Points2D: projected joints (keypoints -> bones)
    /world/estimate/joints               Points3D with keypoint ids (class 1: bones from the context)
    /world/estimate/body                 Mesh3D: the 11 truncated cones, coloured by fitness
    /world/ground_truth/joints           Points3D (class 3), when given
    /world/optimizer/swarm               LineStrips3D: the sampled particles' skeletons (show_swarm; sampled frames)
    /metrics/fitness, /metrics/overlap/<cam>, /metrics/fps, /metrics/viewer_dropped
    /timing/<stage> (ms, from est.timings), /timing/latency_ms
    /optimizer/gbest                     gbest fitness per PSO iteration (show_swarm; timeline pso_iteration)
    /inputs/<cam>/silhouette, /inputs/<cam>/distance   the tracker's inputs (show_inputs)
    /log/tracking                        TextLog: tracking state changes, viewer drops

Timelines: ``frame`` (the estimate's frame index) and, when known, ``capture_time`` (wall clock).
Sinks: ``save`` (FileSink to an .rrd), ``spawn`` (a local viewer process), ``connect`` (push to a
viewer's gRPC server), ``serve`` (host a gRPC server, bound to 127.0.0.1 unless ``allow_remote``;
bounded by ``memory_limit``), ``web`` (``serve`` plus rerun's web viewer over HTTP from the same
process: any browser opens :attr:`RerunViewer.web_url`), ``memory`` (tests: :attr:`RerunViewer.memory`).
"""
from __future__ import annotations

import argparse
import collections
import ipaddress
import logging
import math
import queue
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from trackerd.model.body import BONES, JOINTS, NDOF, NJOINT, BodyDims, forward_kinematics
from trackerd.model.camera import Camera
from trackerd.errors import ConfigError
from trackerd.records import FrameSet, Observation, ObservationSet, PoseEstimate

__all__ = ["RerunViewer", "SINKS", "cone_mesh", "cone_outlines", "fitness_color", "make_blueprint",
           "add_rerun_argument", "viewer_from_args", "viewer_from_config", "parse_serve_address",
           "web_viewer_url", "announce", "default_eye", "VIEW_BACKGROUND", "DEFAULT_SERVE_PORT", "DEFAULT_WEB_PORT", "DEFAULT_CONNECT_URL", "CLASS_ESTIMATE", "CLASS_SILHOUETTE",
           "CLASS_GROUND_TRUTH", "ESTIMATE_BONE_COLOR", "SILHOUETTE_COLOR"]

log = logging.getLogger(__name__)

SINKS = ("save", "spawn", "connect", "serve", "web", "memory")
DEFAULT_SERVE_PORT = 9876
DEFAULT_WEB_PORT = 9090
DEFAULT_CONNECT_URL = "rerun+http://127.0.0.1:9876/relay"
LOOPBACK = ("127.0.0.1", "::1", "localhost")

# Class ids of the annotation context. 0 is left undefined: segmentation images draw it transparent.
CLASS_ESTIMATE = 1
CLASS_SILHOUETTE = 2
CLASS_GROUND_TRUTH = 3
ESTIMATE_BONE_COLOR = (240, 240, 240)     # bones of the estimate (joints and cones are coloured by fitness)
GROUND_TRUTH_COLOR = (70, 140, 255)
SILHOUETTE_COLOR = (255, 60, 200, 110)
SWARM_COLOR = (110, 190, 255, 170)         # the particles: blue, apart from the fitness colours of the body

WORLD = "/world"
CAMERAS = "/world/cameras"
_STOP = object()


# ============================================================================ geometry helpers
def _perpendicular_basis(u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors (N, 3) perpendicular to unit axes ``u`` (N, 3) and to each other."""
    # Cross with the world axis least aligned with u (never parallel).
    pick = np.argmin(np.abs(u), axis=1)
    e = np.eye(3)[pick]
    v1 = np.cross(u, e)
    v1 /= np.linalg.norm(v1, axis=1, keepdims=True)
    v2 = np.cross(u, v1)
    return v1, v2


def cone_mesh(A: np.ndarray, B: np.ndarray, radii: np.ndarray, n: int = 16):
    """Triangle mesh of truncated cones from ``A`` (N, 3) to ``B`` (N, 3) with ``radii`` (N, 2).

    Returns ``(vertices (V, 3) float32, normals (V, 3) float32, triangles (T, 3) uint32)``; each cone has
    a side (2n triangles, smooth normals along the slant) and two flat caps (n triangles each).
    """
    A = np.asarray(A, dtype=np.float64).reshape(-1, 3)
    B = np.asarray(B, dtype=np.float64).reshape(-1, 3)
    r = np.asarray(radii, dtype=np.float64).reshape(-1, 2)
    m = A.shape[0]
    axis = B - A
    length = np.linalg.norm(axis, axis=1, keepdims=True)
    u = axis / np.maximum(length, 1e-12)
    v1, v2 = _perpendicular_basis(u)
    th = np.linspace(0.0, 2.0 * np.pi, n, endpoint=False)
    radial = np.cos(th)[None, :, None] * v1[:, None, :] + np.sin(th)[None, :, None] * v2[:, None, :]  # (m,n,3)
    ring_a = A[:, None, :] + r[:, 0, None, None] * radial
    ring_b = B[:, None, :] + r[:, 1, None, None] * radial
    # Side normal of a truncated cone: the radial direction tilted by the slope (r1 - r2) / length.
    side_n = radial * length[:, None, :] + u[:, None, :] * (r[:, 0] - r[:, 1])[:, None, None]
    side_n /= np.linalg.norm(side_n, axis=2, keepdims=True)
    per = 4 * n + 2
    verts = np.concatenate([ring_a, ring_b, ring_a, ring_b, A[:, None, :], B[:, None, :]], axis=1)
    norms = np.concatenate([side_n, side_n, np.repeat(-u[:, None, :], n, 1), np.repeat(u[:, None, :], n, 1),
                            -u[:, None, :], u[:, None, :]], axis=1)
    i = np.arange(n)
    j = (i + 1) % n
    side = np.concatenate([np.stack([i, j, n + i], 1), np.stack([j, n + j, n + i], 1)])
    cap_a = np.stack([np.full(n, 4 * n), 2 * n + j, 2 * n + i], 1)       # facing -u
    cap_b = np.stack([np.full(n, 4 * n + 1), 3 * n + i, 3 * n + j], 1)   # facing +u
    tri_one = np.concatenate([side, cap_a, cap_b])
    tris = (tri_one[None, :, :] + (np.arange(m) * per)[:, None, None]).reshape(-1, 3)
    return (verts.reshape(-1, 3).astype(np.float32), norms.reshape(-1, 3).astype(np.float32),
            tris.astype(np.uint32))


def cone_outlines(A: np.ndarray, B: np.ndarray, radii: np.ndarray, eye: np.ndarray,
                  n: int = 16) -> tuple[np.ndarray, np.ndarray]:
    """3D outline of each cone as seen from ``eye`` (a camera centre).

    Returns ``rings`` (N, 2, n+1, 3): the closed end circles at A and B, and ``generators`` (N, 2, 2, 3):
    the two contour lines ``A +- r1 w`` -> ``B +- r2 w``, ``w`` perpendicular to the axis and the line
    of sight (exact for a cylinder, close for the slim cones of the model).
    """
    A = np.asarray(A, dtype=np.float64).reshape(-1, 3)
    B = np.asarray(B, dtype=np.float64).reshape(-1, 3)
    r = np.asarray(radii, dtype=np.float64).reshape(-1, 2)
    u = B - A
    u /= np.maximum(np.linalg.norm(u, axis=1, keepdims=True), 1e-12)
    v1, v2 = _perpendicular_basis(u)
    th = np.linspace(0.0, 2.0 * np.pi, n + 1)
    radial = np.cos(th)[None, :, None] * v1[:, None, :] + np.sin(th)[None, :, None] * v2[:, None, :]
    rings = np.stack([A[:, None, :] + r[:, 0, None, None] * radial,
                      B[:, None, :] + r[:, 1, None, None] * radial], axis=1)
    sight = 0.5 * (A + B) - np.asarray(eye, dtype=np.float64)
    w = np.cross(u, sight)
    wn = np.linalg.norm(w, axis=1, keepdims=True)
    w = np.where(wn > 1e-9, w / np.maximum(wn, 1e-12), v1)
    plus = np.stack([A + r[:, :1] * w, B + r[:, 1:] * w], axis=1)
    minus = np.stack([A - r[:, :1] * w, B - r[:, 1:] * w], axis=1)
    return rings, np.stack([plus, minus], axis=1)


def fitness_color(fitness: float, good: float = 0.1, bad: float = 0.6, alpha: int = 255) -> np.ndarray:
    """RGBA uint8: green at ``fitness <= good`` through yellow to red at ``>= bad``; grey for NaN."""
    if fitness is None or not math.isfinite(fitness):
        return np.array([150, 150, 150, alpha], dtype=np.uint8)
    t = min(max((fitness - good) / max(bad - good, 1e-9), 0.0), 1.0)
    green, yellow, red = np.array([40, 200, 70]), np.array([235, 210, 40]), np.array([220, 40, 40])
    rgb = green + (yellow - green) * (t / 0.5) if t < 0.5 else yellow + (red - yellow) * ((t - 0.5) / 0.5)
    return np.append(np.round(rgb), alpha).astype(np.uint8)


def parse_serve_address(target: str | None, default_port: int = DEFAULT_SERVE_PORT, *,
                        field: str = "rerun serve address", allow_zero: bool = False) -> tuple[str, int]:
    """``None`` / ``"PORT"`` / ``"HOST:PORT"`` / ``"[::1]:PORT"`` -> (host, port); default
    127.0.0.1:``default_port``. ``allow_zero``: port 0 (a free port, picked when the server starts)."""
    if target is None or str(target).strip() == "":
        return "127.0.0.1", default_port
    s = str(target).strip()
    host, port_s = "127.0.0.1", s
    if s.startswith("["):
        end = s.find("]")
        if end < 0:
            raise ConfigError(None, field, "[IPv6]:PORT", s)
        host, port_s = s[1:end], s[end + 2:] if len(s) > end + 1 else str(default_port)
    elif ":" in s:
        host, port_s = s.rsplit(":", 1)
    lo = 0 if allow_zero else 1
    try:
        port = int(port_s)
    except ValueError:
        raise ConfigError(None, field, f"[HOST:]PORT with PORT in {lo}..65535", s) from None
    if not lo <= port <= 65535:
        raise ConfigError(None, field, f"a port in {lo}..65535" + (" (0: any free port)" if allow_zero else ""),
                          port)
    return host, port


def _free_port(host: str) -> int:
    """A port on ``host`` that nothing listens on now (for port 0: rerun's servers report no bound port)."""
    import socket

    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    with socket.socket(family, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


def _url_host(host: str) -> str:
    """The host part of a URL a browser uses for a server bound to ``host`` (a wildcard bind: this
    machine's name; IPv6 literals in brackets)."""
    import socket

    if host in ("0.0.0.0", "::", ""):
        return socket.gethostname()
    return f"[{host}]" if ":" in host else host


def web_viewer_url(web_host: str, web_port: int, relay_uri: str) -> str:
    """The address to open in a browser: the web viewer's page, told which relay to connect to."""
    from urllib.parse import quote

    return f"http://{_url_host(web_host)}:{web_port}/?url={quote(relay_uri, safe='')}"


def _check_port_free(host: str, port: int) -> None:
    """Raise ConfigError when ``host:port`` cannot be bound. rerun's server binds on its own thread and
    only logs a failure (the SDK call succeeds and the data goes nowhere), so probe first."""
    import socket

    try:
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM, flags=socket.AI_PASSIVE)
    except socket.gaierror as e:
        raise ConfigError(None, "rerun serve address", "a local address to bind", f"{host}: {e}") from None
    family, _, _, _, addr = infos[0]
    with socket.socket(family, socket.SOCK_STREAM) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind(addr)
        except OSError as e:
            raise ConfigError(None, "rerun serve address", "a free port to serve on", f"{host}:{port}: {e.strerror}") \
                from None


def _is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


# ============================================================================ blueprint
VIEW_BACKGROUND = (26, 28, 36)            # the 3D view's background (solid: the browser test finds the view by it)


def default_eye(cameras: Sequence[Camera]) -> tuple[np.ndarray, np.ndarray] | None:
    """(eye position, look target) for the 3D view: the target is the point closest to all cameras'
    optical axes (where the rig looks), the eye outside the rig, above and between the first two
    cameras, so the capture volume and the rig are in view. None without cameras."""
    cams = list(cameras or [])
    if not cams:
        return None
    centers = np.array([c.center for c in cams], dtype=np.float64)
    if len(cams) >= 2:
        # least squares: sum_i (I - d_i d_i^T) (x - c_i) = 0
        M = np.zeros((3, 3))
        b = np.zeros(3)
        for c, cam in zip(centers, cams):
            d = np.asarray(cam.R, dtype=np.float64)[2]          # the optical axis in world coordinates
            P = np.eye(3) - np.outer(d, d)
            M += P
            b += P @ c
        target = np.linalg.lstsq(M, b, rcond=None)[0]
    else:
        target = centers[0] + 3.0 * np.asarray(cams[0].R, dtype=np.float64)[2]
    target[2] = max(float(target[2]), 0.8)                    # about a standing person's middle
    away = centers[:2].mean(axis=0) - target                  # between the first two cameras: all in view
    away[2] = 0.0
    n = np.linalg.norm(away)
    away = away / n if n > 1e-9 else np.array([0.0, -1.0, 0.0])
    dist = max(float(np.linalg.norm(centers[:, :2] - target[:2], axis=1).max()), 2.0)
    eye = target + away * 1.15 * dist + np.array([0.0, 0.0, 0.4 * dist])
    return eye, target


def make_blueprint(camera_names: Sequence[str], *, show_swarm: bool = False, show_inputs: bool = False,
                   eye: tuple[np.ndarray, np.ndarray] | None = None):
    """The default layout, readable at 1280x800: the blueprint tree (views and their entities) on the
    left; the 3D view (body, cameras, floor grid; eye from :func:`default_eye`) over the tracking-state
    log; a grid of the camera views (image, silhouette, projected model) over the fitness and
    latency plots on the right (plus the optimizer's plot and the tracker's inputs when those are
    logged). The selection and time panels start collapsed."""
    import rerun as rr
    import rerun.blueprint as rrb

    camera_names = [_entity_name(n) for n in camera_names]
    extra = {}
    if eye is not None:
        extra["eye_controls"] = rrb.EyeControls3D(position=[float(v) for v in eye[0]],
                                                  look_target=[float(v) for v in eye[1]], eye_up=[0.0, 0.0, 1.0])
    left = rrb.Vertical(
        rrb.Spatial3DView(origin=WORLD, name="3D", background=VIEW_BACKGROUND,
                          line_grid=rrb.LineGrid3D(visible=True, spacing=0.5, plane=rr.components.Plane3D.XY,
                                                   color=(110, 110, 120, 160)), **extra),
        rrb.TextLogView(origin="/log", name="tracking state"),
        row_shares=[5, 1], name="rig",
    )
    right_items = []
    if camera_names:
        right_items.append(rrb.Grid(*[rrb.Spatial2DView(origin=f"{CAMERAS}/{n}", name=n) for n in camera_names],
                                    name="cameras"))
    hidden = rrb.PlotLegend(visible=False)
    # One series each in front (readable at 1280x800); the rest one tab away.
    plots = [rrb.Tabs(rrb.TimeSeriesView(origin="/metrics", contents="/metrics/fitness", name="fitness",
                                         plot_legend=hidden),
                      rrb.TimeSeriesView(origin="/metrics", contents=["/metrics/overlap/**", "/metrics/fps",
                                                                      "/metrics/viewer_dropped"],
                                         name="overlap, rate"), active_tab=0, name="quality"),
             rrb.Tabs(rrb.TimeSeriesView(origin="/timing", contents="/timing/latency_ms", name="latency (ms)",
                                         plot_legend=hidden),
                      rrb.TimeSeriesView(origin="/timing", name="stages (ms)"), active_tab=0, name="timing")]
    if show_swarm:
        plots.append(rrb.TimeSeriesView(origin="/optimizer", name="PSO gbest", plot_legend=hidden))
    right_items.append(rrb.Horizontal(*plots, name="plots"))
    if show_inputs and camera_names:
        right_items.append(rrb.Grid(*[rrb.Spatial2DView(origin=f"/inputs/{n}", name=f"input {n}")
                                      for n in camera_names], name="inputs"))
    shares = [3] + [2] * (len(right_items) - 1) if camera_names else None
    right = rrb.Vertical(*right_items, row_shares=shares, name="views")
    return rrb.Blueprint(rrb.Horizontal(left, right, column_shares=[3, 2], name="trackerd"),
                         rrb.BlueprintPanel(state="expanded"), rrb.SelectionPanel(state="collapsed"),
                         rrb.TimePanel(state="collapsed", timeline="frame"))


# ============================================================================ the viewer
@dataclass
class _Item:
    """What one submit() hands to the logging thread (copies: independent of the caller's buffers)."""

    est: PoseEstimate
    t_submit: float
    fps: float | None
    latency_ms: float | None
    t_capture: float | None
    images: list[np.ndarray | None] | None          # already downscaled BGR
    silhouettes: list[np.ndarray | None] | None
    distances: list[np.ndarray | None] | None
    swarm: np.ndarray | None                        # (P, 3) pelvis positions
    ground_truth: np.ndarray | None                 # (16, 3)
    views_due: bool


class RerunViewer:
    """Log pose estimates to rerun from a dedicated thread (see the module docstring).

    Args:
        cameras: the calibrated cameras (any resolution; the camera views use ``image_scale`` of it).
        body_dims: the body whose cones are drawn (FK of each estimate's state).
        sink: one of :data:`SINKS`.
        target: save: the .rrd path; connect: the viewer URL (default :data:`DEFAULT_CONNECT_URL`);
            serve: ``[HOST:]PORT`` (default 127.0.0.1:9876); spawn: the viewer's port (default 9876).
        show_swarm: also log the particles' skeletons (for every ``swarm_every``-th accepted
            estimate: the caller asks :meth:`swarm_due` and reads the swarm only then) and the gbest
            fitness per PSO iteration.
        swarm_every: see ``show_swarm`` (default: ``image_every``).
        show_inputs: also log the silhouettes and distance maps the tracker was fed.
        image_every: log camera images and 2D overlays for every N-th accepted estimate.
        image_scale: camera views (images, overlays, pinholes) at this fraction of the calibrated size.
        log_images: log the camera images (False: only silhouettes and overlays in the camera views).
        jpeg_quality: compress camera images (None: raw; compression costs ~1 ms per 480x270 image).
        queue_size: bound of the submit queue; a full queue drops (counted in :attr:`dropped`).
        memory_limit: serve: the server's buffer bound (oldest data dropped first, static kept).
        allow_remote: serve, web: permit binding a non-loopback address.
        relay_port: web: the gRPC port of the relay the browser connects to (target is the page's
            ``[HOST:]PORT``, default 127.0.0.1:9090); 0 for either port: a free one.
        fitness_range: (good, bad) fitness for the green -> red colouring.
        camera_labels: names for the per-camera series when ``cameras`` is empty (e.g. from the pose
            stream's meta message); default ``cam<i>``.
        recording_id / application_id: rerun identifiers.
    """

    def __init__(self, cameras: Sequence[Camera] | None, body_dims: BodyDims, sink: str = "memory",
                 target: str | Path | None = None, *, show_swarm: bool = False, show_inputs: bool = False,
                 image_every: int = 5, image_scale: float = 0.5, log_images: bool = True,
                 jpeg_quality: int | None = None,
                 queue_size: int = 8, memory_limit: str = "512MiB", allow_remote: bool = False,
                 relay_port: int = DEFAULT_SERVE_PORT, swarm_every: int | None = None, fitness_range: tuple[float, float] = (0.1, 0.6), camera_labels: Sequence[str] | None = None,
                 recording_id: str | None = None,
                 application_id: str = "trackerd", write_footer: bool = True):
        import rerun as rr

        if sink not in SINKS:
            raise ConfigError(None, "rerun sink", f"one of {', '.join(SINKS)}", sink)
        if int(image_every) < 1:
            raise ConfigError(None, "rerun image_every", "an integer >= 1", image_every)
        if not (0.0 < float(image_scale) <= 4.0):
            raise ConfigError(None, "rerun image_scale", "a scale in (0, 4]", image_scale)
        if int(queue_size) < 1:
            raise ConfigError(None, "rerun queue_size", "an integer >= 1", queue_size)
        self._rr = rr
        self.cameras = list(cameras or [])
        self.body = body_dims
        self.sink = sink
        self.show_swarm = bool(show_swarm)
        self.show_inputs = bool(show_inputs)
        self.image_every = int(image_every)
        self.swarm_every = self.image_every if swarm_every is None else int(swarm_every)
        if self.swarm_every < 1:
            raise ConfigError(None, "rerun swarm_every", "an integer >= 1", swarm_every)
        self.image_scale = float(image_scale)
        self.log_images = bool(log_images)
        self.jpeg_quality = jpeg_quality
        self.fitness_range = (float(fitness_range[0]), float(fitness_range[1]))
        self.display_cameras = [c.scaled(max(1, round(c.width * self.image_scale)),
                                         max(1, round(c.height * self.image_scale))) for c in self.cameras]
        names = [_entity_name(c.name) for c in self.cameras]
        if len(set(names)) != len(names):
            raise ConfigError(None, "cameras", "unique camera names (they name the rerun entities)",
                              [c.name for c in self.cameras])
        self.camera_names = names
        self.camera_labels = names if names else list(camera_labels or [])
        self.blueprint = make_blueprint(names, show_swarm=self.show_swarm, show_inputs=self.show_inputs,
                                        eye=default_eye(self.cameras))

        # counters (written by submit() under the lock, read anywhere)
        self._lock = threading.Lock()
        self.submitted = 0
        self.accepted = 0
        self.dropped = 0
        self.logged = 0
        self.errors = 0
        self._submit_times: collections.deque[float] = collections.deque(maxlen=30)
        self._closed = False

        self.rec = rr.RecordingStream(application_id, recording_id=recording_id,
                                      batcher_config=rr.ChunkBatcherConfig.LOW_LATENCY()
                                      if sink in ("serve", "web", "connect", "spawn") else None)
        self.memory = None
        self.uri: str | None = None
        self.web_url: str | None = None
        self.target = target
        self._open_sink(sink, target, memory_limit=memory_limit, allow_remote=allow_remote,
                        write_footer=write_footer, relay_port=relay_port)
        self._log_static()

        # logging-thread state
        self._q: queue.Queue = queue.Queue(maxsize=int(queue_size))
        self._running = threading.Event()
        self._running.set()
        self._prev_state: str | None = None
        self._known_series: set[str] = set()
        self._pso_counter = 0
        self._last_drop_report = 0.0
        self._reported_drops = 0
        self._thread = threading.Thread(target=self._loop, name="rerun-viewer", daemon=True)
        self._thread.start()

    # ------------------------------------------------------------------ sinks and static data
    def _open_sink(self, sink: str, target, *, memory_limit: str, allow_remote: bool, write_footer: bool,
                   relay_port: int = DEFAULT_SERVE_PORT) -> None:
        rr = self._rr
        bp = self.blueprint
        if sink == "memory":
            self.memory = self.rec.memory_recording()
            self.rec.send_blueprint(bp)
        elif sink == "save":
            if target is None:
                raise ConfigError(None, "rerun save", "an .rrd file path to save into")
            path = Path(target)
            if path.parent and not path.parent.exists():
                raise ConfigError(path, "rerun save", "a path inside an existing directory", str(path.parent))
            self.rec.set_sinks(rr.FileSink(str(path), write_footer=write_footer))
            self.rec.send_blueprint(bp)
            self.uri = str(path)
        elif sink == "connect":
            url = str(target) if target else DEFAULT_CONNECT_URL
            if not url.startswith(("rerun://", "rerun+http://", "rerun+https://")):
                raise ConfigError(None, "rerun connect", "a viewer URL rerun+http://HOST:PORT/relay", url)
            self.rec.set_sinks(rr.GrpcSink(url))
            self.rec.send_blueprint(bp)
            self.uri = url
        elif sink == "serve":
            host, port = parse_serve_address(None if target is None else str(target))
            if not _is_loopback(host) and not allow_remote:
                raise ConfigError(None, "rerun serve address",
                                  "a loopback address (127.0.0.1, ::1) unless remote viewing is allowed", host)
            self._start_relay(host, port, memory_limit)
            log.info("rerun: serving on %s (viewers: rerun %s)", f"{host}:{port}", self.uri)
        elif sink == "web":
            host, web_port = parse_serve_address(None if target is None else str(target), DEFAULT_WEB_PORT,
                                                 field="rerun web address", allow_zero=True)
            if not _is_loopback(host) and not allow_remote:
                raise ConfigError(None, "rerun web address",
                                  "a loopback address (127.0.0.1, ::1) unless remote viewing is allowed", host)
            relay_port = int(relay_port)
            if not 0 <= relay_port <= 65535:
                raise ConfigError(None, "rerun relay port", "a port in 0..65535 (0: any free port)", relay_port)
            relay_port = relay_port or _free_port(host)
            web_port = web_port or _free_port(host)
            if web_port == relay_port:
                raise ConfigError(None, "rerun web address", "a web port other than the relay's port",
                                  f"both {web_port}")
            _check_port_free(host, web_port)
            self._start_relay(host, relay_port, memory_limit)
            # The browser connects to the relay itself: give it an address it can reach.
            from urllib.parse import urlsplit
            browser_relay = f"rerun+http://{_url_host(host)}:{relay_port}{urlsplit(self.uri).path or '/relay'}"
            try:
                # Serves the viewer's HTML/JS/Wasm (shipped in the wheel) until the process exits.
                rr.serve_web_viewer(bind_ip=host, web_port=web_port, open_browser=False, connect_to=browser_relay)
            except RuntimeError as e:
                self.rec.disconnect()
                raise ConfigError(None, "rerun web address", "a free port to serve the web viewer on",
                                  f"{host}:{web_port}: {e}") from None
            self.web_url = web_viewer_url(host, web_port, browser_relay)
            log.info("rerun: web viewer on %s (relay %s)", self.web_url, self.uri)
        elif sink == "spawn":
            port = int(target) if target else DEFAULT_SERVE_PORT
            self.rec.spawn(port=port, default_blueprint=bp)
            self.uri = f"rerun+http://127.0.0.1:{port}/relay"

    def _start_relay(self, host: str, port: int, memory_limit: str) -> None:
        """Host the gRPC relay (``serve``, ``web``) as the recording's sink and send it the blueprint."""
        _check_port_free(host, port)
        rr = self._rr
        # rerun-sdk 0.47 renamed GrpcServerSink to RelayServerSink (the old name is a deprecated alias)
        sink_type = rr.RelayServerSink if hasattr(rr, "RelayServerSink") else rr.GrpcServerSink
        server = sink_type(bind_ip=host, port=port, server_memory_limit=memory_limit)
        self.rec.set_sinks(server)
        self.rec.send_blueprint(self.blueprint)
        self.uri = server.uri

    def _log_static(self) -> None:
        rr = self._rr
        rec = self.rec
        rec.log(WORLD, rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        kp = [rr.AnnotationInfo(id=i, label=n) for i, n in enumerate(JOINTS)]
        rec.log(WORLD, rr.AnnotationContext([
            rr.ClassDescription(info=rr.AnnotationInfo(id=CLASS_ESTIMATE, label="estimate", color=ESTIMATE_BONE_COLOR),
                                keypoint_annotations=kp, keypoint_connections=BONES),
            rr.ClassDescription(info=rr.AnnotationInfo(id=CLASS_SILHOUETTE, label="silhouette",
                                                       color=SILHOUETTE_COLOR)),
            rr.ClassDescription(info=rr.AnnotationInfo(id=CLASS_GROUND_TRUTH, label="ground truth",
                                                       color=GROUND_TRUTH_COLOR),
                                keypoint_annotations=kp, keypoint_connections=BONES),
        ]), static=True)
        for name, cam in zip(self.camera_names, self.display_cameras):
            path = f"{CAMERAS}/{name}"
            rec.log(path, rr.Transform3D(translation=cam.t, mat3x3=cam.R,
                                         relation=rr.TransformRelation.ChildFromParent), static=True)
            rec.log(path, rr.Pinhole(image_from_camera=cam.K, resolution=[cam.width, cam.height],
                                     camera_xyz=rr.ViewCoordinates.RDF, image_plane_distance=0.4), static=True)
        rec.log("/metrics/fitness", rr.SeriesLines(names="fitness (0 best)"), static=True)
        rec.log("/metrics/fps", rr.SeriesLines(names="pose rate (Hz)"), static=True)
        rec.log("/metrics/viewer_dropped", rr.SeriesLines(names="viewer drops"), static=True)
        rec.log("/timing/latency_ms", rr.SeriesLines(names="end-to-end latency"), static=True)
        if self.show_swarm:
            rec.log("/optimizer/gbest", rr.SeriesLines(names="gbest fitness"), static=True)
        self._known_series = set()

    # ------------------------------------------------------------------ producer side
    def submit(self, est: PoseEstimate, observations: ObservationSet | Sequence[Observation] | None = None,
               images: Sequence[np.ndarray | None] | None = None, frameset: FrameSet | None = None,
               swarm: np.ndarray | None = None, ground_truth=None, *, latency_ms: float | None = None,
               t_capture: float | None = None) -> bool:
        """Queue one estimate for logging; never blocks. Returns False when it was dropped.

        ``images`` (BGR, calibrated size; default ``frameset.images``) and the observations' silhouettes
        are downscaled/copied here only for the estimates whose camera views are due (every
        ``image_every``-th accepted one), so the caller may reuse its buffers afterwards.
        ``latency_ms`` defaults to now minus the oldest valid capture time of ``frameset``;
        ``t_capture`` (wall-clock seconds, the ``capture_time`` timeline) to that capture time.
        """
        now = time.monotonic()
        with self._lock:
            self.submitted += 1
            self._submit_times.append(now)
            if self._closed or self._q.full():
                self.dropped += 1
                return False
            views_due = self.accepted % self.image_every == 0
            self.accepted += 1
            st = self._submit_times
            fps = (len(st) - 1) / (st[-1] - st[0]) if len(st) >= 2 and st[-1] > st[0] else None
        try:
            item = self._make_item(est, observations, images, frameset, swarm, ground_truth, latency_ms,
                                   t_capture, now, fps, views_due)
            self._q.put_nowait(item)
        except queue.Full:
            with self._lock:
                self.accepted -= 1
                self.dropped += 1
            return False
        except Exception:   # a malformed estimate must not raise into the tracker's thread
            with self._lock:
                self.accepted -= 1
                self.dropped += 1
                self.errors += 1
                first = self.errors == 1
            if first:
                log.exception("rerun viewer: could not prepare frame %s for logging (dropped; further errors "
                              "are only counted)", getattr(est, "frame", "?"))
            return False
        return True

    def _make_item(self, est, observations, images, frameset, swarm, ground_truth, latency_ms, t_capture,
                   now, fps, views_due) -> _Item:
        import cv2

        if frameset is not None:
            ts = [t for t, v in zip(frameset.t_capture, frameset.valid) if v and math.isfinite(t)]
            if ts:
                if t_capture is None:
                    t_capture = min(ts)
                if latency_ms is None:
                    latency_ms = (time.time() - min(ts)) * 1000.0
            if images is None:
                images = frameset.images
        obs = observations.observations if isinstance(observations, ObservationSet) else observations
        est_copy = PoseEstimate(frame=int(est.frame), state=np.array(est.state, dtype=np.float64).reshape(-1),
                                joints=np.array(est.joints, dtype=np.float64).reshape(NJOINT, 3),
                                fitness=math.nan if est.fitness is None else float(est.fitness),
                                camera_fitness=list(est.camera_fitness), camera_overlap=list(est.camera_overlap),
                                tracking_state=str(est.tracking_state), body=est.body, iterations=est.iterations,
                                particles=est.particles, gbest_history=list(est.gbest_history),
                                timings=dict(est.timings))
        imgs = sils = dists = None
        if views_due and self.cameras:
            if images is not None and self.log_images:
                imgs = []
                for cam, img in zip(self.display_cameras, images):
                    if img is None:
                        imgs.append(None)
                    elif img.shape[1] == cam.width and img.shape[0] == cam.height:
                        imgs.append(np.array(img))
                    else:
                        imgs.append(cv2.resize(img, (cam.width, cam.height), interpolation=cv2.INTER_AREA))
            if obs is not None:
                sils = [None if (o is None or not o.valid) else np.array(o.silhouette) for o in obs]
                if self.show_inputs:
                    dists = [None if (o is None or not o.valid) else np.array(o.distance) for o in obs]
        sw = None
        if self.show_swarm and swarm is not None:
            sw = np.array(swarm, dtype=np.float64)
            if sw.ndim != 2 or sw.shape[1] not in (3, NDOF):
                raise ValueError(f"swarm: expected (n, {NDOF}) particle states or (n, 3) positions, got {sw.shape}")
        gt = None
        if ground_truth is not None:
            if isinstance(ground_truth, dict):
                gt = np.array([ground_truth[n] for n in JOINTS], dtype=np.float64)
            else:
                gt = np.array(ground_truth, dtype=np.float64).reshape(NJOINT, 3)
        return _Item(est=est_copy, t_submit=now, fps=fps, latency_ms=latency_ms, t_capture=t_capture,
                     images=imgs, silhouettes=sils, distances=dists, swarm=sw, ground_truth=gt,
                     views_due=views_due)

    def swarm_due(self) -> bool:
        """Whether the next :meth:`submit` samples the swarm (``show_swarm``, every ``swarm_every``-th
        accepted estimate, and room in the queue): callers read the particles only then."""
        return self.show_swarm and not self._closed and not self._q.full() \
            and self.accepted % self.swarm_every == 0

    def pause(self) -> None:
        """Stop logging (the queue keeps filling, then drops) until :meth:`resume`."""
        self._running.clear()

    def resume(self) -> None:
        self._running.set()

    @property
    def pending(self) -> int:
        return self._q.qsize()

    # ------------------------------------------------------------------ logging thread
    def _loop(self) -> None:
        _name_native_thread("rerun-viewer")
        while True:
            item = self._q.get()
            self._running.wait()
            if item is _STOP:
                break
            try:
                self._log_item(item)
                self.logged += 1
            except Exception:      # one bad estimate must not kill the viewer thread
                self.errors += 1
                log.exception("rerun viewer: logging frame %s failed", getattr(item.est, "frame", "?"))

    def _series(self, path: str, name: str) -> None:
        if path not in self._known_series:
            self.rec.log(path, self._rr.SeriesLines(names=name), static=True)
            self._known_series.add(path)

    def _log_item(self, it: _Item) -> None:
        rr = self._rr
        rec = self.rec
        est = it.est
        rec.set_time("frame", sequence=int(est.frame))
        if it.t_capture is not None and math.isfinite(it.t_capture):
            rec.set_time("capture_time", timestamp=float(it.t_capture))
        color = fitness_color(est.fitness, *self.fitness_range)

        # 3D skeleton (bones come from the annotation context) and cones
        J = np.asarray(est.joints, dtype=np.float32)
        rec.log(f"{WORLD}/estimate/joints", rr.Points3D(J, class_ids=CLASS_ESTIMATE, keypoint_ids=np.arange(NJOINT),
                                                        radii=0.025, colors=color, show_labels=False))
        state_ok = np.all(np.isfinite(est.state))
        fk = forward_kinematics(est.state, self.body) if state_ok else None
        if fk is not None:
            v, nrm, tri = cone_mesh(fk.A, fk.B, fk.radii)
            rec.log(f"{WORLD}/estimate/body", rr.Mesh3D(vertex_positions=v, vertex_normals=nrm, triangle_indices=tri,
                                                        albedo_factor=fitness_color(est.fitness, *self.fitness_range,
                                                                                    alpha=150)))
        if it.ground_truth is not None:
            rec.log(f"{WORLD}/ground_truth/joints",
                    rr.Points3D(it.ground_truth.astype(np.float32), class_ids=CLASS_GROUND_TRUTH,
                                keypoint_ids=np.arange(NJOINT), radii=0.02, show_labels=False))

        # camera views
        if it.views_due and self.cameras:
            self._log_camera_views(it, fk, color)

        # optimizer
        if self.show_swarm:
            if it.swarm is not None:
                rec.log(f"{WORLD}/optimizer/swarm", self._swarm_archetype(it.swarm))
            hist = np.asarray(est.gbest_history, dtype=np.float64)
            if hist.size:
                n = hist.size
                rec.send_columns("/optimizer/gbest",
                                 indexes=[rr.TimeColumn("frame", sequence=np.full(n, int(est.frame))),
                                          rr.TimeColumn("pso_iteration",
                                                        sequence=np.arange(self._pso_counter, self._pso_counter + n))],
                                 columns=rr.Scalars.columns(scalars=hist))
                self._pso_counter += n

        # time series
        if math.isfinite(est.fitness):
            rec.log("/metrics/fitness", rr.Scalars(est.fitness))
        for i, ov in enumerate(est.camera_overlap):
            if ov is not None and math.isfinite(ov):
                name = _entity_name(self.camera_labels[i]) if i < len(self.camera_labels) else f"cam{i}"
                self._series(f"/metrics/overlap/{name}", f"overlap {name}")
                rec.log(f"/metrics/overlap/{name}", rr.Scalars(float(ov)))
        if it.fps is not None:
            rec.log("/metrics/fps", rr.Scalars(it.fps))
        for stage, ms in est.timings.items():
            if ms is not None and math.isfinite(ms):
                p = f"/timing/{_entity_name(stage)}"
                self._series(p, f"{stage} ms")
                rec.log(p, rr.Scalars(float(ms)))
        if it.latency_ms is not None and math.isfinite(it.latency_ms):
            rec.log("/timing/latency_ms", rr.Scalars(float(it.latency_ms)))
        dropped = self.dropped
        rec.log("/metrics/viewer_dropped", rr.Scalars(float(dropped)))

        # text log: tracking state changes, drops (at most once a second)
        if est.tracking_state != self._prev_state:
            level = {"lost": rr.TextLogLevel.WARN, "tracking": rr.TextLogLevel.INFO}.get(est.tracking_state,
                                                                                       rr.TextLogLevel.DEBUG)
            prev = self._prev_state or "start"
            rec.log("/log/tracking", rr.TextLog(f"frame {est.frame}: {prev} -> {est.tracking_state} "
                                                f"(fitness {est.fitness:.3f})", level=level))
            self._prev_state = est.tracking_state
        now = time.monotonic()
        if dropped > self._reported_drops and now - self._last_drop_report > 1.0:
            rec.log("/log/tracking", rr.TextLog(f"viewer dropped {dropped - self._reported_drops} estimates "
                                                f"(queue full; {dropped} in all)", level=rr.TextLogLevel.WARN))
            self._reported_drops = dropped
            self._last_drop_report = now

    def _swarm_archetype(self, swarm: np.ndarray):
        """The particles: each state's skeleton (FK, one line per bone), or points for bare positions."""
        rr = self._rr
        if swarm.shape[1] == 3:
            return rr.Points3D(swarm.astype(np.float32), radii=rr.Radius.ui_points(2.0), colors=SWARM_COLOR)
        bones = np.asarray(BONES)
        ok = np.all(np.isfinite(swarm), axis=1)
        strips = [forward_kinematics(x, self.body).joints[bones] for x in swarm[ok]]     # (bones, 2, 3) each
        strips = np.concatenate(strips).astype(np.float32) if strips else np.zeros((0, 2, 3), np.float32)
        return rr.LineStrips3D(strips, radii=rr.Radius.ui_points(1.0), colors=SWARM_COLOR)

    def _log_camera_views(self, it: _Item, fk, color) -> None:
        import cv2

        rr = self._rr
        rec = self.rec
        J = np.asarray(it.est.joints, dtype=np.float64)
        for c, cam in enumerate(self.display_cameras):
            name = self.camera_names[c]
            base = f"{CAMERAS}/{name}/image"
            if it.images is not None and c < len(it.images) and it.images[c] is not None:
                img = it.images[c]
                im = rr.Image(img, color_model="BGR") if img.ndim == 3 else rr.Image(img, color_model="L")
                rec.log(base, im.compress(jpeg_quality=self.jpeg_quality) if self.jpeg_quality else im)
            if it.silhouettes is not None and c < len(it.silhouettes) and it.silhouettes[c] is not None:
                s = it.silhouettes[c]
                if s.shape[:2] != (cam.height, cam.width):
                    s = cv2.resize(s, (cam.width, cam.height), interpolation=cv2.INTER_NEAREST)
                seg = np.where(s > 0, CLASS_SILHOUETTE, 0).astype(np.uint8)
                rec.log(f"{base}/silhouette", rr.SegmentationImage(seg, opacity=0.45, draw_order=1.0))
            if it.distances is not None and c < len(it.distances) and it.distances[c] is not None:
                rec.log(f"/inputs/{name}/distance", rr.DepthImage(it.distances[c].astype(np.float32), meter=1.0,
                                                                      colormap="turbo"))
                if it.silhouettes is not None and it.silhouettes[c] is not None:
                    rec.log(f"/inputs/{name}/silhouette",
                            rr.Image((it.silhouettes[c] > 0).astype(np.uint8) * 255, color_model="L"))
            # projected model: cone outlines and the skeleton
            if fk is not None:
                rings, gens = cone_outlines(fk.A, fk.B, fk.radii, cam.center)
                # The generators resampled to the rings' point count: one (K, n+1, 2) array is a single
                # fast numpy conversion in rerun (a list of strips is converted strip by strip).
                tt = np.linspace(0.0, 1.0, rings.shape[2])[None, None, :, None]
                gens = gens[:, :, :1, :] + tt * (gens[:, :, 1:, :] - gens[:, :, :1, :])
                poly = np.concatenate([rings, gens], axis=1).reshape(-1, rings.shape[2], 3)
                uv, z = cam.project(poly, return_depth=True)
                keep = np.all(z > 0.05, axis=1) & np.all(np.isfinite(uv), axis=(1, 2))
                strips = np.ascontiguousarray(uv[keep], dtype=np.float32)
                rec.log(f"{base}/model", rr.LineStrips2D(strips, colors=color, radii=rr.Radius.ui_points(1.2),
                                                         draw_order=2.0))
            juv, jz = cam.project(J, return_depth=True)
            vis = np.isfinite(juv).all(axis=1) & (jz > 0.05)
            rec.log(f"{base}/skeleton", rr.Points2D(juv[vis].astype(np.float32), class_ids=CLASS_ESTIMATE,
                                                    keypoint_ids=np.flatnonzero(vis),
                                                    radii=rr.Radius.ui_points(3.0), colors=color, draw_order=3.0,
                                                    show_labels=False))

    # ------------------------------------------------------------------ shutdown
    def flush(self, timeout: float = 10.0) -> bool:
        """Wait until everything submitted so far is logged, then flush the sink; False on timeout."""
        deadline = time.monotonic() + timeout
        while self._q.qsize() and self._thread.is_alive() and time.monotonic() < deadline:
            time.sleep(0.02)
        try:
            self.rec.flush(timeout_sec=max(0.5, deadline - time.monotonic()))
        except Exception as e:
            log.warning("rerun viewer: flush failed: %s", e)
            return False
        return not self._q.qsize()

    def close(self, timeout: float = 10.0) -> None:
        """Log what is queued, stop the thread and flush the sink (idempotent)."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
        self._running.set()
        deadline = time.monotonic() + timeout
        while True:
            try:
                self._q.put(_STOP, timeout=0.1)
                break
            except queue.Full:
                if time.monotonic() > deadline or not self._thread.is_alive():
                    break
        self._thread.join(max(0.0, deadline - time.monotonic()))
        if self._thread.is_alive():
            log.warning("rerun viewer thread still busy after %.1f s; %d estimates not logged", timeout,
                        self._q.qsize())
        try:
            self.rec.flush(timeout_sec=max(1.0, deadline - time.monotonic()))
        except Exception as e:       # e.g. the gRPC server thread is gone: nothing left to save
            log.warning("rerun viewer: flush failed: %s", e)
        if self.sink != "memory":
            # Closes the file (writing its footer), the gRPC connection or the hosted server.
            self.rec.disconnect()

    def __enter__(self) -> "RerunViewer":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def stats(self) -> dict[str, int]:
        return {"submitted": self.submitted, "accepted": self.accepted, "dropped": self.dropped,
                "logged": self.logged, "errors": self.errors, "pending": self.pending}


def _name_native_thread(name: str) -> None:
    """Give the calling thread its name in the OS too (``top -H``, /proc/PID/task/TID/comm); Linux only."""
    if not sys.platform.startswith("linux"):
        return
    try:
        import ctypes

        ctypes.CDLL(None).prctl(15, name.encode()[:15], 0, 0, 0)      # PR_SET_NAME
    except (OSError, AttributeError):
        pass


def _entity_name(s: str) -> str:
    """A timing key as one entity path part (no slashes or spaces)."""
    return "".join(ch if ch.isalnum() or ch in "_-." else "_" for ch in str(s)) or "_"


# ============================================================================ CLI helpers
_MODES_ARGS = {"spawn": (0, 1), "connect": (0, 1), "save": (1, 1), "serve": (0, 1), "web": (0, 1)}


class _RerunAction(argparse.Action):
    """``--rerun MODE [ARG]`` or ``--rerun MODE=ARG``; validates the argument count per mode."""

    def __call__(self, parser, namespace, values, option_string=None):
        vals = list(values)
        if len(vals) == 1 and "=" in vals[0]:
            vals = vals[0].split("=", 1)
        mode, rest = vals[0], vals[1:]
        if mode not in _MODES_ARGS:
            parser.error(f"{option_string}: mode must be one of {', '.join(_MODES_ARGS)}, got {mode!r}")
        lo, hi = _MODES_ARGS[mode]
        if not lo <= len(rest) <= hi:
            what = {"save": "exactly one FILE.rrd", "connect": "at most one viewer URL",
                    "serve": "at most one [HOST:]PORT", "web": "at most one [HOST:]PORT",
                    "spawn": "at most one PORT"}[mode]
            parser.error(f"{option_string} {mode} takes {what}, got {rest} (put {option_string} after the "
                         f"positional arguments, or write {option_string} {mode}=ARG)")
        setattr(namespace, self.dest, (mode, rest[0] if rest else None))


def add_rerun_argument(parser: argparse.ArgumentParser, *, allow_remote: bool = True) -> None:
    """Add ``--rerun spawn|connect [URL]|save FILE.rrd|serve [[HOST:]PORT]|web [[HOST:]PORT]`` (and
    ``--rerun-swarm``, ``--rerun-relay-port``, ``--rerun-allow-remote``)."""
    parser.add_argument("--rerun", nargs="+", action=_RerunAction, default=None, metavar="MODE",
                        help="log live to rerun: 'spawn' (local viewer), 'connect [URL]' (default "
                             f"{DEFAULT_CONNECT_URL}), 'save FILE.rrd', 'serve [[HOST:]PORT]' (default "
                             "127.0.0.1:9876; viewers run: rerun rerun+http://HOST:PORT/relay), 'web [[HOST:]PORT]' "
                             f"(the web viewer on 127.0.0.1:{DEFAULT_WEB_PORT} and its relay on "
                             f"--rerun-relay-port; open the printed URL in a browser)")
    parser.add_argument("--rerun-relay-port", type=int, default=DEFAULT_SERVE_PORT, metavar="PORT",
                        help=f"--rerun web: the gRPC port the browser streams from (default {DEFAULT_SERVE_PORT}; "
                             "0: any free port)")
    if allow_remote:
        parser.add_argument("--rerun-allow-remote", action="store_true",
                            help="--rerun serve/web: allow binding an address other than loopback")
    parser.add_argument("--rerun-linger", type=float, default=0.0, metavar="S",
                        help="--rerun serve/web: keep serving S seconds after the stream ends (Ctrl-C ends it "
                             "sooner), so a browser opened late still sees the whole run")
    parser.add_argument("--rerun-swarm", action="store_true",
                        help="with --rerun: also log the PSO swarm and gbest per iteration")


def viewer_from_args(args: argparse.Namespace, cameras: Sequence[Camera] | None, body: BodyDims,
                     **kwargs: Any) -> RerunViewer | None:
    """The viewer ``--rerun`` asks for (None without ``--rerun``); ``kwargs`` go to :class:`RerunViewer`."""
    spec = getattr(args, "rerun", None)
    if not spec:
        return None
    mode, target = spec
    kwargs.setdefault("show_swarm", bool(getattr(args, "rerun_swarm", False)))
    kwargs.setdefault("allow_remote", bool(getattr(args, "rerun_allow_remote", False)))
    if mode == "web":
        kwargs.setdefault("relay_port", int(getattr(args, "rerun_relay_port", DEFAULT_SERVE_PORT)))
    v = RerunViewer(cameras, body, sink=mode, target=target, **kwargs)
    announce(v)
    return v


def announce(viewer: RerunViewer, out=None) -> None:
    """Print where to watch: the browser URL of a ``web`` sink, the relay of a ``serve`` sink."""
    import sys

    out = out or sys.stdout
    if viewer.web_url:
        print(f"rerun web viewer: open {viewer.web_url}", file=out, flush=True)
    elif viewer.sink == "serve" and viewer.uri:
        print(f"rerun: serving; viewers run: rerun {viewer.uri}", file=out, flush=True)


def viewer_from_config(rcfg, cameras: Sequence[Camera] | None, body: BodyDims, **kwargs: Any) -> RerunViewer | None:
    """The viewer a :class:`trackerd.config.RerunConfig` describes (None for mode ``off``)."""
    mode = getattr(rcfg, "mode", "off")
    if mode == "off":
        return None
    host = rcfg.bind if ":" not in rcfg.bind else f"[{rcfg.bind}]"
    target = {"save": rcfg.path, "connect": rcfg.address, "serve": f"{host}:{rcfg.port}",
              "web": f"{host}:{rcfg.web_port}", "spawn": None}.get(mode)
    if mode == "web":
        kwargs.setdefault("relay_port", rcfg.port)
    kwargs.setdefault("memory_limit", rcfg.memory_limit)
    kwargs.setdefault("allow_remote", rcfg.allow_remote)
    kwargs.setdefault("image_every", rcfg.image_every)
    kwargs.setdefault("log_images", rcfg.images)
    v = RerunViewer(cameras, body, sink=mode, target=target, **kwargs)
    announce(v)
    return v
