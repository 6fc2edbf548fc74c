"""What the tracker can be told: :class:`TrackerConfig`, the ``tracker`` section of the configuration.

The top level holds what a rig's user has a reason to set (the particle budget, the seed, the frame
rate, the capture volume, the schedule); ``advanced`` holds the algorithm's tuned constants, used
by the engine under the same names (trackerd.track.engine reads them from this record). Documented
key by key in docs/configuration.md. Importing this module imports no GPU stack.
"""
from __future__ import annotations

from typing import Annotated, Literal

import numpy as np
from msgspec import Meta, Struct, field, structs

from trackerd import schema
from trackerd.model.body import DOF_GROUPS, DOF_INDEX, DOF_NAMES, NDOF, SEGMENTS

__all__ = ["TrackerConfig", "AdvancedConfig", "Speeds", "paper_config", "group_mask", "cooperative_masks",
           "prior_weights", "edge_cue_warning", "INNER_CONES", "GROUPS", "STAGE_GROUPS"]

GROUPS = ("position", "orientation", "spine", "arms", "legs")
# the groups a cooperative particle group may search: the DOF groups and the single limbs
LIMBS = {"l_arm": "l_shoulder_", "r_arm": "r_shoulder_", "l_leg": "l_hip_", "r_leg": "r_hip_"}
STAGE_GROUPS = GROUPS + tuple(LIMBS)
GroupName = Literal["position", "orientation", "spine", "arms", "legs", "l_arm", "r_arm", "l_leg", "r_leg"]
PriorDof = Literal[tuple(n for n in DOF_NAMES if n not in ("root_x", "root_y", "root_z", "root_yaw"))]  # type: ignore[valid-type]

NonNegative = Annotated[float, Meta(ge=0.0)]
Positive = Annotated[float, Meta(gt=0.0)]
Unit = Annotated[float, Meta(ge=0.0, le=1.0)]
Count = Annotated[int, Meta(ge=1)]
EveryNth = Annotated[int, Meta(ge=0)]           # every n-th particle; 0: none

# the cones whose sides in front of another cone the edge term samples (kernels/fitness.py inner_sample):
# the arms, whose silhouette inside the torso's tells nothing
INNER_CONES = sum(1 << SEGMENTS.index(n) for n in ("l_upper_arm", "l_lower_arm", "r_upper_arm", "r_lower_arm"))


class Speeds(Struct, forbid_unknown_fields=True, kw_only=True):
    """Expected speed of each DOF group (m/s for the position, rad/s for the angles); the swarm's
    spread around the predicted pose is speed / fps."""

    position: Positive = 0.25
    """The pelvis's position, m/s."""
    orientation: Positive = 0.6
    """The pelvis's heading, pitch and roll, rad/s."""
    spine: Positive = 0.5
    """The torso's and the head's angles, rad/s."""
    arms: Positive = 2.0
    """The shoulders' and elbows' angles, rad/s."""
    legs: Positive = 1.5
    """The hips' and knees' angles, rad/s."""


