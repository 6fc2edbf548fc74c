"""The tracker: per frame, re-diversify the swarm around the last best pose, run K PSO iterations,
output the best pose; start automatically and re-initialise when the track is lost.

Limb resets: every ``limb_reset_every``-th particle re-samples one limb uniformly within its joint
limits in each stage, so a limb the track has lost (folded to a limit, raised where the track had it
hanging) can be found again within the same budget (docs/accuracy.md, Session 2).

Automatic start (better than the paper's manual first pose):
  1. locate the person: the silhouettes' centroids give one viewing ray per camera; the point
     closest to all rays is the body centre, its ground projection the start position;
  2. search orientation and pose with a larger swarm, from several heading hypotheses, for every
     candidate body preset; keep the best;
  3. refine the subject's scale around the chosen preset: scale the body so that the model's
     projected height matches the silhouettes' (extent_scale) and polish the pose, twice (or, with
     init_scale "fitness", a few scale factors compared by short searches).
Lost track: fitness above ``lost_fitness`` for ``lost_frames`` frames, a non-finite pose, or a
pelvis outside the capture volume -> state "lost", and the next frame re-initialises.
"""
from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field, fields

import numpy as np

from trackerd.model.body import (ALL_CONES, DOF_GROUPS, DOF_INDEX, DOF_LOWER, DOF_NAMES, DOF_UPPER, NDOF, NSEG, SEGMENTS, BodyDims, forward_kinematics, get_body, neutral_pose)
from trackerd.model.camera import Camera
from trackerd.track import appearance as appear
from trackerd.track.appearance import AppearanceModel
from trackerd.errors import ConfigError
from trackerd.track.reference import project_trapezoids
from trackerd.track.engine import MAX_GROUPS, PSOParams, SwarmEngine
from trackerd.records import Observation, PoseEstimate

log = logging.getLogger(__name__)

GROUPS = ("position", "orientation", "spine", "arms", "legs")
# the groups a custom schedule's stage may name: the DOF groups and the single limbs
LIMBS = {"l_arm": "l_shoulder_", "r_arm": "r_shoulder_", "l_leg": "l_hip_", "r_leg": "r_hip_"}
STAGE_GROUPS = GROUPS + tuple(LIMBS)


