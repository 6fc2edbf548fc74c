"""Host orchestration of one swarm on one Warp device: buffers, the frame's launch sequence, and
its capture as one graph (CUDA graph on GPUs, Warp's CPU graph on the CPU device where available).

Per frame only the observation maps go in (into fixed staging buffers, pinned on CUDA) and the
best pose comes out (into a fixed staging buffer); everything between is one ``capture_launch``.
The kernels are in trackerd/kernels (one module per PSO phase); this module never computes
anything itself. Every Warp call names its device and stream explicitly (the default device and
stream are process-global in Warp, and several evaluation threads may share the process).
"""
from __future__ import annotations

import logging
import threading
from dataclasses import dataclass

import numpy as np
import warp as wp

from trackerd.model.body import DOF_LOWER, DOF_UPPER, NDOF, NSEG, BodyDims, neutral_pose
from trackerd.model.camera import Camera
from trackerd.errors import DeviceError
from trackerd.track.config import INNER_CONES, TrackerConfig, cooperative_masks, prior_weights
from trackerd.warp_setup import init_warp
from trackerd.track.kernels import fitness as kfit
from trackerd.track.kernels import output as kout
from trackerd.track.kernels import project as kproj
from trackerd.track.kernels import swarm as kswarm

log = logging.getLogger(__name__)

_LOAD_LOCK = threading.Lock()
_LOADED: set[str] = set()
KERNEL_MODULES = (kproj, kfit, kswarm, kout)


def resolve_device(name: str):
    """The Warp device for ``name`` ("cpu", "cuda", "cuda:N"); DeviceError if it is not there."""
    init_warp()
    try:
        dev = wp.get_device(name)
    except Exception as e:  # warp raises RuntimeError/ValueError for unknown devices
        cuda = [d.alias for d in wp.get_cuda_devices()] if wp.is_cuda_available() else []
        raise DeviceError(f"compute device {name!r} is not available (CUDA devices here: {cuda or 'none'}): {e}") from None
    return dev


_DEVICE_LOCKS: dict[str, threading.Lock] = {}


def device_lock(name: str) -> threading.Lock:
    """The lock that threads launching Warp kernels on the CPU device ``name`` take turns with (the
    CPU device's tile kernels and graph replays crash when two threads launch at once; CUDA devices
    need none: their streams order the work). One lock per device name, for the whole process."""
    with _LOAD_LOCK:
        return _DEVICE_LOCKS.setdefault(str(name), threading.Lock())


def load_kernels(device) -> None:
    """Compile/load every kernel module for ``device`` (before any capture, before worker threads)."""
    key = str(device)
    with _LOAD_LOCK:
        if key in _LOADED:
            return
        for m in KERNEL_MODULES:
            wp.load_module(m, device=device)
        _LOADED.add(key)


MIN_DEPTH = 0.05   # m: a cone with a corner closer than this to a camera's plane is not drawn there


def group_cut(share: float, particles: int) -> int:
    """The first particle of the cooperative schedule's second group: ``share`` of the swarm in the
    first, at least one particle in each; NOCUT (one group) where the swarm has fewer than two."""
    if particles < 2:
        return int(kswarm.NOCUT)
    return int(min(max(round(float(share) * particles), 1), particles - 1))


@dataclass(frozen=True)
class Sampling:
    """The spreads a swarm samples with (each (26,)): re-diversification sd, initial velocity sd,
    velocity clamp, and the gain of the constant-velocity prediction."""

    sigma: np.ndarray
    sigma_v: np.ndarray
    vmax: np.ndarray
    motion: np.ndarray

    @classmethod
    def of(cls, cfg: TrackerConfig) -> "Sampling":
        """The tracker's: sigma from the groups' speeds and the frame rate (TrackerConfig.sigma)."""
        a = cfg.advanced
        sigma = cfg.sigma()
        motion = np.full(NDOF, a.joint_motion_gain)
        motion[:3] = a.motion_gain
        return cls(sigma, a.velocity_init * sigma, a.velocity_clamp * sigma, motion)


@dataclass
class FrameResult:
    state: np.ndarray
    fitness: float
    camera_fitness: np.ndarray
    camera_iou: np.ndarray
    history: np.ndarray       # gbest fitness after each iteration
    joints: np.ndarray | None = None   # (16, 3) the pose's joints (device observation path; else None)
    valid: np.ndarray | None = None    # (C,) the cameras' validity computed on the device (same path)