class AdvancedConfig(Struct, forbid_unknown_fields=True, kw_only=True):
    """The algorithm's tuned constants (``tracker.advanced``)."""

    # --- PSO (inertia, cognitive and social pull) and the fitness exponents
    w: NonNegative = 0.5
    """Inertia of a particle's velocity."""
    c1: NonNegative = 1.0
    """Pull towards the particle's own best pose."""
    c2: NonNegative = 2.0
    """Pull towards the swarm's (its group's) best pose."""
    w1: NonNegative = 1.0
    """Exponent of the silhouette overlap term f1."""
    w2: NonNegative = 1.0
    """Exponent of the edge term f2."""
    # --- sampling around the predicted pose
    speed: Speeds = field(default_factory=Speeds)
    """Expected speed per DOF group (position, orientation, spine, arms, legs); the spread around the
    predicted pose is speed / fps."""
    adaptive_spread: NonNegative = 1.0
    """Each DOF's spread is max(sigma, adaptive_spread x its change over the last frame) (0: off)."""
    adaptive_max: Annotated[float, Meta(ge=1.0)] = 3.0
    """At most this many times sigma."""
    velocity_clamp: NonNegative = 1.0
    """|v| <= velocity_clamp x sigma."""
    velocity_init: NonNegative = 0.25
    """Initial velocity spread, in sigma."""
    motion_gain: NonNegative = 0.7
    """Constant-velocity prediction of the root position (0: none, 1: full)."""
    joint_motion_gain: NonNegative = 0.5
    """The same for the angles."""
    wide_every: EveryNth = 4
    """Every n-th particle samples wide_scale times further."""
    wide_scale: NonNegative = 3.0
    """The wide particles' spread, in sigma."""
    trunk_coupling: Unit = 1.0
    """The spine moves relative to the pelvis's orientation (1) or as it is (0)."""
    # --- the cooperative schedule: two particle groups search side by side
    cooperative_groups: Annotated[list[Annotated[list[GroupName], Meta(min_length=1)]],
                                  Meta(min_length=2, max_length=2)] = field(
        default_factory=lambda: [["position", "orientation", "legs"], ["arms", "spine"]])
    """The DOF groups (position, orientation, spine, arms, legs, l_arm, r_arm, l_leg, r_leg) each of
    the two particle groups searches; a DOF neither searches stays at the predicted pose."""
    cooperative_share: Annotated[float, Meta(gt=0.0, lt=1.0)] = 0.4
    """The first group's share of the particles."""
    pose_prior: dict[PriorDof, NonNegative] = field(
        default_factory=lambda: {"torso_twist": 0.05, "l_hip_twist": 0.05, "r_hip_twist": 0.05})
    """Per DOF, the weight (fitness per rad^2) of its squared offset from rest that the swarm adds when
    it compares poses (DOFs the silhouettes hardly hold); the reported fitness is without it."""
    # --- hypotheses that find a lost limb again
    limb_reset_every: EveryNth = 4
    """Every n-th particle re-draws one limb uniformly within its joint limits."""
    forearm_reset_every: EveryNth = 4
    """Every n-th particle re-draws one forearm (shoulder twist and elbow)."""
    forearm_margin: NonNegative = 0.002
    """The fitness by which a forearm hypothesis must beat the rest to be taken."""
    # --- fitness terms beside the paper's
    inner_edges: EveryNth = 8
    """Edge samples per side of an arm cone in front of another cone (needs edges inside the
    silhouette: processing edge_method silhouette+canny); 0: off."""
    appearance: NonNegative = 0.15
    """Exponent of the appearance term f3 (each cone's colour); 0: off (the paper's fitness)."""
    appearance_samples: Count = 8
    """Sample points along each cone (times 3 across)."""
    appearance_tau: Annotated[float, Meta(gt=0.0, le=1.0)] = 0.08
    """Chromaticity tolerance."""
    appearance_min_samples: Count = 8
    """A cone with fewer usable samples at learning time has no colour."""
    appearance_update: Unit = 0.05
    """Rate at which the colours follow the tracked frames (0: learned once per track)."""
    # --- the automatic start
    init_particles: Count = 300
    """Particles of the automatic start's swarm."""
    init_iterations: Count = 10
    """PSO iterations per round of the automatic start."""
    init_rounds: Count = 2
    """PSO frames per heading hypothesis."""
    init_headings: Count = 8
    """Headings (evenly around the vertical) the start tries per body."""
    init_bodies: tuple[str, ...] = ("xsmall", "small", "medium", "large")
    """Body presets the start compares (body: auto)."""
    init_scale_range: Annotated[float, Meta(ge=0.0, lt=1.0)] = 0.15
    """The body's scale to the silhouettes' height within 1 +- this."""
    init_min_cameras: Count = 2
    """Cameras that must see a silhouette before the start runs."""
    init_slice: EveryNth = 0
    """At most this many of the start's searches per frame (0: all at once)."""
    # --- the subject's own body (trackerd.track.bodyfit)
    body_fit_rounds: Annotated[int, Meta(ge=0, le=8)] = 2
    """Fits of the body's proportions to the first tracked frames (each on its own window); 0: the
    start's scaled preset is kept. Only with body "auto" or a preset name (not given dimensions)."""
    body_fit_window: Annotated[int, Meta(ge=2, le=64)] = 8
    """Tracked frames per fit."""
    body_fit_spacing: Count = 3
    """Every n-th tracked frame joins the window (poses that differ fit better)."""
    body_fit_range: Annotated[float, Meta(gt=0.0, le=0.5)] = 0.2
    """Each proportion within 1 +- this of the start's body."""
    body_fit_population: Annotated[int, Meta(ge=8)] = 48
    """Candidate bodies per generation of the fit."""
    body_fit_generations: Count = 8
    """Generations of the fit's search."""
    body_fit_slice: Annotated[int, Meta(ge=0)] = 2
    """Launches of the fit per tracked frame (each scores one window frame's candidates), so the fit
    runs beside the tracking; 0: the whole fit in the frame that fills the window."""
    # --- the budget the daemon chooses (budget: auto)
    budget_share: Annotated[float, Meta(gt=0.0, le=1.0)] = 0.5
    """The share of the frame period the PSO may take with ``budget: auto``."""
    # --- lost track
    lost_fitness: NonNegative = 0.6
    """A frame whose best fitness is above this counts towards a lost track."""
    lost_frames: Count = 3
    """That many such frames in a row: the track is lost and the automatic start runs again."""