@dataclass
class TrackerConfig:
    """Everything the tracker can be told (documented key by key in docs/configuration.md)."""

    particles: int = 300
    iterations: int = 10
    # PSO coefficients: inertia 0.5 and a social pull twice the cognitive one converge within the
    # frame's 10 iterations (0.7 / 1.5 / 1.5 before session 7: docs/accuracy.md, Session 7)
    w: float = 0.5
    c1: float = 1.0
    c2: float = 2.0
    w1: float = 1.0
    w2: float = 1.0
    coverage: float = 0.5            # share of f1 that is silhouette coverage (overlap / silhouette); the
                                     # rest is overlap / model. The paper: 1/2. More penalises limbs the
                                     # model hides (a forearm or shank folded into its parent cone)
    fps: float = 25.0
    # expected speed of each DOF group (m/s for position, rad/s for angles): sigma = speed / fps.
    # Half the speeds of sessions 7-11 (0.5, 1.2, 1.0, 4.0, 3.0) since session 12, with the adaptive
    # spread on: the swarm samples tightly while the body moves slowly and widens where a DOF moved
    # fast in the last frame (docs/accuracy.md, Session 12)
    speed: dict = field(default_factory=lambda: {"position": 0.25, "orientation": 0.6, "spine": 0.5,
                                                  "arms": 2.0, "legs": 1.5})
    # adaptive spread: each DOF's spread is max(sigma, adaptive_spread x its change over the last
    # frame), at most adaptive_max x sigma, so a fast kick or swing is still sampled (0: off; 1 since
    # session 12)
    adaptive_spread: float = 1.0
    adaptive_max: float = 3.0
    velocity_clamp: float = 1.0      # |v| <= velocity_clamp * sigma
    velocity_init: float = 0.25      # initial velocity sd = velocity_init * sigma
    motion_gain: float = 0.7         # constant-velocity prediction of the root position
    joint_motion_gain: float = 0.5   # the same for the angles (0.3 before session 10)
    schedule: str | list = "cooperative"  # "flat": the paper's single PSO over all DOFs;
                                     # "hierarchical": trunk and legs first, then arms (each stage
                                     # re-diversified; the default of sessions 2-12); a list of
                                     # [iterations, [groups]] stages (schedule_stages); "cooperative"
                                     # (since session 13): two particle groups search side by side
                                     # through all the iterations (cooperative_groups)
    # the cooperative schedule (kernels/swarm.py mask_row): the first cooperative_share of the
    # particles search the first list of groups, the others the second, all iterations long, each
    # group in the context of the other's best (cooperative_context), so both get every iteration
    # where the hierarchical schedule gives each half of them (docs/accuracy.md, Session 13). The
    # spine is the second group's alone: the first searches the pelvis and the legs
    cooperative_groups: list = field(default_factory=lambda: [["position", "orientation", "legs"],
                                                              ["arms", "spine"]])
    cooperative_share: float = 0.4
    # the DOFs a group does not search: "groups", the other group's best's, each group pulled towards
    # its own best (cooperative coevolution: both groups' progress meets in the next iteration);
    # "global": the global best's (only the better group's progress of an iteration is kept)
    cooperative_context: str = "groups"
    # pose prior (kernels/swarm.py prior_penalty): {DOF name: weight}; the swarm compares poses by
    # their fitness plus the weight times the DOF's squared offset (rad^2) from the rest pose (no twist,
    # no bend: body.neutral_pose), so that a DOF the silhouettes hardly hold (a twist about a cone's
    # own axis) stays near rest where nothing else decides it; the reported fitness is without it.
    # Not for the root's position and heading. {}: none. The twists of the torso and the thighs since
    # session 14: the pelvis, a cone in the thighs' colour, turns with them and the torso
    # (docs/accuracy.md, Session 14)
    pose_prior: dict = field(default_factory=lambda: {"torso_twist": 0.05, "l_hip_twist": 0.05,
                                                      "r_hip_twist": 0.05})
    # pelvis couplings (kernels/swarm.py coupling_of): where a stage searches the pelvis's orientation
    # and the spine (the hips), the swarm moves the torso's (the thighs') own orientation in place of
    # the spine's (the hips') angles, so that turning or tilting the pelvis alone leaves the torso (the
    # thighs) where they were (0: the DOFs as they are; docs/accuracy.md, Session 10). The trunk's on
    # by default since session 10 (0 before)
    trunk_coupling: float = 1.0
    hip_coupling: float = 0.0
    wide_every: int = 4              # every n-th particle searches wide_scale x further (recovers lost limbs)
    wide_scale: float = 3.0
    # limb resets (kernels/swarm.py reset_limbs): every n-th particle re-samples one limb, the four
    # in turn, uniformly within the joint limits (abduction from 0), or (limb_reset_uniform false)
    # around the rest pose (arms down, legs straight) with limb_reset_scale x sigma; a lost limb is
    # found again (0: off; docs/accuracy.md, Session 2)
    limb_reset_every: int = 4
    limb_reset_uniform: bool = True
    limb_reset_scale: float = 3.0
    limb_reset_fraction: float = 1.0  # each of the reset limb's DOFs is re-drawn with this probability
    # leg swaps (kernels/swarm.py swap_legs): every n-th particle takes the left and right legs'
    # DOFs exchanged, so a track that came out of a crossing of the legs with them swapped can jump
    # back (0: off)
    leg_swap_every: int = 0
    # forearm resets (kernels/swarm.py reset_forearms): every n-th particle re-draws one arm's
    # shoulder twist and elbow uniformly, the shoulder's swing kept, so a forearm folded onto its
    # upper arm or turned the wrong way is found again (0: off; 4 since session 11); forearm_margin:
    # the fitness by which such a hypothesis must beat the rest to be taken (swarm.py update_pbest)
    forearm_reset_every: int = 4
    forearm_margin: float = 0.002
    # inner edges (kernels/fitness.py inner_sample): where a cone lies in front of another (an arm
    # across the torso), inner_edges points on each of its two sides are sampled in the edge distance
    # map as well; needs image edges inside the silhouette (processing edge_method
    # "silhouette+canny"). 0: off. inner_cones: the cones (trackerd.model.body.SEGMENTS) that are sampled
    inner_edges: int = 8
    inner_cones: tuple = ("l_upper_arm", "l_lower_arm", "r_upper_arm", "r_lower_arm")
    # appearance term (trackerd/appearance.py, kernels/fitness.py appearance_fitness): each cone's
    # colour is learned when the automatic start has found the pose, and the fitness becomes
    # 1 - f1^w1 f2^w2 f3^appearance; 0: off (the paper's fitness). appearance_samples points along
    # each cone (times 3 across), appearance_tau the chromaticity tolerance, appearance_update the
    # rate at which the colours follow later frames (0: learned once per track)
    appearance: float = 0.3          # on by default since session 10 (0 before)
    appearance_samples: int = 8      # 4 before session 14: the thin forearms get twice the samples
    appearance_tau: float = 0.08
    appearance_cones: tuple = tuple(SEGMENTS)
    appearance_min_samples: int = 8
    # 0.05 since session 15 (0 before): the colours learned with the start's pose, whose forearms are
    # often wrong, would hold them wrong for the whole track; followed, they come right with the track
    appearance_update: float = 0.05
    # > 0: the colours are learned only after this many tracked frames, not with the start's pose
    appearance_delay: int = 0
    seed: int = 0
    # automatic start
    init_particles: int = 300
    init_iterations: int = 10
    init_rounds: int = 2             # PSO frames per hypothesis
    init_headings: int = 8
    init_bodies: tuple = ("xsmall", "small", "medium", "large")
    # the body's scale after the best preset: "extent" scales it so that the model's projected height
    # matches the silhouettes' (extent_scale; within init_scale_range); "fitness" tries the
    # init_scales variants and keeps one that fits better by init_scale_margin (before session 11:
    # biased 2-5 % large, docs/accuracy.md, Session 11)
    init_scale: str = "extent"
    init_scale_range: float = 0.15
    init_scales: tuple = (0.94, 0.97, 1.03, 1.06)
    init_scale_margin: float = 0.02  # relative fitness gain a scaled body needs over the preset
    init_min_cameras: int = 2
    init_slice: int = 0              # > 0: at most this many of the start's searches per frame (the start
                                     # then spans several frames, reported "initializing"); 0: all at once
    # lost track
    lost_fitness: float = 0.6
    lost_frames: int = 3
    volume_min: tuple = (-10.0, -10.0, 0.2)
    volume_max: tuple = (10.0, 10.0, 2.5)
    use_graph: bool | None = None

    @classmethod
    def from_dict(cls, d: dict, source=None, prefix: str = "tracker") -> "TrackerConfig":
        names = {f.name: f for f in fields(cls)}
        kw = {}
        for k, v in (d or {}).items():
            if k not in names:
                raise ConfigError(source, f"{prefix}.{k}", f"one of {', '.join(sorted(names))}")
            kw[k] = v
        cfg = cls(**kw)
        cfg.validate(source, prefix)
        return cfg

    def validate(self, source=None, prefix: str = "tracker") -> None:
        def positive_int(name):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ConfigError(source, f"{prefix}.{name}", "an integer >= 1", v)
        if self.init_scale not in ("extent", "fitness"):
            raise ConfigError(source, f"{prefix}.init_scale", "extent or fitness", self.init_scale)
        r = self.init_scale_range
        if isinstance(r, bool) or not isinstance(r, (int, float)) or not 0.0 <= r < 1.0:
            raise ConfigError(source, f"{prefix}.init_scale_range", "a relative range in [0, 1)", r)
        if isinstance(self.schedule, str):
            if self.schedule not in ("flat", "hierarchical", "cooperative"):
                raise ConfigError(source, f"{prefix}.schedule", "flat, hierarchical, cooperative or a list of stages",
                                  self.schedule)
        else:
            try:
                schedule_stages(self.schedule, self.iterations)
            except ValueError as e:
                raise ConfigError(source, f"{prefix}.schedule", str(e), self.schedule) from None
        g = self.cooperative_groups
        if (isinstance(g, str) or not isinstance(g, (list, tuple)) or not 2 <= len(g) <= MAX_GROUPS
                or any(isinstance(x, str) or not isinstance(x, (list, tuple)) or not x for x in g)):
            raise ConfigError(source, f"{prefix}.cooperative_groups",
                              f"two to {MAX_GROUPS} non-empty lists of stage groups", g)
        try:
            cooperative_masks(g)
        except ValueError as e:
            raise ConfigError(source, f"{prefix}.cooperative_groups", str(e), g) from None
        pp = self.pose_prior
        if not isinstance(pp, dict):
            raise ConfigError(source, f"{prefix}.pose_prior", "a mapping of DOF names to weights", pp)
        for n, v in pp.items():
            if n not in DOF_INDEX or n in ("root_x", "root_y", "root_z", "root_yaw"):
                raise ConfigError(source, f"{prefix}.pose_prior.{n}",
                                  "a DOF name of the body model other than root_x, root_y, root_z, root_yaw", n)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not (0.0 <= v < float("inf")):
                raise ConfigError(source, f"{prefix}.pose_prior.{n}", "a weight >= 0 (fitness per rad^2)", v)
        if self.cooperative_context not in ("groups", "global"):
            raise ConfigError(source, f"{prefix}.cooperative_context", "groups or global", self.cooperative_context)
        v = self.cooperative_share
        shares = [v] if not isinstance(v, (list, tuple)) else list(v)
        if (not shares or any(isinstance(x, bool) or not isinstance(x, (int, float)) or not 0.0 < x < 1.0 for x in shares)
                or sum(shares) >= 1.0):
            raise ConfigError(source, f"{prefix}.cooperative_share",
                              "a share in (0, 1), or a list of shares in (0, 1) that sum to less than 1", v)
        for _, m in schedule_stages(self.schedule, self.iterations, g) or []:
            if np.ndim(m) == 2 and np.shape(m)[0] != len(shares) + 1:
                raise ConfigError(source, f"{prefix}.cooperative_share",
                                  f"{np.shape(m)[0] - 1} share(s) for a cooperative stage of {np.shape(m)[0]} groups", v)
        for n in ("wide_every", "limb_reset_every", "leg_swap_every", "forearm_reset_every", "inner_edges",
                  "init_slice", "appearance_delay"):
            v = getattr(self, n)
            if isinstance(v, bool) or not isinstance(v, int) or v < 0:
                raise ConfigError(source, f"{prefix}.{n}", "an integer >= 0 (0: off)", v)
        for n in ("particles", "iterations", "init_particles", "init_iterations", "init_rounds",
                  "init_headings", "lost_frames", "init_min_cameras", "appearance_samples",
                  "appearance_min_samples"):
            positive_int(n)
        for n in ("w", "c1", "c2", "w1", "w2", "fps", "velocity_clamp", "velocity_init", "motion_gain", "joint_motion_gain",
                  "lost_fitness", "init_scale_margin", "wide_scale", "limb_reset_scale", "adaptive_spread",
                  "appearance", "forearm_margin"):
            v = getattr(self, n)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not np.isfinite(v) or v < 0:
                raise ConfigError(source, f"{prefix}.{n}", "a finite number >= 0", v)
        if (isinstance(self.inner_cones, str) or not isinstance(self.inner_cones, (list, tuple))
                or not set(self.inner_cones) <= set(SEGMENTS)):
            raise ConfigError(source, f"{prefix}.inner_cones", f"a list of cones among {', '.join(SEGMENTS)}",
                              self.inner_cones)
        if isinstance(self.adaptive_max, bool) or not isinstance(self.adaptive_max, (int, float)) \
                or not self.adaptive_max >= 1.0:
            raise ConfigError(source, f"{prefix}.adaptive_max", "a factor >= 1", self.adaptive_max)
        if (isinstance(self.appearance_cones, str) or not isinstance(self.appearance_cones, (list, tuple))
                or not set(self.appearance_cones) <= set(SEGMENTS)):
            raise ConfigError(source, f"{prefix}.appearance_cones", f"a list of cones among {', '.join(SEGMENTS)}",
                              self.appearance_cones)
        for n, ok, expected in (("appearance_tau", lambda v: 0.0 < v <= 1.0, "a number in (0, 1]"),
                                ("appearance_update", lambda v: 0.0 <= v <= 1.0, "a rate in [0, 1]"),
                                ("trunk_coupling", lambda v: 0.0 <= v <= 1.0, "a number in [0, 1]"),
                                ("hip_coupling", lambda v: 0.0 <= v <= 1.0, "a number in [0, 1]")):
            v = getattr(self, n)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not ok(v):
                raise ConfigError(source, f"{prefix}.{n}", expected, v)
        c = self.coverage
        if isinstance(c, bool) or not isinstance(c, (int, float)) or not 0.0 <= c <= 1.0:
            raise ConfigError(source, f"{prefix}.coverage", "a share between 0 and 1", c)
        f = self.limb_reset_fraction
        if isinstance(f, bool) or not isinstance(f, (int, float)) or not 0.0 < f <= 1.0:
            raise ConfigError(source, f"{prefix}.limb_reset_fraction", "a probability in (0, 1]", f)
        if not isinstance(self.limb_reset_uniform, bool):
            raise ConfigError(source, f"{prefix}.limb_reset_uniform", "true or false", self.limb_reset_uniform)
        if self.fps <= 0:
            raise ConfigError(source, f"{prefix}.fps", "a frame rate > 0", self.fps)
        if not isinstance(self.speed, dict) or set(self.speed) - set(GROUPS):
            raise ConfigError(source, f"{prefix}.speed", f"a mapping with keys among {GROUPS}", self.speed)
        for g, v in self.speed.items():
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not v > 0:
                raise ConfigError(source, f"{prefix}.speed.{g}", "a speed > 0", v)

    def edge_params(self) -> dict:
        """The edge term's PSOParams fields: inner-edge samples per side and the cone bit mask."""
        return {"inner_edges": int(self.inner_edges),
                "inner_cones": cone_mask(self.inner_cones)}

    def sigma(self) -> np.ndarray:
        speeds = {**TrackerConfig().speed, **self.speed}
        return np.array([speeds[g] / self.fps for g in DOF_GROUPS])


