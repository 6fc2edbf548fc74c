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
import os
import threading
from dataclasses import dataclass, field

import numpy as np
import warp as wp

from trackerd.model.body import ALL_CONES, DOF_LOWER, DOF_UPPER, NDOF, NSEG, BodyDims
from trackerd.model.camera import Camera
from trackerd.errors import DeviceError
from trackerd.track.kernels import fitness as kfit
from trackerd.track.kernels import project as kproj
from trackerd.track.kernels import swarm as kswarm

log = logging.getLogger(__name__)

_LOAD_LOCK = threading.Lock()
_LOADED: set[str] = set()
KERNEL_MODULES = (kproj, kfit, kswarm)


def resolve_device(name: str):
    """The Warp device for ``name`` ("cpu", "cuda", "cuda:N"); DeviceError if it is not there."""
    wp.init()
    try:
        dev = wp.get_device(name)
    except Exception as e:  # warp raises RuntimeError/ValueError for unknown devices
        cuda = [d.alias for d in wp.get_cuda_devices()] if wp.is_cuda_available() else []
        raise DeviceError(f"compute device {name!r} is not available (CUDA devices here: {cuda or 'none'}): {e}") from None
    return dev


def load_kernels(device) -> None:
    """Compile/load every kernel module for ``device`` (before any capture, before worker threads)."""
    key = str(device)
    with _LOAD_LOCK:
        if key in _LOADED:
            return
        for m in KERNEL_MODULES:
            wp.load_module(m, device=device)
        _LOADED.add(key)


MAX_GROUPS = 4   # particle groups of a cooperative stage (kernels/swarm.py mask_row takes three cuts)


def group_cuts(share, groups: int, particles: int) -> tuple:
    """The first particle of each cooperative group after the first: ``share`` is the first group's
    share of the swarm (two groups) or the shares of all groups but the last (a sequence of
    ``groups`` - 1 numbers); every group keeps at least one particle. () where the swarm has too few
    particles to split."""
    if groups < 2 or particles < groups:
        return ()
    if groups > MAX_GROUPS:
        raise ValueError(f"a cooperative stage has at most {MAX_GROUPS} particle groups (got {groups})")
    shares = [float(share)] if np.isscalar(share) else [float(v) for v in share]
    if len(shares) != groups - 1:
        raise ValueError(f"{groups} cooperative groups take {groups - 1} shares (got {len(shares)})")
    cuts, start = [], 0
    for k, c in enumerate(np.cumsum(shares)):
        start = int(min(max(round(c * particles), start + 1), particles - (groups - 1 - k)))
        cuts.append(start)
    return tuple(cuts)


def cut_vector(cuts: tuple):
    """A stage's group cuts as the kernels' wp.vec3i, absent groups at NOCUT."""
    c = list(cuts) + [int(kswarm.NOCUT)] * (3 - len(cuts))
    return wp.vec3i(*c)


