"""The subject's own body: segment lengths, widths and girths fitted to the silhouettes of several
tracked frames.

The automatic start picks the closest preset and scales it to the silhouettes' height; people differ
from every preset in their proportions (a longer shank, narrower hips). After the first frames of a
track the tracker hands a window of tracked frames (pose and observations) to :func:`fit_body`, which
searches the body's proportions with the poses held: each candidate is a vector of scale factors of
the parameter groups in :data:`FIT_GROUPS` (plus a shift of the pelvis's height shared by the frames,
since a longer leg carries the pelvis higher), scored by the mean fitness of the window's poses
with that body. One launch scores a whole generation on one frame (each particle carries its own
body: :meth:`SwarmEngine.evaluate_bodies`). The search is a cross-entropy method in log-scale with
the factors bounded to ``1 ± range`` of the start's body and a weak pull towards it, so a proportion
the silhouettes do not show stays where it was. Tracking then goes on with the fitted body and the
poses adapt to it; a second fit on a later window refines it (``advanced.body_fit_rounds``). The
tracker spreads a fit over frames, ``advanced.body_fit_slice`` launches a frame (:func:`fit_steps`),
so no frame waits for a whole fit.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from trackerd.model.body import DIM_FIELDS, DOF_INDEX, BodyDims

__all__ = ["FIT_GROUPS", "FitFrame", "BodyFit", "fit_body", "fit_steps", "apply_scales"]

# parameter group -> the BodyDims fields it scales (left and right share their dimensions)
FIT_GROUPS: dict[str, tuple[str, ...]] = {
    "upper_arm": ("upper_arm_len",),
    "lower_arm": ("lower_arm_len",),
    "upper_leg": ("upper_leg_len",),
    "lower_leg": ("lower_leg_len", "ankle_height"),
    "torso": ("torso_len", "pelvis_len", "pelvis_below"),
    "head": ("head_len", "head_r1", "head_r2"),
    "hip_width": ("hip_half_width",),
    "shoulder_width": ("shoulder_half_width", "shoulder_drop"),
    "trunk_girth": ("pelvis_r1", "pelvis_r2", "torso_r1", "torso_r2"),
    "limb_girth": ("upper_arm_r1", "upper_arm_r2", "lower_arm_r1", "lower_arm_r2",
                   "upper_leg_r1", "upper_leg_r2", "lower_leg_r1", "lower_leg_r2"),
}
GROUPS = list(FIT_GROUPS)
_FIELD_INDEX = {name: i for i, name in enumerate(DIM_FIELDS)}
_ROOT_Z = DOF_INDEX["root_z"]


@dataclass
class FitFrame:
    """One tracked frame of the window: its pose and the observations it was tracked on, either as
    host arrays or as the engine's kept-observation slot (SwarmEngine.keep_observations: the
    tracker's window stays on the device)."""

    state: np.ndarray                   # (26,)
    sils: list | None = None
    dists: list | None = None
    valid: np.ndarray | None = None     # (C,) int32
    images: list | None = None          # colour images (the appearance term), None where a camera has none
    slot: int | None = None             # the engine's slot holding them, in place of the arrays


@dataclass
class BodyFit:
    """The outcome of one fit: the fitted body, the pelvis height shift (m) that goes with it, the
    scale factor of each parameter group against the start's body, and the window's mean fitness
    with the start's body and with the fitted one."""

    body: BodyDims
    dz: float
    scales: dict[str, float]
    fitness_before: float
    fitness_after: float


def apply_scales(body: BodyDims, scales: np.ndarray, name: str | None = None) -> BodyDims:
    """``body`` with each group of :data:`FIT_GROUPS` scaled by its factor (``scales`` in GROUPS order)."""
    vec = body.as_vector().copy()
    for g, s in zip(GROUPS, np.asarray(scales, dtype=np.float64)):
        for f in FIT_GROUPS[g]:
            vec[_FIELD_INDEX[f]] *= s
    vals = dict(zip(DIM_FIELDS, (float(v) for v in vec)))
    vals["height"] = body.height
    out = dataclasses.replace(body, name=name or body.name, **vals)
    return dataclasses.replace(out, height=out.model_height())