def cone_mask(names) -> int:
    """The bit mask of the named cones (trackerd.model.body.SEGMENTS; bit s: SEGMENTS[s])."""
    return sum(1 << SEGMENTS.index(n) for n in set(names))


def group_mask(names) -> np.ndarray:
    """The (26,) 0/1 mask of the DOFs in the named groups (STAGE_GROUPS); ValueError otherwise."""
    groups = np.array(DOF_GROUPS)
    mask = np.zeros(NDOF)
    for n in names:
        if n in LIMBS:
            side = LIMBS[n][:2]
            limb = "arms" if n.endswith("arm") else "legs"
            mask[[i for i, d in enumerate(DOF_NAMES) if groups[i] == limb and d.startswith(side)]] = 1.0
        elif n in GROUPS:
            mask[groups == n] = 1.0
        else:
            raise ValueError(f"stage groups among {', '.join(STAGE_GROUPS)} (got {n!r})")
    return mask


def edge_cue_warning(cfg: TrackerConfig, edge_method: str) -> str | None:
    """A warning (or None) for a tracker with inner edges (``cfg.inner_edges`` > 0) fed observations
    whose edge maps hold the silhouette's boundary only (processing ``edge_method`` "silhouette"):
    the inner samples of an arm in front of the torso then find no edge, so the edge term counts
    against every such arm."""
    if cfg.inner_edges > 0 and edge_method == "silhouette":
        return (f"tracker.inner_edges is {cfg.inner_edges} but processing edge_method is 'silhouette': the "
                "inner-edge samples need edges inside the silhouette; use edge_method 'silhouette+canny' "
                "(the default) or set tracker.inner_edges to 0 (the paper's fitness)")
    return None