@dataclass
class PSOParams:
    """Global-best PSO coefficients and the per-DOF sampling scales (all arrays are (26,))."""

    w: float = 0.7             # inertia
    c1: float = 1.5            # cognitive
    c2: float = 1.5            # social
    w1: float = 1.0            # exponent of the silhouette overlap term f1
    w2: float = 1.0            # exponent of the edge term f2
    coverage: float = 0.5      # f1 = (1 - coverage) overlap/model + coverage overlap/silhouette
    sigma: np.ndarray = field(default_factory=lambda: np.full(NDOF, 0.05))     # re-diversification sd
    sigma_v: np.ndarray = field(default_factory=lambda: np.full(NDOF, 0.02))   # initial velocity sd
    vmax: np.ndarray = field(default_factory=lambda: np.full(NDOF, 0.1))       # velocity clamp
    motion: np.ndarray = field(default_factory=lambda: np.zeros(NDOF))         # constant-velocity prediction gain
    # adaptive spread (kernels/swarm.py adapt_spread, at the end of every frame, in the graph): the
    # next frame samples each DOF with sigma x clip(adaptive_spread |change| / sigma, 1, adaptive_max),
    # its velocities likewise (0: the configured spread always)
    adaptive_spread: float = 0.0
    adaptive_max: float = 3.0
    min_depth: float = 0.05    # corners closer than this to the camera plane (m) invalidate a cone
    wide_every: int = 0        # every n-th particle re-diversifies with wide_scale x sigma (0: none)
    wide_scale: float = 3.0
    # pelvis couplings (kernels/swarm.py coupling_of): the spine (trunk_coupling) and the hips
    # (hip_coupling) move relative to the pelvis's orientation where both are searched (0: as they are)
    trunk_coupling: float = 0.0
    hip_coupling: float = 0.0
    # hierarchical schedule: (iterations, DOF mask) per stage; None = the paper's flat PSO, one stage
    # of all iterations over all DOFs. Each later stage re-diversifies around the global best. A
    # stage's mask of shape (G, 26), G = 2..4, makes it cooperative (kernels/swarm.py mask_row): G
    # particle groups search side by side, the first cooperative_share of the particles the first
    # row's DOFs, the rest the second's (with more groups: cooperative_share lists the shares of all
    # but the last group; group_cuts), each group's other DOFs held (cooperative_context)
    stages: list | None = None
    cooperative_share: float | tuple = 0.5
    # the DOFs a cooperative group does not search: "global", the global best's; "groups", the best's
    # of the group that searches them, its own best as the social pull (cooperative coevolution: the
    # groups' progress of an iteration meets in the next one)
    cooperative_context: str = "groups"
    # limb resets: every reset_every-th particle samples one limb around ``rest`` (26,) with
    # reset_scale x sigma or uniformly (kernels/swarm.py reset_limbs; 0: off)
    rest: np.ndarray | None = None
    # pose prior (kernels/swarm.py prior_penalty): per DOF, a weight of the squared offset from
    # ``rest`` that the swarm adds to a pose's fitness when it compares poses (the reported fitness
    # is without it); None: none
    prior: np.ndarray | None = None
    reset_every: int = 0
    reset_scale: float = 3.0
    reset_uniform: bool = False  # True: uniformly within the DOF limits instead
    reset_fraction: float = 1.0  # probability that each of the reset limb's DOFs is re-drawn
    swap_every: int = 0        # every n-th particle takes the legs swapped left/right (kernels/swarm.py swap_legs; 0: off)
    forearm_every: int = 0     # every n-th particle re-draws one forearm (kernels/swarm.py reset_forearms; 0: off)
    forearm_margin: float = 0.0  # the fitness by which such a particle must beat the rest to become the best
    outline: str = "rows+columns"  # where the edge term samples the model outline: run ends along
                               # rows and columns, or along rows only ("rows")
    inner_edges: int = 0       # inner-edge samples per cone side (0: off): where a cone lies in front
                               # of another, its sides are sampled in the edge distance map too
    inner_cones: int = ALL_CONES  # bit s: cone s (trackerd.model.body.SEGMENTS order) has inner samples
    # appearance term (kernels/fitness.py appearance_fitness): the exponent w3 of f3 (0: off, and no
    # colour image is copied), sample points along each cone's axis, and the colour tolerance
    appearance: float = 0.0
    appearance_samples: int = 4
    appearance_tau: float = 0.08
    # per stage of the plan, the bit mask of the cones the appearance term samples there (None: all;
    # trackerd.track.tracker.stage_cones)
    appearance_stage_cones: list | None = None
    appearance_cones: int = ALL_CONES  # the cones sampled at all (bit s: SEGMENTS[s])

    def stage_plan(self, iterations: int) -> list[tuple[int, np.ndarray]]:
        """[(iterations, mask), ...]: mask (26,) for a stage, (G, 26) for a cooperative one of G groups."""
        if not self.stages:
            return [(int(iterations), np.ones(NDOF))]
        plan = []
        for n, m in self.stages:
            m = np.asarray(m, dtype=np.float64)
            if not (m.shape == (NDOF,) or (m.ndim == 2 and 2 <= m.shape[0] <= MAX_GROUPS and m.shape[1] == NDOF)):
                raise ValueError(f"a stage's DOF mask has shape ({NDOF},) or (G, {NDOF}), G from 2 to {MAX_GROUPS} "
                                 f"(got {m.shape})")
            plan.append((int(n), m))
        if sum(n for n, _ in plan) != iterations or any(n < 1 for n, _ in plan):
            raise ValueError(f"stage iterations {[n for n, _ in plan]} must be >= 1 and sum to {iterations}")
        return plan


@dataclass
class FrameResult:
    state: np.ndarray
    fitness: float
    camera_fitness: np.ndarray
    camera_iou: np.ndarray
    history: np.ndarray       # gbest fitness after each iteration


