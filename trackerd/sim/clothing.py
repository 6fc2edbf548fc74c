"""Clothing of the subject drawn by the capsule renderer: colours, patterns, sleeve and leg lengths,
drawn from a range for a seed.

A :class:`Clothing` is a shirt (a colour, a pattern -- solid, horizontal stripes, vertical stripes
or checks -- in a second colour, long or short sleeves), trousers or shorts, shoes, skin and hair.
:data:`STYLES` name what is drawn (``trackerd synth --clothing STYLE``):

* ``random``: everything drawn, each garment with a 30 % chance of a colour near the room's floor or
  walls (the hard case for background subtraction);
* ``plain``: a solid, saturated shirt with long sleeves, long trousers;
* ``patterned``: a striped or checked shirt with long sleeves, long trousers;
* ``camouflage``: shirt and trousers both near the room's colours;
* ``summer``: short sleeves and shorts (bare forearms and shanks), colours drawn.

:meth:`Clothing.colours` colours surface points from where they lie on the body (the part and its
coordinates along and around the part, :meth:`trackerd.sim.subject.Subject.part_frames`).
"""
from __future__ import annotations

from dataclasses import asdict, dataclass

import cv2
import numpy as np

from trackerd.errors import ConfigError
from trackerd.sim.subject import PART_INDEX, Subject

__all__ = ["STYLES", "PATTERNS", "Clothing", "garment_limits"]

STYLES = ("random", "plain", "patterned", "camouflage", "summer")
PATTERNS = ("solid", "hstripes", "vstripes", "checks")
_SKINS = np.array([[140, 170, 225], [110, 150, 200], [80, 110, 160], [60, 80, 120], [45, 60, 95]], dtype=np.float64)
_HAIRS = np.array([[20, 20, 25], [30, 40, 60], [40, 70, 110], [90, 150, 190], [140, 140, 145]], dtype=np.float64)
_SHOES = np.array([[30, 30, 30], [235, 235, 235], [60, 40, 30], [40, 40, 120]], dtype=np.float64)
_BODY_RADIUS = 0.15   # metres: the girth over which vertical stripes are counted


def _hsv(rng: np.random.Generator, s: tuple[float, float], v: tuple[float, float]) -> np.ndarray:
    hsv = np.array([[[rng.uniform(0, 180), rng.uniform(*s) * 255, rng.uniform(*v) * 255]]], dtype=np.uint8)
    return cv2.cvtColor(hsv, cv2.COLOR_HSV2BGR)[0, 0].astype(np.float64)


def _near(rng: np.random.Generator, room_colours: list[np.ndarray]) -> np.ndarray:
    base = np.asarray(room_colours[int(rng.integers(len(room_colours)))], dtype=np.float64)
    return np.clip(base * rng.uniform(0.9, 1.05) + rng.normal(0.0, 6.0, 3), 0, 255)