def cooperative_masks(groups) -> np.ndarray:
    """The (G, 26) DOF masks of a cooperative stage's G particle groups (group_mask each)."""
    return np.stack([group_mask(g) for g in groups])


def schedule_stages(schedule, iterations: int, cooperative_groups=None):
    """PSO stages for a schedule: None (flat) or [(iterations, DOF mask), ...].

    hierarchical: the first half of the iterations searches the trunk (position, orientation, spine,
    head) and the legs with the arms held; the second half the arms and the spine with the rest held.
    cooperative: one stage of all the iterations in which particle groups search
    ``cooperative_groups`` (TrackerConfig's by default: two) side by side: its mask is (G, 26).
    A list [[n1, groups1], [n2, groups2], ...]: stage i runs n_i iterations over the named groups
    (STAGE_GROUPS) with the other DOFs held, or, where groups_i is a list of 2 to MAX_GROUPS lists of
    groups, as a cooperative stage of those; the n_i must sum to ``iterations``, so the budget per frame
    stays particles x iterations evaluations.
    """
    if not isinstance(schedule, str):
        stages = []
        for st in schedule:
            if (not isinstance(st, (list, tuple)) or len(st) != 2 or isinstance(st[0], bool)
                    or not isinstance(st[0], int) or st[0] < 1 or not isinstance(st[1], (list, tuple)) or not st[1]):
                raise ValueError(f"stages [iterations >= 1, [groups]] (got {st!r})")
            groups = st[1]
            if all(isinstance(g, (list, tuple)) for g in groups):
                if not 2 <= len(groups) <= MAX_GROUPS or not all(groups):
                    raise ValueError(f"a cooperative stage's groups: two to {MAX_GROUPS} non-empty lists "
                                     f"(got {groups!r})")
                stages.append((st[0], cooperative_masks(groups)))
            else:
                stages.append((st[0], group_mask(groups)))
        if not stages or sum(n for n, _ in stages) != iterations:
            raise ValueError(f"stages whose iterations sum to {iterations} (got {[n for n, _ in stages]})")
        return stages
    if schedule == "cooperative":
        groups = TrackerConfig().cooperative_groups if cooperative_groups is None else cooperative_groups
        return [(iterations, cooperative_masks(groups))]
    if schedule == "flat" or iterations < 2:
        return None
    first = group_mask(["position", "orientation", "spine", "legs"])
    second = group_mask(["arms", "spine"])
    n1 = (iterations + 1) // 2
    return [(n1, first), (iterations - n1, second)]