class SwarmEngine:
    """One particle swarm over one rig of cameras on one device."""

    def __init__(self, cameras: list[Camera], body: BodyDims, particles: int, iterations: int,
                 params: PSOParams | None = None, device: str = "cpu", seed: int = 0,
                 use_graph: bool | None = None, block_dim: int | None = None,
                 cams_per_block: int | None = None):
        if particles < 1 or iterations < 1:
            raise ValueError("particles and iterations must be >= 1")
        sizes = {(c.width, c.height) for c in cameras}
        if len(sizes) != 1:
            raise ValueError(f"all cameras must share the tracking resolution, got {sorted(sizes)}")
        self.cameras = cameras
        self.width, self.height = sizes.pop()
        self.P, self.K, self.C = int(particles), int(iterations), len(cameras)
        self.params = params or PSOParams()
        self.device = resolve_device(device)
        self.is_cuda = self.device.is_cuda
        self.stream = wp.Stream(self.device) if self.is_cuda else None
        # tuning override for benchmarks: TRACKERD_BLOCK_DIM (docs/benchmarks.md)
        env_bd = os.environ.get("TRACKERD_BLOCK_DIM")
        self.block_dim = block_dim or (int(env_bd) if env_bd and self.is_cuda else 32 if self.is_cuda else 1)
        # cameras per rasteriser block (CUDA only; TRACKERD_CAMS_PER_BLOCK for benchmarks)
        env_cpb = os.environ.get("TRACKERD_CAMS_PER_BLOCK")
        cpb = cams_per_block or (int(env_cpb) if env_cpb else 1)
        self.cams_per_block = max(1, min(int(cpb), self.C)) if self.is_cuda else 1
        self.gb_block = 256 if self.is_cuda else 1
        load_kernels(self.device)
        self._alloc(body, seed)
        self.graph = None
        want_graph = True if use_graph is None else use_graph
        if want_graph:
            self._capture()

    # ------------------------------------------------------------------ buffers
    def _alloc(self, body: BodyDims, seed: int) -> None:
        d, P, C, H, W = self.device, self.P, self.C, self.height, self.width
        f32 = np.float32
        arr = lambda a, dt=float: wp.array(np.asarray(a, dtype=f32) if dt is float else a, dtype=dt, device=d)
        pinned = self.is_cuda
        self.body = arr(body.as_vector())
        self.lo = arr(DOF_LOWER)
        self.hi = arr(DOF_UPPER)
        p = self.params
        self.sigma = arr(p.sigma)
        self.sigma_v = arr(p.sigma_v)
        self.vmax = arr(p.vmax)
        # the configured spreads; sigma, sigma_v and vmax above are the ones in force (adapt_spread)
        self.sigma0 = arr(p.sigma)
        self.sigma_v0 = arr(p.sigma_v)
        self.vmax0 = arr(p.vmax)
        self.motion = arr(p.motion)
        self.rest = arr(np.zeros(NDOF) if p.rest is None else p.rest)
        self.prior_w = arr(np.zeros(NDOF) if p.prior is None else p.prior)
        self.plan = p.stage_plan(self.K)
        # the DOF masks: one row per stage, one per particle group for a cooperative stage (its
        # groups start at ``cuts``); stage_rows[i]: (stage i's first row, its cuts; (): not cooperative)
        rows, self.stage_rows = [], []
        for _, m in self.plan:
            cuts = group_cuts(p.cooperative_share, m.shape[0], P) if m.ndim == 2 else ()
            if cuts:
                self.stage_rows.append((len(rows), cuts))
                rows += list(m)
            else:
                self.stage_rows.append((len(rows), ()))
                rows.append(m if m.ndim == 1 else m.max(axis=0))
        self.stage_cut = [cut_vector(c) for _, c in self.stage_rows]       # the kernels' form of each stage's cuts
        self.masks = wp.array(np.stack(rows).astype(f32), dtype=float, device=d)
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
        # the appearance term's colour images and cone models: row i for stage i of the plan, the
        # last row (all sampled cones) for evaluate_states; models[i, s][3] 1: cone s has a colour and
        # is sampled in that stage (none until set_appearance)
        self.use_appearance = p.appearance > 0
        ci = (C, H, W, 3) if self.use_appearance else (C, 1, 1, 3)
        self.image = wp.zeros(ci, dtype=wp.uint8, device=d)
        self.h_image = wp.zeros(ci, dtype=wp.uint8, device="cpu", pinned=pinned)
        self.models = wp.zeros((len(self.plan) + 1, NSEG), dtype=wp.vec4, device=d)
        cones = p.appearance_stage_cones or [ALL_CONES] * len(self.plan)
        if len(cones) != len(self.plan):
            raise ValueError(f"appearance_stage_cones: one cone mask per stage ({len(self.plan)}), got {len(cones)}")
        self.stage_cones = np.array([[((int(m) & int(p.appearance_cones)) >> s) & 1 for s in range(NSEG)]
                                     for m in list(cones) + [ALL_CONES]], bool)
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
        self.group_key = wp.zeros(MAX_GROUPS, dtype=wp.uint64, device=d)   # the cooperative groups' bests
        if p.cooperative_context not in ("global", "groups"):
            raise ValueError(f"cooperative_context: global or groups (got {p.cooperative_context!r})")
        self.context = 1 if p.cooperative_context == "groups" else 0
        self.history = wp.zeros(self.K, dtype=float, device=d)
        self.center_prev = wp.zeros(NDOF, dtype=float, device=d)
        self.center_prev2 = wp.zeros(NDOF, dtype=float, device=d)
        nout = NDOF + 1 + 2 * C
        self.out = wp.zeros(nout, dtype=float, device=d)
        self.h_out = wp.zeros(nout, dtype=float, device="cpu", pinned=pinned)
        self.h_history = wp.zeros(self.K, dtype=float, device="cpu", pinned=pinned)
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
        s = self.stream
        wp.copy(self.sil, self.h_sil, stream=s)
        wp.copy(self.dist, self.h_dist, stream=s)
        wp.copy(self.cam_valid, self.h_valid, stream=s)
        if self.use_appearance:
            wp.copy(self.image, self.h_image, stream=s)
        self._prepare_observation()

    def _prepare_observation(self):
        self._launch(kfit.clear_counts, self.C, [self.sil_area])
        dim = (self.C, self.height, kfit.PREFIX_CHUNKS)
        self._launch(kfit.row_chunk_sums, dim, [self.sil, self.chunk_sum, self.sil_area])
        self._launch(kfit.row_prefix, dim, [self.sil, self.chunk_sum, self.pref])

    def _evaluate(self, stage: int | None = None):
        """FK, projection, rasterisation/fitness and pbest for the current positions x (``stage``:
        the plan's stage, for the cones the appearance term scores; None: all cones)."""
        P, C = self.P, self.C
        self._launch(kproj.forward_kinematics_chains, (5, P), [self.x, self.body, self.cones_a, self.cones_b,
                                                               self.joints])
        self._launch(kproj.project_trapezoids, (P, C, NSEG),
                     [self.cones_a, self.cones_b, self.body, self.cam_R, self.cam_t, self.cam_K, self.cam_dist,
                      self.cam_center, float(self.params.min_depth), self.quads, self.quad_ok, self.quad_y,
                      self.quad_x, self.quad_z])
        cpb = self.cams_per_block
        wp.launch_tiled(kfit.rasterize_fitness, dim=[P, (C + cpb - 1) // cpb],
                        inputs=[self.quads, self.quad_y, self.quad_x, self.quad_z, self.pref, self.dist,
                                self.sil_area, float(self.params.w1), float(self.params.w2),
                                float(self.params.coverage),
                                int(self.params.outline == "rows+columns"), int(self.params.inner_edges),
                                int(self.params.inner_cones), cpb, self.counts, self.cam_fit,
                                self.cam_iou],
                        block_dim=self.block_dim * cpb, device=self.device, stream=self.stream)
        row = len(self.plan) if stage is None else stage
        if self.use_appearance and self.stage_cones[row].any():   # a stage that samples no cone: nothing to add
            wp.launch_tiled(kfit.appearance_fitness, dim=[P, C],
                            inputs=[self.quads, self.quad_y, self.quad_z, self.image,
                                    self.models[row],
                                    int(self.params.appearance_samples), float(self.params.appearance_tau),
                                    float(self.params.appearance), self.cam_fit],
                            block_dim=self.block_dim, device=self.device, stream=self.stream)
        self._launch(kswarm.update_pbest, P, [self.cam_fit, self.cam_iou, self.cam_valid, self.x, self.handicap,
                                              self.prior_w, self.rest, self.fit, self.pbest, self.pbest_f, self.pbest_cam_fit,
                                              self.pbest_cam_iou])

    @property
    def split(self) -> int:
        """The first particle of the second group of the first cooperative stage (0: none)."""
        return next((c[0] for _, c in self.stage_rows if c), 0)

    def _global_best(self, k: int, stage: int):
        if self.stage_rows[stage][1] and self.context == 1:
            self._launch(kswarm.reset_keys, MAX_GROUPS, [self.group_key])
            self._launch(kswarm.group_best, self.P, [self.pbest_f, self.stage_cut[stage], self.group_key])
        self._launch(kswarm.reset_best, 1, [self.best_key])
        nblocks = (self.P + self.gb_block - 1) // self.gb_block
        wp.launch_tiled(kswarm.global_best, dim=[nblocks], inputs=[self.pbest_f, self.best_key],
                        block_dim=self.gb_block, device=self.device, stream=self.stream)
        self._launch(kswarm.record_history, 1, [self.best_key, self.pbest, self.pbest_f, self.handicap, self.prior_w,
                                                self.rest, int(k), self.history])

    def _frame_sequence(self):
        """Everything one frame does, in order; recorded once into the graph."""
        p, s = self.params, self.stream
        self._upload_observations()
        self._launch(kswarm.rediversify, self.P, [self.center_prev, self.center_prev2, self.motion, self.sigma,
                                                  self.sigma_v, self.lo, self.hi, int(p.wide_every),
                                                  float(p.wide_scale), float(p.trunk_coupling), float(p.hip_coupling),
                                                  self.masks, self.stage_cut[0], self.rng,
                                                  self.x, self.v, self.pbest_f])
        self._hypotheses(0)
        self._launch(kswarm.draw_uniforms, (self.P, self.K * 2 * NDOF), [self.rng, self.r])
        k = 0
        for stage, (n_it, _) in enumerate(self.plan):
            row, cut = self.stage_rows[stage][0], self.stage_cut[stage]
            if stage > 0:
                self._launch(kswarm.restage, self.P, [row, self.masks, cut, self.sigma, self.sigma_v, self.lo, self.hi,
                                                      int(p.wide_every), float(p.wide_scale), float(p.trunk_coupling),
                                                      float(p.hip_coupling), self.best_key,
                                                      self.pbest, self.rng, self.x, self.v, self.pbest_f])
                self._hypotheses(stage)
            for i in range(n_it):
                if i > 0:
                    self._launch(kswarm.update_swarm, self.P,
                                 [k - 1, row, self.masks, cut, float(p.w), float(p.c1), float(p.c2),
                                  float(p.trunk_coupling), float(p.hip_coupling), self.vmax,
                                  self.lo, self.hi, self.r, self.best_key, self.group_key, self.context,
                                  self.pbest, self.x, self.v])
                self._evaluate(stage)
                self._global_best(k, stage)
                k += 1
        self._launch(kswarm.finish_frame, 1, [self.best_key, self.pbest, self.pbest_f, self.handicap,
                                              self.prior_w, self.rest, self.pbest_cam_fit, self.pbest_cam_iou, self.center_prev,
                                              self.center_prev2, self.out])
        if p.adaptive_spread > 0:
            self._launch(kswarm.adapt_spread, NDOF, [self.center_prev, self.center_prev2, self.sigma0, self.sigma_v0,
                                                     self.vmax0, float(p.adaptive_spread), float(p.adaptive_max),
                                                     self.sigma, self.sigma_v, self.vmax])
        wp.copy(self.h_out, self.out, stream=s)
        wp.copy(self.h_history, self.history, stream=s)

    def _hypotheses(self, stage: int) -> None:
        """After stage ``stage``'s (re-)diversification: the limb-reset particles (PSOParams.reset_every; none
        if 0), the forearm resets (PSOParams.forearm_every; none if 0), then the leg-swap particles
        (PSOParams.swap_every; none if 0)."""
        p = self.params
        row, cut = self.stage_rows[stage][0], self.stage_cut[stage]
        if p.reset_every > 0:
            self._launch(kswarm.reset_limbs, self.P, [row, self.masks, cut, self.rest, int(p.reset_every),
                                                      float(p.reset_scale), int(p.reset_uniform),
                                                      float(p.reset_fraction), self.sigma,
                                                      self.sigma_v, self.lo,
                                                      self.hi, self.rng, self.x, self.v])
        if p.forearm_every > 0:
            self._launch(kswarm.reset_forearms, self.P, [row, self.masks, cut, int(p.forearm_every),
                                                         float(p.forearm_margin), self.sigma_v, self.lo, self.hi,
                                                         self.rng, self.x, self.v, self.handicap])
        if p.swap_every > 0:
            self._launch(kswarm.swap_legs, self.P, [row, self.masks, cut, int(p.swap_every), self.x, self.v])

    def _capture(self) -> None:
        try:
            with wp.ScopedCapture(device=self.device, stream=self.stream) as cap:
                self._frame_sequence()
            self.graph = cap.graph
        except Exception as e:  # CPU graphs are experimental in Warp: fall back to direct launches
            if self.is_cuda:
                raise DeviceError(f"CUDA graph capture failed on {self.device}: {e}") from e
            log.info("graph capture unavailable on %s (%s); launching kernels directly", self.device, e)
            self.graph = None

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

    def set_appearance(self, models, enabled) -> None:
        """The cones' colour models (11, 3) (chromaticity b, g, r; trackerd.track.appearance) and which
        cones have one (11,) bool. Each stage samples the cones with a model among those it samples
        (PSOParams.appearance_stage_cones and appearance_cones)."""
        m = np.zeros((len(self.stage_cones), NSEG, 4), np.float32)
        m[:, :, :3] = np.asarray(models, np.float32).reshape(NSEG, 3)
        m[:, :, 3] = np.asarray(enabled, bool).reshape(NSEG) & self.stage_cones
        wp.copy(self.models, wp.array(m, dtype=wp.vec4, device="cpu"), stream=self.stream)

    def set_body(self, body: BodyDims) -> None:
        self._write(self.body, body.as_vector())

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
        if self.graph is not None:
            wp.capture_launch(self.graph, stream=self.stream)
        else:
            self._frame_sequence()
        if self.stream is not None:
            wp.synchronize_stream(self.stream)
        out = self.h_out.numpy().astype(np.float64)
        C = self.C
        return FrameResult(state=out[:NDOF].copy(), fitness=float(out[NDOF]),
                           camera_fitness=out[NDOF + 1:NDOF + 1 + C].copy(),
                           camera_iou=out[NDOF + 1 + C:NDOF + 1 + 2 * C].copy(),
                           history=self.h_history.numpy().astype(np.float64).copy())

    def swarm_positions(self) -> np.ndarray:
        """The particles' current positions (P, 26) (a synchronising read: viewer only, not per frame)."""
        if self.stream is not None:
            wp.synchronize_stream(self.stream)
        return self.x.numpy().copy()

    def evaluate_states(self, states) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Fitness of given poses (n <= P) with the current observations, without touching the swarm's
        search state: (F (n,), per-camera fitness (n, C), counts (n, C, 3), IoU (n, C)). For tests and tools."""
        states = np.atleast_2d(np.asarray(states, dtype=np.float32))
        n = states.shape[0]
        if n > self.P:
            raise ValueError(f"at most {self.P} states per call")
        saved = self.x.numpy().copy()
        xs = saved.copy()
        xs[:n] = states
        wp.copy(self.x, wp.array(xs, dtype=float, device="cpu"), stream=self.stream)
        self._upload_observations()
        self.pbest_f.fill_(1.0e30)
        self._evaluate()
        if self.stream is not None:
            wp.synchronize_stream(self.stream)
        res = (self.fit.numpy()[:n].astype(np.float64), self.cam_fit.numpy()[:n].astype(np.float64),
               self.counts.numpy()[:n].copy(), self.cam_iou.numpy()[:n].astype(np.float64))
        wp.copy(self.x, wp.array(saved, dtype=float, device="cpu"), stream=self.stream)
        return res

    def projected(self, depth: bool = False):
        """(quads (P, C, 11, 4, 2), ok (P, C, 11)) of the last evaluation, with ``depth`` also the
        axis-end depths (P, C, 11, 2) (tests)."""
        if self.stream is not None:
            wp.synchronize_stream(self.stream)
        out = (self.quads.numpy().copy(), self.quad_ok.numpy().astype(bool))
        return out + (self.quad_z.numpy().copy(),) if depth else out