class TrackerConfig(Struct, forbid_unknown_fields=True, kw_only=True):
    """The ``tracker`` section (docs/configuration.md)."""

    particles: Count = 300
    """Pose hypotheses per frame."""
    iterations: Count = 10
    """PSO iterations per frame."""
    seed: Annotated[int, Meta(ge=0, lt=2**31)] = 0
    """The swarm's random seed (the same seed and inputs give the same poses)."""
    fps: Positive = 25.0
    """The recording's frame rate (the offline tracker and the replay take the recording's)."""
    budget: Literal["fixed", "auto"] = "fixed"
    """fixed: ``particles`` x ``iterations``; auto: the daemon on a CUDA device takes the largest budget
    of trackerd.track.budget.LADDER whose frame time fits ``advanced.budget_share`` of the frame
    period (measured at start-up, logged and announced in the meta message)."""
    schedule: Literal["cooperative", "flat"] = "cooperative"
    """flat: the paper's single swarm over all DOFs; cooperative: two particle groups search side by
    side all the iterations (advanced.cooperative_groups)."""
    volume_min: tuple[float, float, float] = (-10.0, -10.0, 0.2)
    """The capture volume (m, world frame) the pelvis must stay in, else the track is lost."""
    volume_max: tuple[float, float, float] = (10.0, 10.0, 2.5)
    """The capture volume's upper corner (m)."""
    advanced: AdvancedConfig = field(default_factory=AdvancedConfig)

    def __post_init__(self):
        if any(a >= b for a, b in zip(self.volume_min, self.volume_max)):
            raise ValueError("volume_min: a corner below volume_max on every axis")

    @classmethod
    def from_dict(cls, d: dict | None, source=None, prefix: str = "tracker") -> "TrackerConfig":
        """The section from plain data (parsed YAML or JSON); ConfigError naming the key otherwise."""
        return schema.convert(d or {}, cls, source=source, prefix=prefix)

    def to_dict(self) -> dict:
        return schema.to_builtins(self)

    def replace(self, advanced: dict | None = None, **top) -> "TrackerConfig":
        """A copy with top-level fields and ``advanced`` fields replaced."""
        out = structs.replace(self, **top)
        if advanced:
            out = structs.replace(out, advanced=structs.replace(out.advanced, **advanced))
        return out

    def sigma(self) -> np.ndarray:
        """(26,) re-diversification spread per DOF: the group's speed over the frame rate."""
        speeds = schema.to_builtins(self.advanced.speed)
        return np.array([speeds[g] / self.fps for g in DOF_GROUPS])


def paper_config(particles: int = 300, iterations: int = 10, **advanced) -> TrackerConfig:
    """The paper's tracker: one flat swarm (inertia 0.7, both pulls 1.5), the fitness of silhouette
    overlap and outline edges alone, no hypotheses beside the swarm's own (``trackerd bench``)."""
    base = dict(w=0.7, c1=1.5, c2=1.5, adaptive_spread=0.0, wide_every=0, trunk_coupling=0.0, pose_prior={},
                limb_reset_every=0, forearm_reset_every=0, inner_edges=0, appearance=0.0)
    base.update(advanced)
    return TrackerConfig(particles=particles, iterations=iterations, schedule="flat",
                         advanced=AdvancedConfig(**base))


def group_mask(names) -> np.ndarray:
    """The (26,) 0/1 mask of the DOFs in the named groups (STAGE_GROUPS)."""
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
            raise ValueError(f"groups among {', '.join(STAGE_GROUPS)} (got {n!r})")
    return mask


def cooperative_masks(groups) -> np.ndarray:
    """The (2, 26) DOF masks of the cooperative schedule's two particle groups."""
    return np.stack([group_mask(g) for g in groups])


def prior_weights(pose_prior: dict) -> np.ndarray:
    """``advanced.pose_prior`` as the (26,) weights the kernels take (zeros where there are none)."""
    w = np.zeros(NDOF)
    for n, v in pose_prior.items():
        w[DOF_INDEX[n]] = float(v)
    return w


def edge_cue_warning(cfg: TrackerConfig, edge_method: str) -> str | None:
    """A warning (or None) for a tracker with inner edges fed observations whose edge maps hold the
    silhouette's boundary only (processing ``edge_method`` "silhouette"): the inner samples of an arm
    in front of the torso then find no edge, so the edge term counts against every such arm."""
    if cfg.advanced.inner_edges > 0 and edge_method == "silhouette":
        return (f"tracker.advanced.inner_edges is {cfg.advanced.inner_edges} but processing edge_method is "
                "'silhouette': the inner-edge samples need edges inside the silhouette; use edge_method "
                "'silhouette+canny' (the default) or set tracker.advanced.inner_edges to 0 (the paper's fitness)")
    return None