def _vectors(body: BodyDims, log_scales: np.ndarray) -> np.ndarray:
    """(n, len(DIM_FIELDS)) body rows for n candidates' log-scales (n, len(GROUPS))."""
    base = body.as_vector()
    rows = np.tile(base, (len(log_scales), 1))
    factors = np.exp(log_scales)
    for gi, g in enumerate(GROUPS):
        idx = [_FIELD_INDEX[f] for f in FIT_GROUPS[g]]
        rows[:, idx] *= factors[:, gi:gi + 1]
    return rows


def fit_body(engine, body: BodyDims, frames: list[FitFrame], *, rng: np.random.Generator,
             population: int = 48, generations: int = 8, scale_range: float = 0.2,
             dz_range: float = 0.08, prior: float = 0.02) -> BodyFit:
    """Fit ``body``'s proportions to ``frames`` in one go (see the module docstring and
    :func:`fit_steps`, which it runs to the end)."""
    steps = fit_steps(engine, body, frames, rng=rng, population=population, generations=generations,
                      scale_range=scale_range, dz_range=dz_range, prior=prior)
    while True:
        try:
            next(steps)
        except StopIteration as done:
            return done.value


def fit_steps(engine, body: BodyDims, frames: list[FitFrame], *, rng: np.random.Generator,
              population: int = 48, generations: int = 8, scale_range: float = 0.2,
              dz_range: float = 0.08, prior: float = 0.02):
    """The body fit as a generator that yields after each scoring of one frame of the window (one
    launch), so a caller can spread the fit over frames; it returns the :class:`BodyFit`. ``engine``'s
    observations are replaced at every step; ``prior``: the cost per unit of squared log-scale that
    pulls every factor towards 1."""
    if not frames:
        raise ValueError("fit_body: no frames")
    n = min(population, engine.P)
    G = len(GROUPS)
    bound = np.log1p(scale_range)
    mean = np.zeros(G + 1)                 # log-scales, then the pelvis shift dz (m)
    sd = np.concatenate([np.full(G, 0.35 * bound), [0.35 * dz_range]])
    lo = np.concatenate([np.full(G, -bound), [-dz_range]])
    hi = -lo
    elite = max(4, n // 4)

    def score(cands: np.ndarray, out: np.ndarray):
        rows = _vectors(body, cands[:, :G])
        out[:] = 0.0
        for fr in frames:
            states = np.tile(fr.state, (len(cands), 1))
            states[:, _ROOT_Z] += cands[:, G]
            if fr.slot is None:
                engine.set_observations(fr.sils, fr.dists, fr.valid, fr.images)
            else:
                engine.load_kept(fr.slot)
            out += engine.evaluate_bodies(states, rows, staged=fr.slot is None)[0]
            yield
        out /= len(frames)
        out += prior * (cands[:, :G] ** 2).sum(axis=1)

    zero = np.zeros((1, G + 1))
    f0 = np.zeros(1)
    yield from score(zero, f0)
    before = float(f0[0])
    best, best_f = zero[0].copy(), before
    f = np.zeros(n)
    for _ in range(generations):
        cands = np.clip(mean + sd * rng.standard_normal((n, G + 1)), lo, hi)
        cands[0] = best                         # elitism: the best so far is always scored again
        yield from score(cands, f)
        order = np.argsort(f)
        if f[order[0]] < best_f:
            best, best_f = cands[order[0]].copy(), float(f[order[0]])
        top = cands[order[:elite]]
        mean = top.mean(axis=0)
        sd = np.maximum(top.std(axis=0), 0.02 * np.concatenate([np.full(G, bound), [dz_range]]))
    fitted = apply_scales(body, np.exp(best[:G]), name=f"{body.name}+fit")
    after = float(best_f - prior * (best[:G] ** 2).sum())
    return BodyFit(body=fitted, dz=float(best[G]), scales={g: float(np.exp(best[i])) for i, g in enumerate(GROUPS)},
                   fitness_before=before, fitness_after=after)