class SwarmEngine:
    """One particle swarm over one rig of cameras on one device."""

    def __init__(self, cameras: list[Camera], body: BodyDims, config: TrackerConfig | None = None, *,
                 device: str = "cpu", seed: int | None = None, sampling: Sampling | None = None,
                 use_graph: bool = True, block_dim: int | None = None):
        """A swarm of ``config.particles`` running ``config.iterations`` per frame with
        ``config.advanced``'s constants (``sampling``: spreads other than the tracker's own, e.g. the
        automatic start's); ``seed``: the random streams' (``config.seed`` by default); ``use_graph``
        False launches the kernels one by one (tests compare both)."""
        cfg = config or TrackerConfig()
        sizes = {(c.width, c.height) for c in cameras}
        if len(sizes) != 1:
            raise ValueError(f"all cameras must share the tracking resolution, got {sorted(sizes)}")
        self.cameras = cameras
        self.width, self.height = sizes.pop()
        self.config = cfg
        self.P, self.K, self.C = int(cfg.particles), int(cfg.iterations), len(cameras)
        self.device = resolve_device(device)
        self.is_cuda = self.device.is_cuda
        self.stream = wp.Stream(self.device) if self.is_cuda else None
        self.block_dim = block_dim or (32 if self.is_cuda else 1)
        self.gb_block = 256 if self.is_cuda else 1
        load_kernels(self.device)
        self._alloc(body, cfg.seed if seed is None else seed, sampling or Sampling.of(cfg))
        self.graph = None
        self.use_graph = bool(use_graph)
        self._maps_slots: list = []          # DeviceMaps slots with a captured graph each
        self._maps_graphs: list = []
        self._maps = None                    # the device maps the next run_frame takes (None: staging)
        if use_graph:
            self._capture()

    # ------------------------------------------------------------------ buffers
    def _alloc(self, body: BodyDims, seed: int, sampling: Sampling) -> None:
        d, P, C, H, W = self.device, self.P, self.C, self.height, self.width
        f32 = np.float32
        arr = lambda a, dt=float: wp.array(np.asarray(a, dtype=f32) if dt is float else a, dtype=dt, device=d)
        pinned = self.is_cuda
        a = self.config.advanced
        self.body_rows = np.tile(body.as_vector(), (P, 1)).astype(np.float32)   # one row per particle
        self.body = arr(self.body_rows)
        self.lo = arr(DOF_LOWER)
        self.hi = arr(DOF_UPPER)
        self.sigma = arr(sampling.sigma)
        self.sigma_v = arr(sampling.sigma_v)
        self.vmax = arr(sampling.vmax)
        # the configured spreads; sigma, sigma_v and vmax above are the ones in force (adapt_spread)
        self.sigma0 = arr(sampling.sigma)
        self.sigma_v0 = arr(sampling.sigma_v)
        self.vmax0 = arr(sampling.vmax)
        self.motion = arr(sampling.motion)
        self.rest = arr(neutral_pose(body))
        self.prior_w = arr(prior_weights(a.pose_prior))
        # the DOF masks: one row per particle group (mask_row: the particles from ``cut`` on search
        # row 1); the flat schedule, or a swarm too small to split, searches one row
        self.cut = int(kswarm.NOCUT)
        rows = np.ones((1, NDOF))
        if self.config.schedule == "cooperative":
            masks = cooperative_masks(a.cooperative_groups)
            self.cut = group_cut(a.cooperative_share, P)
            rows = masks if self.cut != int(kswarm.NOCUT) else masks.max(axis=0, keepdims=True)
        self.masks = wp.array(rows.astype(f32), dtype=float, device=d)
        self.cam_R = wp.array(np.stack([c.R for c in self.cameras]).astype(f32), dtype=wp.mat33, device=d)
        self.cam_t = wp.array(np.stack([c.t for c in self.cameras]).astype(f32), dtype=wp.vec3, device=d)
        self.cam_K = wp.array(np.stack([c.K for c in self.cameras]).astype(f32), dtype=wp.mat33, device=d)
        self.cam_dist = wp.array(np.stack([c.dist for c in self.cameras]).astype(f32), dtype=float, device=d)
        self.cam_center = wp.array(np.stack([c.center for c in self.cameras]).astype(f32), dtype=wp.vec3, device=d)
        # observations: device maps and their host staging buffers
        self.sil = wp.zeros((C, H, W), dtype=wp.uint8, device=d)
        self.dist = wp.zeros((C, H, W), dtype=float, device=d)
        self.cam_valid = wp.zeros(C, dtype=wp.int32, device=d)
        self.h_sil = wp.zeros((C, H, W), dtype=wp.uint8, device="cpu", pinned=pinned)
        self.h_dist = wp.zeros((C, H, W), dtype=float, device="cpu", pinned=pinned)
        self.h_valid = wp.zeros(C, dtype=wp.int32, device="cpu", pinned=pinned)
        self.pref = wp.zeros((C, H, W + 1), dtype=wp.int32, device=d)
        # the appearance term's colour images and cone models: models[s][3] 1: cone s has a colour
        # (none until set_appearance)
        self.use_appearance = a.appearance > 0
        ci = (C, H, W, 3) if self.use_appearance else (C, 1, 1, 3)
        self.image = wp.zeros(ci, dtype=wp.uint8, device=d)
        self.h_image = wp.zeros(ci, dtype=wp.uint8, device="cpu", pinned=pinned)
        self.models = wp.zeros(NSEG, dtype=wp.vec4, device=d)
        # the body fit's window (trackerd.track.bodyfit): the observations of the frames it scores,
        # kept on the device (keep_observations / load_kept), so a fit step uploads nothing;
        # kept_slots: advanced.body_fit_window with the body fit on, else 0
        k = int(a.body_fit_window) if a.body_fit_rounds > 0 else 0
        self.kept_slots = k
        self.kept_sil = wp.zeros((k * C, H, W), dtype=wp.uint8, device=d)     # slot-major: slot k is rows kC..
        self.kept_dist = wp.zeros((k * C, H, W), dtype=float, device=d)
        self.kept_valid = wp.zeros(k * C, dtype=wp.int32, device=d)
        self.kept_image = wp.zeros((k * C,) + ci[1:], dtype=wp.uint8, device=d)
        self.x_hold = wp.zeros((P, NDOF), dtype=float, device=d)   # the swarm, kept while given states are scored
        self.sil_area = wp.zeros(C, dtype=wp.int32, device=d)
        self.chunk_sum = wp.zeros((C, H, kfit.PREFIX_CHUNKS), dtype=wp.int32, device=d)
        # swarm
        self.rng = wp.zeros(P, dtype=wp.uint32, device=d)
        self.x = wp.zeros((P, NDOF), dtype=float, device=d)
        self.v = wp.zeros((P, NDOF), dtype=float, device=d)
        self.pbest = wp.zeros((P, NDOF), dtype=float, device=d)
        self.pbest_f = wp.zeros(P, dtype=float, device=d)
        self.handicap = wp.zeros(P, dtype=float, device=d)   # per particle, added to pbest_f (reset_forearms)
        self.fit = wp.zeros(P, dtype=float, device=d)
        self.r = wp.zeros((P, self.K * 2 * NDOF), dtype=float, device=d)
        self.cones_a = wp.zeros((P, NSEG), dtype=wp.vec3, device=d)
        self.cones_b = wp.zeros((P, NSEG), dtype=wp.vec3, device=d)
        self.joints = wp.zeros((P, 16), dtype=wp.vec3, device=d)
        self.quads = wp.zeros((P, C, NSEG, 4), dtype=wp.vec2, device=d)
        self.quad_ok = wp.zeros((P, C, NSEG), dtype=wp.int32, device=d)
        self.quad_y = wp.zeros((P, C, NSEG), dtype=wp.vec2, device=d)
        self.quad_x = wp.zeros((P, C, NSEG), dtype=wp.vec2, device=d)
        self.quad_z = wp.zeros((P, C, NSEG), dtype=wp.vec2, device=d)
        self.counts = wp.zeros((P, C, 3), dtype=wp.int32, device=d)
        self.cam_fit = wp.zeros((P, C), dtype=float, device=d)
        self.cam_iou = wp.zeros((P, C), dtype=float, device=d)
        self.pbest_cam_fit = wp.zeros((P, C), dtype=float, device=d)
        self.pbest_cam_iou = wp.zeros((P, C), dtype=float, device=d)
        self.best_key = wp.zeros(1, dtype=wp.uint64, device=d)
        self.group_key = wp.zeros(2, dtype=wp.uint64, device=d)   # the cooperative groups' bests
        self.history = wp.zeros(self.K, dtype=float, device=d)
        self.center_prev = wp.zeros(NDOF, dtype=float, device=d)
        self.center_prev2 = wp.zeros(NDOF, dtype=float, device=d)
        nout = NDOF + 1 + 2 * C
        self.out = wp.zeros(nout, dtype=float, device=d)
        self.h_out = wp.zeros(nout, dtype=float, device="cpu", pinned=pinned)
        self.h_history = wp.zeros(self.K, dtype=float, device="cpu", pinned=pinned)
        # the device observation path's frame tail (kernels/output.py): the best pose as one particle,
        # its joints and projection, the appearance model's samples
        self.best1 = wp.zeros((1, NDOF), dtype=float, device=d)
        self.best_ok = wp.zeros(1, dtype=wp.int32, device=d)
        self.cones_a1 = wp.zeros((1, NSEG), dtype=wp.vec3, device=d)
        self.cones_b1 = wp.zeros((1, NSEG), dtype=wp.vec3, device=d)
        self.joints1 = wp.zeros((1, 16), dtype=wp.vec3, device=d)
        self.quads1 = wp.zeros((1, C, NSEG, 4), dtype=wp.vec2, device=d)
        self.quad_ok1 = wp.zeros((1, C, NSEG), dtype=wp.int32, device=d)
        self.quad_y1 = wp.zeros((1, C, NSEG), dtype=wp.vec2, device=d)
        self.quad_x1 = wp.zeros((1, C, NSEG), dtype=wp.vec2, device=d)
        self.quad_z1 = wp.zeros((1, C, NSEG), dtype=wp.vec2, device=d)
        along = int(a.appearance_samples)
        self.sample_count = wp.zeros(NSEG, dtype=wp.int32, device=d)
        self.samples = wp.zeros((NSEG, C * along * 3), dtype=wp.vec3, device=d)
        self.model_samples = wp.zeros(NSEG, dtype=wp.int32, device=d)
        self.med_lo = wp.zeros((NSEG, 3), dtype=float, device=d)
        self.med_hi = wp.zeros((NSEG, 3), dtype=float, device=d)
        self.h_joints = wp.zeros((1, 16), dtype=wp.vec3, device="cpu", pinned=pinned)
        self.h_valid_out = wp.zeros(C, dtype=wp.int32, device="cpu", pinned=pinned)
        if self.is_cuda:
            # every allocation above, with its zero fill or upload, is queued on the device's current
            # stream, not on this engine's: without this wait a fill could land after the RNG seeding
            # below (seen with several processes sharing the GPU: every seed gave the same track)
            self.stream.wait_stream(self.device.stream)
        wp.launch(kswarm.seed_rng, dim=P, inputs=[int(seed), self.rng], device=d, stream=self.stream)

    # ----------------------------------------------------------- launch sequence
    def _launch(self, kernel, dim, inputs):
        wp.launch(kernel, dim=dim, inputs=inputs, device=self.device, stream=self.stream)

    def _upload_observations(self):
        """The staged maps (and colour images, with the appearance term) onto the device, and the
        silhouettes' prefix sums."""
        self._take_observations(self.h_sil, self.h_dist, self.h_valid, self.h_image)

    def _take_observations(self, sil, dist, valid, image) -> None:
        s = self.stream
        wp.copy(self.sil, sil, stream=s)
        wp.copy(self.dist, dist, stream=s)
        wp.copy(self.cam_valid, valid, stream=s)
        if self.use_appearance:
            wp.copy(self.image, image, stream=s)
        self._prepare_observation()

    def _prepare_observation(self):
        self._launch(kfit.clear_counts, self.C, [self.sil_area])
        dim = (self.C, self.height, kfit.PREFIX_CHUNKS)
        self._launch(kfit.row_chunk_sums, dim, [self.sil, self.chunk_sum, self.sil_area])
        self._launch(kfit.row_prefix, dim, [self.sil, self.chunk_sum, self.pref])

    def _evaluate(self):
        """FK, projection, rasterisation/fitness and pbest for the current positions x."""
        P, C, a = self.P, self.C, self.config.advanced
        self._launch(kproj.forward_kinematics_chains, (5, P), [self.x, self.body, self.cones_a, self.cones_b,
                                                               self.joints])
        self._launch(kproj.project_trapezoids, (P, C, NSEG),
                     [self.cones_a, self.cones_b, self.body, self.cam_R, self.cam_t, self.cam_K, self.cam_dist,
                      self.cam_center, float(MIN_DEPTH), self.quads, self.quad_ok, self.quad_y,
                      self.quad_x, self.quad_z])
        wp.launch_tiled(kfit.rasterize_fitness, dim=[P, C],
                        inputs=[self.quads, self.quad_y, self.quad_x, self.quad_z, self.pref, self.dist,
                                self.sil_area, float(a.w1), float(a.w2), int(a.inner_edges), int(INNER_CONES),
                                self.counts, self.cam_fit, self.cam_iou],
                        block_dim=self.block_dim, device=self.device, stream=self.stream)
        if self.use_appearance:
            wp.launch_tiled(kfit.appearance_fitness, dim=[P, C],
                            inputs=[self.quads, self.quad_y, self.quad_z, self.image, self.sil, self.models,
                                    int(a.appearance_samples), float(a.appearance_tau),
                                    float(a.appearance), self.cam_fit],
                            block_dim=self.block_dim, device=self.device, stream=self.stream)
        self._launch(kswarm.update_pbest, P, [self.cam_fit, self.cam_iou, self.cam_valid, self.x, self.handicap,
                                              self.prior_w, self.rest, self.fit, self.pbest, self.pbest_f, self.pbest_cam_fit,
                                              self.pbest_cam_iou])

    @property
    def split(self) -> int:
        """The first particle of the cooperative schedule's second group (0: one group)."""
        return 0 if self.cut == int(kswarm.NOCUT) else self.cut

    def _global_best(self, k: int):
        if self.split:
            self._launch(kswarm.reset_keys, 2, [self.group_key])
            self._launch(kswarm.group_best, self.P, [self.pbest_f, self.cut, self.group_key])
        self._launch(kswarm.reset_best, 1, [self.best_key])
        nblocks = (self.P + self.gb_block - 1) // self.gb_block
        wp.launch_tiled(kswarm.global_best, dim=[nblocks], inputs=[self.pbest_f, self.best_key],
                        block_dim=self.gb_block, device=self.device, stream=self.stream)
        self._launch(kswarm.record_history, 1, [self.best_key, self.pbest, self.pbest_f, self.handicap, self.prior_w,
                                                self.rest, int(k), self.history])

    def _copy_maps(self, maps) -> None:
        """The device path's maps (trackerd.imaging.device.DeviceMaps) into the observation arrays
        (device-to-device), and the silhouettes' prefix sums."""
        self._take_observations(maps.silhouette, maps.distance, maps.valid, maps.image)

    def _frame_tail(self) -> None:
        """The device path's end of the frame (kernels/output.py): heading wrap, the output joints,
        and with the appearance term following the colours (advanced.appearance_update > 0) the
        model's learning step; then the joints and camera validity to the host."""
        a, C = self.config.advanced, self.C
        self._launch(kout.take_best, 1, [self.out, 1, self.center_prev, self.center_prev2, self.best1, self.best_ok])
        self._launch(kproj.forward_kinematics_chains, (5, 1), [self.best1, self.body, self.cones_a1, self.cones_b1,
                                                               self.joints1])
        if self.use_appearance and a.appearance_update > 0:
            self._launch(kproj.project_trapezoids, (1, C, NSEG),
                         [self.cones_a1, self.cones_b1, self.body, self.cam_R, self.cam_t, self.cam_K, self.cam_dist,
                          self.cam_center, float(MIN_DEPTH), self.quads1, self.quad_ok1, self.quad_y1,
                          self.quad_x1, self.quad_z1])
            self._launch(kout.clear_samples, NSEG, [self.sample_count])
            along = int(a.appearance_samples)
            self._launch(kout.learn_samples, (C, NSEG, along * 3),
                         [self.quads1, self.quad_y1, self.quad_z1, self.image, self.sil, self.cam_valid,
                          self.best_ok, along, self.sample_count, self.samples])
            self._launch(kout.sample_ranks, (NSEG, 3, self.samples.shape[1]),
                         [self.sample_count, self.samples, self.med_lo, self.med_hi])
            rate = float(a.appearance_update)
            self._launch(kout.learn_models, NSEG, [self.sample_count, self.med_lo, self.med_hi,
                                                   int(a.appearance_min_samples), float(1.0 - rate), rate,
                                                   self.models, self.model_samples])
        wp.copy(self.h_joints, self.joints1, stream=self.stream)
        wp.copy(self.h_valid_out, self.cam_valid, stream=self.stream)

    def _frame_sequence(self, maps=None):
        """Everything one frame does, in order; recorded once into the graph (``maps``: the device
        path's slot the observations come from, else the host staging buffers)."""
        a, s = self.config.advanced, self.stream
        if maps is None:
            self._upload_observations()
        else:
            self._copy_maps(maps)
        self._launch(kswarm.rediversify, self.P, [self.center_prev, self.center_prev2, self.motion, self.sigma,
                                                  self.sigma_v, self.lo, self.hi, int(a.wide_every),
                                                  float(a.wide_scale), float(a.trunk_coupling),
                                                  self.masks, self.cut, self.rng,
                                                  self.x, self.v, self.pbest_f])
        self._hypotheses()
        self._launch(kswarm.draw_uniforms, (self.P, self.K * 2 * NDOF), [self.rng, self.r])
        for k in range(self.K):
            if k > 0:
                self._launch(kswarm.update_swarm, self.P,
                             [k - 1, self.masks, self.cut, float(a.w), float(a.c1), float(a.c2),
                              float(a.trunk_coupling), self.vmax, self.lo, self.hi, self.r, self.best_key,
                              self.group_key, self.pbest, self.x, self.v])
            self._evaluate()
            self._global_best(k)
        self._launch(kswarm.finish_frame, 1, [self.best_key, self.pbest, self.pbest_f, self.handicap,
                                              self.prior_w, self.rest, self.pbest_cam_fit, self.pbest_cam_iou, self.center_prev,
                                              self.center_prev2, self.out])
        if a.adaptive_spread > 0:
            self._launch(kswarm.adapt_spread, NDOF, [self.center_prev, self.center_prev2, self.sigma0, self.sigma_v0,
                                                     self.vmax0, float(a.adaptive_spread), float(a.adaptive_max),
                                                     self.sigma, self.sigma_v, self.vmax])
        if maps is not None:
            self._frame_tail()
        wp.copy(self.h_out, self.out, stream=s)
        wp.copy(self.h_history, self.history, stream=s)

    def _hypotheses(self) -> None:
        """After the re-diversification: the limb-reset particles (advanced.limb_reset_every; none if
        0), then the forearm resets (advanced.forearm_reset_every; none if 0)."""
        a = self.config.advanced
        if a.limb_reset_every > 0:
            self._launch(kswarm.reset_limbs, self.P, [self.masks, self.cut, int(a.limb_reset_every), self.sigma_v,
                                                      self.lo, self.hi, self.rng, self.x, self.v])
        if a.forearm_reset_every > 0:
            self._launch(kswarm.reset_forearms, self.P, [self.masks, self.cut, int(a.forearm_reset_every),
                                                         float(a.forearm_margin), self.sigma_v, self.lo, self.hi,
                                                         self.rng, self.x, self.v, self.handicap])

    def _capture(self, maps=None):
        """The frame's graph (``maps``: the one that takes that device slot); None where the CPU
        device cannot capture."""
        try:
            with wp.ScopedCapture(device=self.device, stream=self.stream) as cap:
                self._frame_sequence(maps)
            graph = cap.graph
        except Exception as e:  # CPU graphs are experimental in Warp: fall back to direct launches
            if self.is_cuda:
                raise DeviceError(f"CUDA graph capture failed on {self.device}: {e}") from e
            log.info("graph capture unavailable on %s (%s); launching kernels directly", self.device, e)
            graph = None
        if maps is None:
            self.graph = graph
        return graph

    # ------------------------------------------------------------ device maps
    def attach_maps(self, slots) -> None:
        """Take observations from these device slots (trackerd.imaging.device.DeviceMaps, on this
        engine's device) without a host round trip: one captured graph per slot. Call at start-up,
        in the thread that built the engine, before worker threads run."""
        for m in slots:
            self._check_maps(m)
        self._maps_slots = list(slots)
        self._maps_graphs = [self._capture(m) if self.use_graph else None for m in self._maps_slots]

    def _check_maps(self, maps) -> None:
        if str(maps.device) != str(self.device):
            raise DeviceError(f"device maps on {maps.device} for a swarm on {self.device}")
        want = (self.C, self.height, self.width)
        if tuple(maps.silhouette.shape) != want or tuple(maps.distance.shape) != want:
            raise ValueError(f"device maps {tuple(maps.silhouette.shape)} != cameras x tracking size {want}")

    def accepts(self, maps) -> bool:
        """Whether :meth:`set_device_observations` can take ``maps`` (same device, same sizes)."""
        if maps is None or str(maps.device) != str(self.device):
            return False
        return tuple(maps.silhouette.shape) == (self.C, self.height, self.width)

    def set_device_observations(self, maps) -> None:
        """The next :meth:`run_frame` takes its observations from ``maps`` (a DeviceMaps already on
        this device): this stream waits for the processing's ``ready`` event, the graph copies the
        maps device-to-device, and the frame's tail (kernels/output.py) runs on the device."""
        self._check_maps(maps)
        if maps.ready is not None:
            self.stream.wait_event(maps.ready)
        self._maps = maps

    # -------------------------------------------------------------------- inputs
    def set_observations(self, silhouettes, distances, valid=None, images=None) -> None:
        """Write the frame's maps (C, H, W) into the staging buffers (uint8 0/1 and float32 [0, 1]);
        with the appearance term also its colour images (C, H, W, 3) uint8 BGR (None: black)."""
        hs = self.h_sil.numpy()
        hd = self.h_dist.numpy()
        for c in range(self.C):
            hs[c] = silhouettes[c]
            hd[c] = distances[c]
        if self.use_appearance:
            hi = self.h_image.numpy()
            for c in range(self.C):
                im = None if images is None else images[c]
                hi[c] = 0 if im is None else im
        v = np.ones(self.C, np.int32) if valid is None else np.asarray(valid, np.int32)
        self.h_valid.numpy()[:] = v

    def _write(self, dst, values) -> None:
        src = wp.array(np.asarray(values, dtype=np.float32), dtype=float, device="cpu")
        wp.copy(dst, src, stream=self.stream)

    def set_center(self, state, previous=None) -> None:
        """The pose the next frame re-diversifies around (``previous``: the one before, for the motion model)."""
        self._write(self.center_prev, state)
        self._write(self.center_prev2, state if previous is None else previous)

    def set_appearance(self, models, enabled, samples=None) -> None:
        """The cones' colour models (11, 3) (chromaticity b, g, r; trackerd.track.appearance), which
        cones have one (11,) bool and (for the device path's following) their sample counts (11,)."""
        m = np.zeros((NSEG, 4), np.float32)
        m[:, :3] = np.asarray(models, np.float32).reshape(NSEG, 3)
        m[:, 3] = np.asarray(enabled, bool).reshape(NSEG)
        wp.copy(self.models, wp.array(m, dtype=wp.vec4, device="cpu"), stream=self.stream)
        n = np.zeros(NSEG, np.int32) if samples is None else np.asarray(samples, np.int32).reshape(NSEG)
        wp.copy(self.model_samples, wp.array(n, dtype=wp.int32, device="cpu"), stream=self.stream)

    def set_body(self, body: BodyDims) -> None:
        """Every particle's body dimensions."""
        self.body_rows = np.tile(body.as_vector(), (self.P, 1)).astype(np.float32)
        self._write(self.body, self.body_rows)

    def set_sampling(self, sigma=None, sigma_v=None, vmax=None, motion=None) -> None:
        """New configured spreads (and motion gains); the adaptive spread starts again from them."""
        for dst, val in ((self.sigma0, sigma), (self.sigma_v0, sigma_v), (self.vmax0, vmax), (self.motion, motion)):
            if val is not None:
                self._write(dst, val)
        self.reset_spread()

    def reset_spread(self) -> None:
        """The next frame samples with the configured spreads (the adaptive spread's history is gone:
        a new start, an adopted pose, a lost track)."""
        for dst, src in ((self.sigma, self.sigma0), (self.sigma_v, self.sigma_v0), (self.vmax, self.vmax0)):
            wp.copy(dst, src, stream=self.stream)

    # --------------------------------------------------------------------- frame
    def run_frame(self) -> FrameResult:
        maps, self._maps = self._maps, None
        if maps is None:
            graph = self.graph
        else:
            graph = next((g for m, g in zip(self._maps_slots, self._maps_graphs) if m is maps), None)
        if graph is not None:
            wp.capture_launch(graph, stream=self.stream)
        else:
            self._frame_sequence(maps)
        if self.stream is not None:
            wp.synchronize_stream(self.stream)
        out = self.h_out.numpy().astype(np.float64)
        C = self.C
        res = FrameResult(state=out[:NDOF].copy(), fitness=float(out[NDOF]),
                          camera_fitness=out[NDOF + 1:NDOF + 1 + C].copy(),
                          camera_iou=out[NDOF + 1 + C:NDOF + 1 + 2 * C].copy(),
                          history=self.h_history.numpy().astype(np.float64).copy())
        if maps is not None:
            res.joints = self.h_joints.numpy().reshape(16, 3).astype(np.float64)
            res.valid = self.h_valid_out.numpy().astype(np.int32)
        return res

    def appearance_model(self):
        """The cones' colour model as the device holds it ((11, 3) colours, (11,) enabled, (11,)
        samples; a synchronising read: after the device path followed the colours)."""
        if self.stream is not None:
            wp.synchronize_stream(self.stream)
        m = self.models.numpy()
        return m[:, :3].astype(np.float32).copy(), m[:, 3] > 0, self.model_samples.numpy().astype(np.int64)

    def swarm_positions(self) -> np.ndarray:
        """The particles' current positions (P, 26) (a synchronising read: viewer only, not per frame)."""
        if self.stream is not None:
            wp.synchronize_stream(self.stream)
        return self.x.numpy().copy()

    def evaluate_states(self, states, staged: bool = True) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Fitness of given poses (n <= P) with the staged observations (``staged`` False: with the
        ones already on the device, e.g. from :meth:`load_kept`), without touching the swarm's
        positions: (F (n,), per-camera fitness (n, C), counts (n, C, 3), IoU (n, C))."""
        states = np.atleast_2d(np.asarray(states, dtype=np.float32))
        n = states.shape[0]
        if n > self.P:
            raise ValueError(f"at most {self.P} states per call")
        s = self.stream
        wp.copy(self.x_hold, self.x, stream=s)
        wp.copy(self.x, wp.array(states, dtype=float, device="cpu"), count=n * NDOF, stream=s)
        if staged:
            self._upload_observations()
        self.pbest_f.fill_(1.0e30)
        self._evaluate()
        wp.copy(self.x, self.x_hold, stream=s)
        if s is not None:
            wp.synchronize_stream(s)
        return (self.fit.numpy()[:n].astype(np.float64), self.cam_fit.numpy()[:n].astype(np.float64),
                self.counts.numpy()[:n].copy(), self.cam_iou.numpy()[:n].astype(np.float64))

    def evaluate_bodies(self, states, bodies, staged: bool = True) -> tuple[np.ndarray, np.ndarray]:
        """Fitness of n <= P poses, each with its own body (n rows of BodyDims.as_vector), in one
        evaluation (``staged`` as :meth:`evaluate_states`): (F (n,), per-camera IoU (n, C)). The swarm's
        positions and its body are left as they were (the body fit, trackerd.track.bodyfit)."""
        states = np.atleast_2d(np.asarray(states, dtype=np.float32))
        bodies = np.atleast_2d(np.asarray(bodies, dtype=np.float32))
        n = states.shape[0]
        if n > self.P or bodies.shape[0] != n:
            raise ValueError(f"{n} states and {bodies.shape[0]} bodies: expected as many, at most {self.P}")
        rows = self.body_rows.copy()
        rows[:n] = bodies
        self._write(self.body, rows)
        try:
            f, _, _, iou = self.evaluate_states(states, staged=staged)
        finally:
            self._write(self.body, self.body_rows)
        return f, iou

    def _kept_pairs(self, slot: int):
        """(kept array, current array, elements per slot) of the observations a slot holds."""
        if not 0 <= slot < self.kept_slots:
            raise ValueError(f"kept-observation slot {slot}: expected 0..{self.kept_slots - 1}")
        n = self.C * self.height * self.width
        pairs = [(self.kept_sil, self.sil, n), (self.kept_dist, self.dist, n), (self.kept_valid, self.cam_valid, self.C)]
        if self.use_appearance:
            pairs.append((self.kept_image, self.image, self.image.size))
        return pairs

    def keep_observations(self, slot: int) -> None:
        """The observations the last frame was scored on (host or device path) into ``slot``,
        device-to-device: the body fit's window without a copy to the host."""
        for kept, cur, n in self._kept_pairs(slot):
            wp.copy(kept, cur, dest_offset=slot * n, count=n, stream=self.stream)

    def load_kept(self, slot: int) -> None:
        """The observations kept in ``slot`` become the current ones (for
        ``evaluate_bodies(..., staged=False)``; the next frame sets its own)."""
        for kept, cur, n in self._kept_pairs(slot):
            wp.copy(cur, kept, src_offset=slot * n, count=n, stream=self.stream)
        self._prepare_observation()

    def projected(self, depth: bool = False):
        """(quads (P, C, 11, 4, 2), ok (P, C, 11)) of the last evaluation, with ``depth`` also the
        axis-end depths (P, C, 11, 2) (tests)."""
        if self.stream is not None:
            wp.synchronize_stream(self.stream)
        out = (self.quads.numpy().copy(), self.quad_ok.numpy().astype(bool))
        return out + (self.quad_z.numpy().copy(),) if depth else out