def prior_weights(pose_prior: dict) -> np.ndarray | None:
    """TrackerConfig.pose_prior as PSOParams.prior: the (26,) weights, or None where there are none."""
    if not any(float(v) > 0.0 for v in pose_prior.values()):
        return None
    w = np.zeros(NDOF)
    for n, v in pose_prior.items():
        w[DOF_INDEX[n]] = float(v)
    return w


def stage_cones(stages) -> list[int] | None:
    """Per stage of a schedule (schedule_stages), the bit mask of the cones the appearance term
    samples there: every cone in a stage that searches an arm, none in the others. A held arm moves
    with the trunk, so its colour would pull the trunk's and the legs' search towards where the arm
    was (docs/accuracy.md, Session 9). None (the flat schedule): all cones in its one stage."""
    if stages is None:
        return None
    arms = group_mask(["arms"]) > 0
    return [ALL_CONES if np.any(np.asarray(mask).reshape(-1, NDOF)[:, arms] > 0) else 0 for _, mask in stages]


def _init_sigma() -> np.ndarray:
    """Search spread around a neutral pose for the automatic start."""
    s = np.empty(NDOF)
    table = {"position": 0.08, "orientation": 0.15, "spine": 0.15, "arms": 0.6, "legs": 0.35}
    for i, g in enumerate(DOF_GROUPS):
        s[i] = table[g]
    s[DOF_INDEX["root_z"]] = 0.05
    return s


def silhouette_center(cameras: list[Camera], observations: list[Observation], min_cameras: int = 2):
    """Least-squares closest point to the rays through the silhouettes' centroids (or None)."""
    A = np.zeros((3, 3))
    b = np.zeros(3)
    used = 0
    for cam, obs in zip(cameras, observations):
        if not obs.valid:
            continue
        ys, xs = np.nonzero(obs.silhouette)
        if xs.size < 20:
            continue
        d = cam.pixel_rays(np.array([xs.mean(), ys.mean()]))
        o = cam.center
        M = np.eye(3) - np.outer(d, d)
        A += M
        b += M @ o
        used += 1
    if used < min_cameras:
        return None
    return np.linalg.solve(A, b)


def extent_scale(cameras: list[Camera], observations: list[Observation], state, body: BodyDims,
                 min_cameras: int = 2) -> float | None:
    """The body scale the silhouettes ask for: per camera, the silhouette's extent along the image of
    the world's up axis (at the body's root) over the model's (pose ``state`` with ``body``, its
    trapezoids' corners), the median over the cameras; None with fewer than ``min_cameras`` cameras
    where both lie wholly inside the image (a person cut off at the border gives no height).

    The fitness can't tell the scale at the start: a body a few per cent too large covers the pose's
    errors, so fitness-picked scales came out 2-5 % large (docs/accuracy.md, Session 11). The
    extents compare the same pose's outline with the silhouette's, pixel for pixel."""
    quads, ok = project_trapezoids(np.asarray(state, dtype=np.float64)[None], body, cameras)
    root = np.asarray(state, dtype=np.float64)[:3]
    ratios = []
    for c, (cam, obs) in enumerate(zip(cameras, observations)):
        if not obs.valid or not ok[0, c].any():
            continue
        ys, xs = np.nonzero(obs.silhouette)
        h, w = obs.silhouette.shape
        if xs.size < 20 or xs.min() == 0 or ys.min() == 0 or xs.max() == w - 1 or ys.max() == h - 1:
            continue
        corners = quads[0, c][ok[0, c]].reshape(-1, 2)
        if corners.min() < 0 or np.any(corners.max(axis=0) > (w, h)):
            continue
        up = cam.project(np.stack([root, root + (0.0, 0.0, 0.5)]))
        d = up[0] - up[1]                 # image direction of "up", pointing down the person
        n = np.linalg.norm(d)
        if not np.isfinite(n) or n < 1e-6:
            continue
        d = d / n
        t_sil = (xs + 0.5) * d[0] + (ys + 0.5) * d[1]
        t_model = corners @ d
        model = t_model.max() - t_model.min()
        if model > 1.0:
            # pixel centres span one pixel less than the area they cover
            ratios.append((t_sil.max() - t_sil.min() + 1.0) / model)
    if len(ratios) < min_cameras:
        return None
    return float(np.median(ratios))