@dataclass(frozen=True)
class Clothing:
    """What the subject wears; colours BGR 0..255."""

    style: str
    shirt: tuple[float, float, float]
    shirt_alt: tuple[float, float, float]
    pattern: str
    period: float                      # metres, a stripe pair or a check pair
    sleeves: str                       # long | short
    trousers: tuple[float, float, float]
    legs: str                          # long | shorts
    shoes: tuple[float, float, float]
    skin: tuple[float, float, float]
    hair: tuple[float, float, float]
    near_background: tuple[str, ...] = ()   # garments whose colour was drawn near the room's

    @staticmethod
    def draw(style: str, seed: int, room_colours: list[np.ndarray]) -> "Clothing":
        """Clothing of ``style`` (:data:`STYLES`) for ``seed``; ``room_colours``: the floor and wall
        colours that "near the background" draws from."""
        if style not in STYLES:
            raise ConfigError(None, "clothing", f"one of {', '.join(STYLES)}", style)
        rng = np.random.default_rng(np.random.SeedSequence([seed, 11, STYLES.index(style)]))
        near: list[str] = []
        if style == "camouflage":
            near = ["shirt", "trousers"]
        elif style in ("random", "summer"):
            near = [g for g in ("shirt", "trousers") if rng.uniform() < 0.3]
        pattern = {"plain": "solid", "camouflage": str(rng.choice(["solid", "solid", "hstripes"])),
                   "patterned": str(rng.choice(PATTERNS[1:]))}.get(style) or str(
                       rng.choice(PATTERNS, p=[0.4, 0.2, 0.15, 0.25]))
        shirt = _near(rng, room_colours) if "shirt" in near else _hsv(rng, (0.45, 0.95), (0.3, 0.9))
        if style == "camouflage":
            alt = np.clip(shirt * rng.uniform(0.8, 0.92), 0, 255)      # a low-contrast pattern
        else:
            alt = _hsv(rng, (0.0, 0.9), (0.15, 1.0))
        trousers = _near(rng, room_colours) if "trousers" in near else _hsv(rng, (0.1, 0.8), (0.12, 0.6))
        sleeves = "short" if style == "summer" else "long" if style != "random" else str(
            rng.choice(["long", "short"], p=[0.6, 0.4]))
        legs = "shorts" if style == "summer" else "long" if style != "random" else str(
            rng.choice(["long", "shorts"], p=[0.7, 0.3]))
        skin = _SKINS[int(rng.integers(len(_SKINS)))] * rng.uniform(0.92, 1.08)
        hair = _HAIRS[int(rng.integers(len(_HAIRS)))] * rng.uniform(0.9, 1.1)
        shoes = _SHOES[int(rng.integers(len(_SHOES)))]
        rgb = lambda c: tuple(round(float(v), 2) for v in np.clip(c, 0, 255))   # noqa: E731
        return Clothing(style, rgb(shirt), rgb(alt), pattern, float(round(rng.uniform(0.05, 0.12), 4)), sleeves,
                        rgb(trousers), legs, rgb(shoes), rgb(skin), rgb(hair), tuple(near))

    def to_dict(self) -> dict:
        d = asdict(self)
        d["near_background"] = list(self.near_background)
        return {k: list(v) if isinstance(v, tuple) else v for k, v in d.items()}

    def colours(self, part: np.ndarray, s: np.ndarray, x: np.ndarray, y: np.ndarray,
                limits: dict[str, float]) -> np.ndarray:
        """(N, 3) float32 colours of surface points on ``part`` (N,) at axial coordinate ``s`` and
        cross coordinates ``x`` (along the part's reference axis), ``y`` (N,) in its frame;
        ``limits``: :func:`garment_limits`."""
        P = PART_INDEX
        out = np.zeros(part.shape + (3,), dtype=np.float32)
        shirt, alt = np.asarray(self.shirt), np.asarray(self.shirt_alt)
        theta = np.arctan2(y, x)
        if self.pattern == "solid":
            band = np.zeros(part.shape, dtype=bool)
        else:
            h = np.floor(s / (0.5 * self.period)).astype(np.int64) % 2 == 1
            n = max(4, int(round(2 * np.pi * _BODY_RADIUS / self.period)))
            v = np.floor((theta / (2 * np.pi) + 0.5) * n).astype(np.int64) % 2 == 1
            band = {"hstripes": h, "vstripes": v, "checks": h ^ v}[self.pattern]
        shirt_px = np.where(band[:, None], alt, shirt)
        torso = part == P["torso"]
        lower = (part == P["pelvis"]) | (torso & (s < limits["belt"]))
        out[torso] = shirt_px[torso]
        out[lower] = self.trousers
        for side in "lr":
            arm = (part == P[f"{side}_upper_arm"]) | (part == P[f"{side}_forearm"])
            sleeve = arm & (s < limits["sleeve"])
            out[arm] = self.skin
            out[sleeve] = shirt_px[sleeve]
            leg = (part == P[f"{side}_thigh"]) | (part == P[f"{side}_shank"])
            out[leg] = self.skin
            out[leg & (s < limits["leg"])] = self.trousers
            out[part == P[f"{side}_hand"]] = self.skin
            out[part == P[f"{side}_foot"]] = self.shoes
        out[part == P["neck"]] = self.skin
        head = part == P["head"]
        # head frame: s along the head's up axis from the head's centre, x along its forward axis
        hair = head & ((s > limits["hairline"]) | ((x < -0.25 * limits["head_d"]) & (s > -0.35 * limits["head_h"])))
        out[head] = self.skin
        out[hair] = self.hair
        return out


def garment_limits(subject: Subject, clothing: Clothing) -> dict[str, float]:
    """Where garments end, in the part coordinates of :meth:`Subject.part_frames` (metres): the
    belt on the trunk, the sleeve along the arm from the shoulder, the trouser leg along the leg from
    the hip, and the hairline on the head."""
    m = lambda a, b: float(np.mean(np.linalg.norm(subject.lm(a) - subject.lm(b), axis=-1)))   # noqa: E731
    ua = 0.5 * (m("l_shoulder", "l_elbow") + m("r_shoulder", "r_elbow"))
    fa = 0.5 * (m("l_elbow", "l_wrist") + m("r_elbow", "r_wrist"))
    th = 0.5 * (m("l_hip", "l_knee") + m("r_hip", "r_knee"))
    sh = 0.5 * (m("l_knee", "l_ankle") + m("r_knee", "r_ankle"))
    shape = subject.shape
    return {"belt": m("pelvis", "lumbar") + 0.01,
            "sleeve": ua + fa - 0.025 if clothing.sleeves == "long" else 0.5 * ua,
            "leg": th + sh - 0.04 if clothing.legs == "long" else 0.55 * th,
            "hairline": 0.3 * shape.head_h, "head_h": shape.head_h, "head_d": shape.head_d}