def flipped_pose(state: np.ndarray) -> np.ndarray:
    """The front/back mirror hypothesis: heading turned by pi, left and right limbs swapped,
    forward flexion of shoulders and hips negated, twists negated."""
    s = np.asarray(state, dtype=np.float64).copy()
    out = s.copy()
    out[DOF_INDEX["root_yaw"]] = (s[DOF_INDEX["root_yaw"]] + 2 * np.pi) % (2 * np.pi) - np.pi
    out[DOF_INDEX["root_pitch"]] = -s[DOF_INDEX["root_pitch"]]
    out[DOF_INDEX["torso_flex"]] = -s[DOF_INDEX["torso_flex"]]
    for a, b in (("l_shoulder", "r_shoulder"), ("l_hip", "r_hip")):
        for dof, sign in (("flex", -1.0), ("abd", 1.0), ("twist", -1.0)):
            out[DOF_INDEX[f"{a}_{dof}"]] = sign * s[DOF_INDEX[f"{b}_{dof}"]]
            out[DOF_INDEX[f"{b}_{dof}"]] = sign * s[DOF_INDEX[f"{a}_{dof}"]]
    for a, b in (("l_elbow_flex", "r_elbow_flex"), ("l_knee_flex", "r_knee_flex")):
        out[DOF_INDEX[a]], out[DOF_INDEX[b]] = s[DOF_INDEX[b]], s[DOF_INDEX[a]]
    return np.clip(out, DOF_LOWER, DOF_UPPER)


class Tracker:
    """Tracks one person through frame sets of observations (see the module docstring)."""

    def __init__(self, cameras: list[Camera], body: str | BodyDims = "auto",
                 config: TrackerConfig | None = None, device: str = "cpu"):
        self.cameras = list(cameras)
        self.config = config or TrackerConfig()
        self.config.validate()
        self.device = device
        # "auto": the automatic start picks the preset and its scale; a preset name: only the scale;
        # BodyDims: exactly these dimensions
        self.body_mode = "auto" if body == "auto" else "fixed" if isinstance(body, BodyDims) else "preset"
        self.body = body if isinstance(body, BodyDims) else get_body("medium" if body == "auto" else body)
        cfg = self.config
        sigma = cfg.sigma()
        motion = np.zeros(NDOF)
        motion[:] = cfg.joint_motion_gain
        motion[:3] = cfg.motion_gain
        stages = schedule_stages(cfg.schedule, cfg.iterations, cfg.cooperative_groups)
        self.params = PSOParams(w=cfg.w, c1=cfg.c1, c2=cfg.c2, w1=cfg.w1, w2=cfg.w2, coverage=cfg.coverage, sigma=sigma,
                                sigma_v=cfg.velocity_init * sigma, vmax=cfg.velocity_clamp * sigma, motion=motion,
                                adaptive_spread=cfg.adaptive_spread, adaptive_max=cfg.adaptive_max,
                                wide_every=cfg.wide_every, wide_scale=cfg.wide_scale, trunk_coupling=cfg.trunk_coupling,
                                hip_coupling=cfg.hip_coupling,
                                rest=neutral_pose(self.body), prior=prior_weights(cfg.pose_prior),
                                reset_every=cfg.limb_reset_every,
                                reset_scale=cfg.limb_reset_scale, reset_uniform=cfg.limb_reset_uniform,
                                reset_fraction=cfg.limb_reset_fraction,
                                swap_every=cfg.leg_swap_every,
                                forearm_every=cfg.forearm_reset_every, forearm_margin=cfg.forearm_margin,
                                stages=stages, cooperative_share=cfg.cooperative_share,
                                cooperative_context=cfg.cooperative_context, appearance=cfg.appearance,
                                appearance_samples=cfg.appearance_samples, appearance_tau=cfg.appearance_tau,
                                appearance_stage_cones=stage_cones(stages),
                                appearance_cones=cone_mask(cfg.appearance_cones),
                                **cfg.edge_params())
        self.engine = SwarmEngine(self.cameras, self.body, cfg.particles, cfg.iterations, self.params,
                                  device=device, seed=cfg.seed, use_graph=cfg.use_graph)
        self._init_engine: SwarmEngine | None = None
        self._start = None          # the automatic start in progress (init_slice > 0), a generator
        self._start_center = self._start_obs = None
        self.initialized = False
        self.lost_count = 0
        self.last_state: np.ndarray | None = None
        self.appearance: AppearanceModel | None = None   # the cones' colours of the current track
        self._tracked = 0

    # ------------------------------------------------------------------ helpers
    def _obs_arrays(self, observations: list[Observation]):
        """Per-camera maps (references, no copies: the engine copies them once into its staging
        buffers), validity and colour images (None where an observation has none); a missing camera
        gets empty maps, and the kernels ignore it."""
        if len(observations) != len(self.cameras):
            raise ValueError(f"{len(observations)} observations for {len(self.cameras)} cameras")
        h, w = self.engine.height, self.engine.width
        empty_sil = empty_dist = None
        sils, dists, images = [], [], []
        valid = np.zeros(len(observations), np.int32)
        for c, o in enumerate(observations):
            if o.valid:
                if o.silhouette.shape != (h, w) or o.distance.shape != (h, w):
                    raise ValueError(f"camera {c}: observation {o.silhouette.shape} != tracking size {(h, w)}")
                if o.image is not None and o.image.shape != (h, w, 3):
                    raise ValueError(f"camera {c}: observation image {o.image.shape} != tracking size {(h, w, 3)}")
                sils.append(o.silhouette)       # any non-zero pixel is silhouette for the kernels
                dists.append(o.distance)
                images.append(o.image)
                valid[c] = 1
            else:
                if empty_sil is None:
                    empty_sil, empty_dist = np.zeros((h, w), np.uint8), np.ones((h, w), np.float32)
                sils.append(empty_sil)
                dists.append(empty_dist)
                images.append(None)
        return sils, dists, valid, images

    def _get_init_engine(self) -> SwarmEngine:
        if self._init_engine is None:
            cfg = self.config
            sig = _init_sigma()
            params = PSOParams(w=cfg.w, c1=cfg.c1, c2=cfg.c2, w1=cfg.w1, w2=cfg.w2, coverage=cfg.coverage, sigma=sig,
                               sigma_v=0.25 * sig, vmax=sig, motion=np.zeros(NDOF), **cfg.edge_params())
            self._init_engine = SwarmEngine(self.cameras, self.body, cfg.init_particles, cfg.init_iterations,
                                            params, device=self.device, seed=cfg.seed + 1, use_graph=cfg.use_graph)
        return self._init_engine

    def _search(self, eng: SwarmEngine, body: BodyDims, start: np.ndarray, rounds: int, sigma_scale=1.0):
        eng.set_body(body)
        sig = _init_sigma() * sigma_scale
        eng.set_sampling(sigma=sig, sigma_v=0.25 * sig, vmax=sig)
        eng.set_center(start)
        best = None
        for _ in range(rounds):
            r = eng.run_frame()
            if best is None or r.fitness <= best.fitness:
                best = r
        eng.set_center(best.state)
        return best

    def _start_searches(self, eng: SwarmEngine, center_of, observations_of):
        """The automatic start as a sequence of short searches on the init engine, with whatever
        observations it holds: yields (best FrameResult so far, its body) after each search and
        returns the final (FrameResult, body). ``center_of()`` gives the person's latest position,
        ``observations_of()`` the latest observations."""
        cfg = self.config
        bodies = [get_body(n) for n in cfg.init_bodies] if self.body_mode == "auto" else [self.body]
        best, best_body = None, None
        for body in bodies:
            for h in range(cfg.init_headings):
                yaw = -np.pi + (h + 0.5) * 2 * np.pi / cfg.init_headings
                center = center_of()
                start = neutral_pose(body, center[0], center[1], yaw)
                r = self._search(eng, body, start, cfg.init_rounds)
                if best is None or r.fitness < best.fitness:
                    best, best_body = r, body
                yield best, best_body
        # front/back: cones are symmetric about their axes, so a body turned by a half turn with
        # mirrored limbs casts nearly the same silhouettes; only knees and elbows (which bend one
        # way) tell them apart. Give both the same polishing search and keep the better.
        flip = self._search(eng, best_body, flipped_pose(best.state), cfg.init_rounds, sigma_scale=0.5)
        yield best, best_body
        keep = self._search(eng, best_body, best.state, cfg.init_rounds, sigma_scale=0.5)
        best = flip if flip.fitness < keep.fitness else keep
        yield best, best_body
        # a short polish of the chosen pose, then the scale (TrackerConfig.init_scale): "extent" scales
        # the body to the silhouettes' height and polishes again; "fitness" gives the scaled variants
        # the same short search from the same pose, and a variant must beat the preset by a margin
        r = self._search(eng, best_body, best.state, cfg.init_rounds, sigma_scale=0.3)
        if r.fitness < best.fitness:
            best = r
        if self.body_mode == "fixed":
            return best, best_body
        if cfg.init_scale == "extent":
            base, factor = best_body, 1.0
            for _ in range(2):      # the pose fitted to a wrong body makes up for part of it: twice
                s = extent_scale(self.cameras, observations_of(), best.state, best_body, cfg.init_min_cameras)
                if s is None or abs(s - 1.0) < 0.005:
                    break
                yield best, best_body
                s = float(np.clip(factor * s, 1.0 - cfg.init_scale_range, 1.0 + cfg.init_scale_range)) / factor
                factor *= s
                body = base.scaled(factor, name=f"{base.name}x{factor:.3f}")
                start = best.state.copy()
                start[DOF_INDEX["root_z"]] *= s   # the feet stay on the floor
                best, best_body = self._search(eng, body, start, cfg.init_rounds, sigma_scale=0.3), body
        else:
            base, base_fit = best_body, best.fitness
            for s in cfg.init_scales:
                yield best, best_body
                body = base.scaled(s, name=f"{base.name}x{s:.2f}")
                start = best.state.copy()
                start[DOF_INDEX["root_z"]] *= s   # the feet stay on the floor
                r = self._search(eng, body, start, cfg.init_rounds, sigma_scale=0.3)
                if r.fitness < min(best.fitness, base_fit * (1.0 - cfg.init_scale_margin)):
                    best, best_body = r, body
        return best, best_body

    def initialize(self, sils, dists, valid, observations) -> tuple | None:
        """Automatic start on this frame: (FrameResult, body, finished), or None when the person can't
        be located. With ``init_slice`` > 0 each frame runs at most that many of the start's searches
        on its own observations, so no frame waits for the whole start (the daemon's worst-case
        latency); until the last one, ``finished`` is False and the result is the best so far."""
        cfg = self.config
        center = silhouette_center(self.cameras, observations, cfg.init_min_cameras)
        if center is None:
            self._start = None      # the person is gone: a later start begins again
            return None
        eng = self._get_init_engine()
        eng.set_observations(sils, dists, valid)
        self._start_center, self._start_obs = center, observations
        if self._start is None:
            self._start = self._start_searches(eng, lambda: self._start_center, lambda: self._start_obs)
        n = 0
        while cfg.init_slice == 0 or n < cfg.init_slice:
            try:
                best, body = next(self._start)
            except StopIteration as done:
                self._start = None
                return (*done.value, True)
            n += 1
        return best, body, False

    def adopt(self, state) -> None:
        """Go on from ``state`` (a pose of this frame found elsewhere, e.g. another pass over the
        recording) as if this frame's search had found it; the motion model restarts from rest."""
        state = np.asarray(state, dtype=np.float64)
        self.engine.set_center(state)
        self.last_state = state
        self.engine.reset_spread()

    def start_at(self, state, body: BodyDims, appearance: AppearanceModel | None = None) -> None:
        """Begin tracking from ``state`` with ``body``: the end of the automatic start, or a backward
        pass from where the forward pass ended (``appearance``: the forward track's cone colours;
        else the track has none until :meth:`learn_appearance`)."""
        self.body = body
        self.engine.set_body(body)
        self._set_appearance(appearance)
        self.initialized = True
        self.lost_count = 0
        self._tracked = 0           # frames tracked since (TrackerConfig.appearance_delay)
        self._start = None
        self.adopt(state)

    def _set_appearance(self, model: AppearanceModel | None) -> None:
        self.appearance = model
        if self.config.appearance > 0:
            if model is None:
                self.engine.set_appearance(np.zeros((NSEG, 3)), np.zeros(NSEG, bool))
            else:
                self.engine.set_appearance(model.colours, model.enabled)

    def learn_appearance(self, state, observations: list[Observation]) -> AppearanceModel | None:
        """With the appearance term on: the cones' colours seen with ``state`` in ``observations``,
        the track's model from now on (followed at ``appearance_update`` once there is one)."""
        cfg = self.config
        if cfg.appearance <= 0:
            return None
        seen = appear.learn(state, self.body, self.cameras, [o.image if o.valid else None for o in observations],
                            [o.silhouette for o in observations], cfg.appearance_samples,
                            min_samples=cfg.appearance_min_samples)
        model = seen if self.appearance is None else appear.follow(self.appearance, seen, cfg.appearance_update)
        self._set_appearance(model)
        return model

    def reset(self) -> None:
        self.initialized = False
        self.lost_count = 0
        self.last_state = None
        self._start = None

    def _inside_volume(self, state) -> bool:
        lo, hi = np.asarray(self.config.volume_min), np.asarray(self.config.volume_max)
        return bool(np.all(np.isfinite(state)) and np.all(state[:3] >= lo) and np.all(state[:3] <= hi))

    # --------------------------------------------------------------------- step
    def step(self, observations: list[Observation], frame: int = 0) -> PoseEstimate:
        t0 = time.perf_counter()
        sils, dists, valid, images = self._obs_arrays(observations)
        ncam = len(self.cameras)
        if not self.initialized:
            found = self.initialize(sils, dists, valid, observations)
            if found is None:
                state = self.last_state if self.last_state is not None else neutral_pose(self.body)
                return self._estimate(frame, state, 1.0, np.full(ncam, np.nan), np.full(ncam, np.nan),
                                      "initializing", [], t0)
            res, body, finished = found
            if not finished:        # a sliced start still going on: its best pose so far
                return self._masked(frame, res, valid, "initializing", t0, body=body)
            self.start_at(res.state, body)
            model = self.learn_appearance(res.state, observations) if self.config.appearance_delay == 0 else None
            log.info("frame %d: initialised (body %s, fitness %.3f%s)", frame, body.name, res.fitness,
                     f", colours of {model.describe()}" if model is not None else "")
            return self._masked(frame, res, valid, "initializing", t0)
        self.engine.set_observations(sils, dists, valid, images)
        res = self.engine.run_frame()
        state = res.state
        status = "tracking"
        yaw = state[DOF_INDEX["root_yaw"]]
        if abs(yaw) > np.pi and np.isfinite(yaw):   # keep the heading inside the limits
            wrapped = state.copy()
            wrapped[DOF_INDEX["root_yaw"]] = (yaw + np.pi) % (2 * np.pi) - np.pi
            self.engine.set_center(wrapped)
            state = wrapped
            res.state = state
        bad = (not np.isfinite(res.fitness)) or not self._inside_volume(state)
        if res.fitness > self.config.lost_fitness:
            self.lost_count += 1
        else:
            self.lost_count = 0
        if bad or self.lost_count >= self.config.lost_frames:
            status = "lost"
            log.warning("frame %d: track lost (fitness %.3f, pose %s); re-initialising", frame, res.fitness,
                        "invalid" if bad else "valid")
            held = self.last_state          # read before reset() forgets it
            self.reset()                    # the next start's start_at -> adopt resets the spread
            if bad:
                state = held if held is not None else state
                res.state = np.nan_to_num(state)
        else:
            self.last_state = state
            cfg = self.config
            self._tracked += 1
            if self._tracked >= cfg.appearance_delay and (cfg.appearance_update > 0
                                                         or self._tracked == cfg.appearance_delay):
                self.learn_appearance(state, observations)
        return self._masked(frame, res, valid, status, t0)

    def _masked(self, frame, res, valid, status, t0, body=None):
        cf = np.where(valid > 0, res.camera_fitness, np.nan)
        ci = np.where(valid > 0, res.camera_iou, np.nan)
        return self._estimate(frame, res.state, res.fitness, cf, ci, status, list(res.history), t0, body)

    def _estimate(self, frame, state, fit, cam_fit, cam_iou, status, history, t0, body=None) -> PoseEstimate:
        state = np.asarray(state, dtype=np.float64)
        body = body or self.body
        joints = forward_kinematics(state, body).joints
        return PoseEstimate(frame=int(frame), state=state, joints=joints, fitness=float(fit),
                            camera_fitness=[float(v) for v in cam_fit], camera_overlap=[float(v) for v in cam_iou],
                            tracking_state=status, body=body.name, iterations=self.config.iterations,
                            particles=self.config.particles, gbest_history=[float(h) for h in history],
                            timings={"pso": (time.perf_counter() - t0) * 1000.0})
