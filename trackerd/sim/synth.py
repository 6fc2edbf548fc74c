"""Synthetic multi-camera recordings with ground truth, rendered from BVH motion capture.

:func:`synthesize` renders what a rig of calibrated cameras would see of a BVH clip, with one of two
body renderers (``body_render``, ``trackerd synth --body-render``):

* ``cones`` (the default): the clip retargeted onto the 26-DOF body model
  (:mod:`trackerd.sim.retarget`) and its 11 truncated cones ray-cast per pixel
  (:class:`trackerd.sim.cones.BodyRenderer`): the rendered silhouette is exactly the tracker's
  model. Ground truth: the model's FK of the fitted states.
* ``capsules``: the mocap skeleton's own body (:mod:`trackerd.sim.subject`, bone lengths from the
  BVH, optionally scaled to another stature and build), capsules and ellipsoids with hands, feet,
  head and torso, dressed in clothing drawn from a range (:mod:`trackerd.sim.clothing`), ray-cast per
  pixel (:class:`trackerd.sim.capsules.CapsuleRenderer`). Ground truth: the skeleton's joints mapped
  to trackerd's joint definitions (:func:`trackerd.sim.retarget.bvh_joint_positions`), never the
  tracker model's FK; the manifest has no ``body``.

Shared by both:

* **Cameras** (:func:`trackerd.sim.rig.make_layout`): a layout (``ring``, ``arc``, ``corners``,
  ``mixed``), seeded jitter, small radial distortion and a focal length that keeps the whole motion
  inside every image.
* **Background** (:class:`trackerd.sim.room.Room`): a static procedural room ray-cast through each
  camera; the clean plate ``camN_bg.png`` is exactly this background (blurred like the frames) plus
  its own sensor noise.
* **Shadow** (:class:`trackerd.sim.shadow.ShadowCaster`): the body parts' vertical footprints on a
  top-down floor raster, blurred, mapped into each camera through its floor points.
* **Sensor**: a slight Gaussian blur (sigma 0.6 px) and Gaussian noise (``noise`` grey levels).

Output: a recording folder (layout and manifest in docs/recordings.md; reader in
:mod:`trackerd.formats.recording`): ``calibration.toml``, ``camN.mp4`` (mp4v, verified by reading it back;
falls back to ``camN/%06d.png`` if the codec is unavailable), ``camN_bg.png``, ``ground_truth.jsonl``
and ``manifest.yaml`` (written last).
"""
from __future__ import annotations

import json
import logging
import os
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from trackerd import __version__
from trackerd.errors import ConfigError, RecordingError
from trackerd.formats.calibration import load_calibration, save_calibration
from trackerd.formats.recording import MANIFEST_NAME, write_manifest
from trackerd.model.body import JOINTS, BodyDims, forward_kinematics, joints_dict
from trackerd.model.camera import Camera
from trackerd.sim.bvh import load_bvh
from trackerd.sim.capsules import CapsuleRenderer
from trackerd.sim.clothing import STYLES, Clothing
from trackerd.sim.cones import BodyRenderer, Palette, cone_points
from trackerd.sim.retarget import CMU_UNIT, RetargetResult, retarget
from trackerd.sim.rig import LAYOUTS, VOLUME_CENTRE, make_layout, make_rig
from trackerd.sim.room import Room, pixel_grid, render_background
from trackerd.sim.shadow import ShadowCaster
from trackerd.sim.sinks import VideoSink, mp4v_works
from trackerd.sim.subject import SUBJECTS, Subject, SubjectSpec, build_subject, measurements, subject_preset
from trackerd.sim.surface import DressedSubject

__all__ = ["MASKS_FILE", "read_masks", "CMU_CREDIT", "BODY_RENDERERS", "VOLUME_CENTRE", "make_rig", "Room",
           "BodyRenderer", "ShadowCaster", "Palette", "SynthResult", "synthesize", "render_frame"]

log = logging.getLogger(__name__)

CMU_CREDIT = ("The data used in this project was obtained from mocap.cs.cmu.edu. "
              "The database was created with funding from NSF EIA-0196217.")
BODY_RENDERERS = ("cones", "capsules")
BLUR_SIGMA = 0.6


# ----------------------------------------------------------------------------- bodies
class _ConeBody:
    """The retargeted model's cones (``--body-render cones``)."""

    kind = "cones"

    def __init__(self, rt: RetargetResult, seed: int):
        self.rt = rt
        self.fk = forward_kinematics(rt.states, rt.body)
        self.palette = Palette.clothing(seed)

    @property
    def n_frames(self) -> int:
        return self.rt.n_frames

    def view_points(self) -> np.ndarray:
        return cone_points(self.fk.A[::2], self.fk.B[::2], self.fk.radii)

    def floor_extent(self) -> tuple[float, float, float, float]:
        A, B = self.fk.A, self.fk.B
        xs = np.concatenate([A[..., 0].ravel(), B[..., 0].ravel()])
        ys = np.concatenate([A[..., 1].ravel(), B[..., 1].ravel()])
        return xs.min(), ys.min(), xs.max(), ys.max()

    def shadow(self, caster: ShadowCaster, i: int) -> np.ndarray:
        return caster.raster(self.fk.A[i], self.fk.B[i], self.fk.radii)

    def renderer(self, camera: Camera, rays: np.ndarray) -> BodyRenderer:
        return BodyRenderer(camera, rays)

    def draw(self, renderer: BodyRenderer, i: int) -> tuple[np.ndarray, np.ndarray]:
        colour, mask, _ = renderer.render(self.fk.A[i], self.fk.B[i], self.fk.radii, self.palette)
        return colour, mask

    def ground_truth(self, i: int) -> dict:
        return {"joints": joints_dict(self.fk.joints[i]), "state": [float(v) for v in self.rt.states[i]]}

    def manifest_body(self) -> dict:
        dims = self.rt.body
        return {"preset": dims.name, "height": float(dims.model_height()),
                # full precision (YAML floats round-trip exactly): FK from these dims = the ground truth
                "dims": {k: float(v) for k, v in dims.to_dict().items() if k not in ("name", "height")}}

    def info(self) -> dict:
        return {"placement_offset_m": [round(float(v), 6) for v in self.rt.offset],
                "retarget_residual_mm": round(float(self.rt.residual_mm), 2)}


class _CapsuleBody:
    """The mocap subject's own body (``--body-render capsules``)."""

    kind = "capsules"

    def __init__(self, subject: Subject, clothing: Clothing, preset: str | None, spec: SubjectSpec):
        self.subject, self.preset, self.spec = subject, preset, spec
        self.dressed = DressedSubject(subject, clothing)

    @property
    def n_frames(self) -> int:
        return self.subject.n_frames

    def view_points(self) -> np.ndarray:
        return self.dressed.bound_points()

    def floor_extent(self) -> tuple[float, float, float, float]:
        p = self.dressed.bound_points(every=1)
        return p[:, 0].min(), p[:, 1].min(), p[:, 0].max(), p[:, 1].max()

    def shadow(self, caster: ShadowCaster, i: int) -> np.ndarray:
        return caster.raster_parts(*self.dressed.footprints(i))

    def renderer(self, camera: Camera, rays: np.ndarray) -> CapsuleRenderer:
        return CapsuleRenderer(camera, rays)

    def draw(self, renderer: CapsuleRenderer, i: int) -> tuple[np.ndarray, np.ndarray]:
        colour, mask, _ = renderer.render(self.dressed, i)
        return colour, mask

    def ground_truth(self, i: int) -> dict:
        return {"joints": joints_dict(self.subject.joints[i])}

    def manifest_body(self) -> None:
        return None

    def info(self) -> dict:
        sub = self.subject
        return {"placement_offset_m": [float(v) for v in sub.offset],
                "subject": {"preset": self.preset, "height": self.spec.height, "build": self.spec.build,
                            "proportions": self.spec.proportions,
                            "stature_m": round(float(sub.shape.stature), 5),
                            "segment_factors": {k: round(float(v), 5) for k, v in sub.factors.items()},
                            "joint_map": dict(sub.joint_map),
                            "measurements_m": measurements(sub.joints),
                            "shape_m": sub.shape.to_dict()},
                "clothing": self.dressed.clothing.to_dict()}


# ----------------------------------------------------------------------------- frames
@dataclass
class _CameraScene:
    camera: Camera
    background: np.ndarray          # (H, W, 3) float32, sharp
    background_blur: np.ndarray     # (H, W, 3) float32, as the sensor sees it (no noise)
    renderer: object                # BodyRenderer or CapsuleRenderer
    shadow_maps: tuple[np.ndarray, np.ndarray]


def render_frame(scene: _CameraScene, colour: np.ndarray, mask: np.ndarray, shadow: np.ndarray | None,
                 noise: float, rng: np.random.Generator) -> np.ndarray:
    """One camera image (H, W, 3) uint8 BGR: the body's ``colour`` where ``mask`` over the background
    darkened by the ``shadow`` raster, blurred, with sensor noise."""
    img = scene.background.copy()
    if shadow is not None:
        alpha = cv2.remap(shadow, scene.shadow_maps[0], scene.shadow_maps[1], cv2.INTER_LINEAR,
                          borderMode=cv2.BORDER_CONSTANT, borderValue=0.0)
        img *= (1.0 - alpha)[..., None]
    img[mask] = colour[mask]
    img = cv2.GaussianBlur(img, (0, 0), BLUR_SIGMA)
    return _add_noise(img, noise, rng)


def _add_noise(img: np.ndarray, noise: float, rng: np.random.Generator) -> np.ndarray:
    if noise > 0:
        img = img + rng.standard_normal(img.shape, dtype=np.float32) * np.float32(noise)
    return np.clip(img + 0.5, 0, 255).astype(np.uint8)


@dataclass
class SynthResult:
    """What :func:`synthesize` wrote."""

    folder: Path
    manifest: Path
    cameras: list[Camera]
    retarget: RetargetResult | None     # the cone renderer's fit (None with capsules)
    frames: int
    seconds: float                      # wall time of the whole run
    timings: dict[str, float] = field(default_factory=dict)
    media: dict[str, str] = field(default_factory=dict)   # camera -> "video"/"images"
    body_render: str = "cones"
    subject: Subject | None = None      # the capsule renderer's subject (None with cones)
    ground_truth: np.ndarray | None = None   # (N, 16, 3) the joints written to ground_truth.jsonl


def _check_options(body_render: str, layout: str, cameras: int, subject, clothing, body, body_height,
                   adapt_body: bool) -> None:
    if body_render not in BODY_RENDERERS:
        raise ConfigError(None, "body-render", f"one of {', '.join(BODY_RENDERERS)}", body_render)
    if layout not in LAYOUTS:
        raise ConfigError(None, "layout", f"one of {', '.join(LAYOUTS)}", layout)
    if not (1 <= cameras <= 64):
        raise ConfigError(None, "cameras", "1..64 cameras", cameras)
    if isinstance(subject, str):
        subject_preset(subject)
    elif subject is not None and not isinstance(subject, SubjectSpec):
        raise ConfigError(None, "subject", f"a subject preset ({', '.join(SUBJECTS)}) or a SubjectSpec", subject)
    if clothing is not None and clothing not in STYLES:
        raise ConfigError(None, "clothing", f"one of {', '.join(STYLES)}", clothing)
    if body_render == "cones":
        if clothing is not None:
            raise ConfigError(None, "clothing", "--body-render capsules (the cone renderer's colours come from --seed)",
                              clothing)
        if isinstance(subject, SubjectSpec):
            raise ConfigError(None, "subject", "a subject preset name with --body-render cones "
                              "(--subject-height/--build/--proportions: only with capsules)", subject)
        if subject is not None and (body is not None or body_height is not None):
            raise ConfigError(None, "subject", "either --subject or --body/--body-height with --body-render cones",
                              subject)
    else:
        given = [(n, v) for n, v in (("body", body), ("body-height", body_height), ("adapt-body", adapt_body or None))
                 if v is not None]
        if given:
            raise ConfigError(None, given[0][0], "none with --body-render capsules (body, body-height and adapt-body "
                              "shape the cone renderer's model; the capsule body: subject, subject-height, build, "
                              "proportions)", given[0][1])


MASKS_FILE = "masks.npz"


def read_masks(folder: str | Path) -> dict[str, np.ndarray]:
    """The body masks that ``synthesize(..., masks=True)`` wrote into ``folder``: per camera name a
    (frames, height, width) bool array."""
    path = Path(folder) / MASKS_FILE
    if not path.exists():
        raise RecordingError(path, "masks", f"a {MASKS_FILE} (trackerd synth --masks)", "no such file")
    with np.load(path) as z:
        w, h = (int(v) for v in z["size"])
        return {k: np.unpackbits(z[k], axis=1, count=w * h).reshape(-1, h, w).astype(bool)
                for k in z.files if k != "size"}


def synthesize(motion: str | Path, out: str | Path, *, cameras: int = 4, size: tuple[int, int] = (480, 270),
               fps: float = 25.0, seconds: float | None = None, frames: int | None = None, start: float = 0.0,
               radius: float = 4.0, cam_height: float = 2.2, noise: float = 2.0, seed: int = 0,
               body: str | BodyDims | None = None, body_height: float | None = None, adapt_body: bool = False,
               shadow: float = 0.35, fmt: str = "mp4", unit_scale: float = CMU_UNIT,
               overwrite: bool = False, body_render: str = "cones", layout: str = "ring",
               subject: str | SubjectSpec | None = None, clothing: str | None = None,
               masks: bool = False) -> SynthResult:
    """Render a synthetic recording of ``motion`` (a BVH file) into the folder ``out``.

    ``body_render``: ``cones`` (the tracker's model, shaped by ``body``, ``body_height``,
    ``adapt_body``, or by the cone equivalent of a ``subject`` preset) or ``capsules`` (the mocap
    skeleton's own body: ``subject``, a preset name of :data:`trackerd.sim.subject.SUBJECTS` or a
    :class:`SubjectSpec`, default ``mocap``; ``clothing`` a style of
    :data:`trackerd.sim.clothing.STYLES`, default ``random``). ``layout``: one of
    :data:`trackerd.sim.rig.LAYOUTS`. ``masks``: also write ``masks.npz``, each camera's body
    mask per frame (the pixels the body covers before blur and noise; :func:`read_masks`), the
    ground truth of the silhouettes."""
    t_start = time.perf_counter()
    out = Path(out)
    width, height = int(size[0]), int(size[1])
    if not (16 <= width <= 8192 and 16 <= height <= 8192):
        raise ConfigError(None, "size", "a width and height of 16..8192 pixels", size)
    if fmt not in ("mp4", "png"):
        raise ConfigError(None, "format", "mp4 or png", fmt)
    if not (0 <= noise <= 50):
        raise ConfigError(None, "noise", "a noise level of 0..50 grey levels", noise)
    if not (0 <= shadow <= 1):
        raise ConfigError(None, "shadow", "a shadow strength of 0..1", shadow)
    if not (1.0 <= radius <= 50):
        raise ConfigError(None, "radius", "a ring radius of 1..50 m", radius)
    if not (0.2 <= cam_height <= 10):
        raise ConfigError(None, "height", "a camera height of 0.2..10 m", cam_height)
    _check_options(body_render, layout, cameras, subject, clothing, body, body_height, adapt_body)
    if out.exists() and not out.is_dir():
        raise ConfigError(out, "out", "a folder for the recording", "an existing file")
    if out.exists() and any(out.iterdir()):
        if not overwrite and (out / MANIFEST_NAME).exists():
            raise ConfigError(out, "out", "an empty or new folder (or --overwrite)", "an existing recording")
        if not overwrite:
            raise ConfigError(out, "out", "an empty or new folder", "a non-empty folder")
    timings: dict[str, float] = {}

    t0 = time.perf_counter()
    room = None
    preset = subject if isinstance(subject, str) else None
    if body_render == "cones":
        if preset is not None:
            body, body_height = SUBJECTS[preset].cone_body, SUBJECTS[preset].spec.height
        rt = retarget(motion, fps, start=start, frames=frames, seconds=seconds, body=body or "medium",
                      height=body_height, adapt=adapt_body, unit_scale=unit_scale)
        scene_body: _ConeBody | _CapsuleBody = _ConeBody(rt, seed)
    else:
        spec = SUBJECTS[preset or "mocap"].spec if not isinstance(subject, SubjectSpec) else subject
        bvh = load_bvh(motion)
        sub = build_subject(bvh, fps, start=start, frames=frames, seconds=seconds, spec=spec, seed=seed,
                            unit_scale=unit_scale)
        rt = None
        # the room first: clothing "near the background" draws from its colours
        room = Room(half_x=max(5.5, radius + 1.5), half_y=max(5.0, radius + 1.0), seed=seed)
        dress = Clothing.draw(clothing or "random", seed, [room.floor_colour, *room.wall_colours])
        scene_body = _CapsuleBody(sub, dress, preset or (None if isinstance(subject, SubjectSpec) else "mocap"), spec)
    timings["retarget_s" if rt is not None else "subject_s"] = time.perf_counter() - t0
    n = scene_body.n_frames
    out.mkdir(parents=True, exist_ok=True)
    if (out / MANIFEST_NAME).exists():
        (out / MANIFEST_NAME).unlink()   # --overwrite: never leave an old manifest over new files

    t0 = time.perf_counter()
    rig = make_layout(layout, cameras, width, height, radius=radius, cam_height=cam_height, seed=seed,
                      points=scene_body.view_points())
    # The room always encloses the cameras (they stand inside it, 1-1.5 m from the walls).
    eyes = np.array([c.center for c in rig])
    half_x = max(5.5, radius + 1.5, float(np.abs(eyes[:, 0]).max()) + 0.8)
    half_y = max(5.0, radius + 1.0, float(np.abs(eyes[:, 1]).max()) + 0.8)
    if room is None or (room.half_x, room.half_y) != (half_x, half_y):
        room = Room(half_x=half_x, half_y=half_y, seed=seed)
    cal_path = save_calibration(rig, out / "calibration.toml")
    # Render with exactly what the file holds, so the recording is self-consistent.
    loaded = {c.name: c for c in load_calibration(cal_path)}
    rig = [loaded[c.name] for c in rig]
    x0, y0, x1, y1 = scene_body.floor_extent()
    caster = ShadowCaster(x0 - 1.0, y0 - 1.0, x1 + 1.0, y1 + 1.0, strength=shadow)
    cam_rngs = [np.random.default_rng(s) for s in np.random.SeedSequence([seed, 5]).spawn(len(rig))]
    # Cameras are independent (own RNG, own writer): render them in parallel; numpy and cv2 release the GIL.
    workers = max(1, min(len(rig), os.cpu_count() or 1))
    with ThreadPoolExecutor(max_workers=workers, thread_name_prefix="synth") as pool:
        def setup(k: int) -> _CameraScene:
            cam = rig[k]
            rays = cam.pixel_rays(pixel_grid(cam.width, cam.height, 1))
            bg, floor_xy = render_background(cam, room, centre_rays=rays)
            bg_blur = cv2.GaussianBlur(bg, (0, 0), BLUR_SIGMA)
            plate = _add_noise(bg_blur, noise, cam_rngs[k])
            if not cv2.imwrite(str(out / f"{cam.name}_bg.png"), plate):
                raise OSError(f"cannot write {out / f'{cam.name}_bg.png'}")
            return _CameraScene(cam, bg, bg_blur, scene_body.renderer(cam, rays), caster.maps(floor_xy))

        scenes = list(pool.map(setup, range(len(rig))))
        entries = [{"name": cam.name, "background": f"{cam.name}_bg.png"} for cam in rig]
        timings["setup_s"] = time.perf_counter() - t0

        t0 = time.perf_counter()
        if fmt == "mp4" and not mp4v_works(out, (width, height), fps):
            log.warning("%s: this OpenCV build cannot write mp4v videos at %dx%d; writing PNG image sequences",
                        out, width, height)
            fmt = "png"
        shadows = [scene_body.shadow(caster, i) if shadow > 0 else None for i in range(n)]
        sinks = [VideoSink(out, cam.name, fps, (width, height), fmt) for cam in rig]
        gt_tmp = out / "ground_truth.jsonl.tmp"

        packed = [[] for _ in rig] if masks else None

        def render_camera(k: int) -> dict:
            for i in range(n):
                colour, mask = scene_body.draw(scenes[k].renderer, i)
                if packed is not None:
                    packed[k].append(np.packbits(mask.reshape(-1)))
                sinks[k].write(render_frame(scenes[k], colour, mask, shadows[i], noise, cam_rngs[k]))
            return sinks[k].close()

        try:
            with open(gt_tmp, "w", encoding="utf-8") as gt:
                for i in range(n):
                    gt.write(json.dumps({"frame": i, "t": round(i / fps, 6), **scene_body.ground_truth(i)}) + "\n")
            media = {}
            for entry, m in zip(entries, pool.map(render_camera, range(len(rig)))):
                entry.update(m)
                media[entry["name"]] = next(iter(m))
            os.replace(gt_tmp, out / "ground_truth.jsonl")
            if packed is not None:
                tmp = out / MASKS_FILE.replace(".npz", ".tmp.npz")
                np.savez_compressed(tmp, size=np.array([width, height]),
                                    **{cam.name: np.stack(p) for cam, p in zip(rig, packed)})
                os.replace(tmp, out / MASKS_FILE)
        finally:
            for sk in sinks:
                if sk.writer is not None:
                    sk.writer.release()
            if gt_tmp.exists():
                gt_tmp.unlink()
    timings["render_s"] = time.perf_counter() - t0
    entries = [{"name": e["name"], **{k: e[k] for k in ("video", "images") if k in e}, "background": e["background"]}
               for e in entries]

    motion_name = Path(motion).name
    source_fps = rt.source_fps if rt is not None else scene_body.subject.source_fps
    manifest = {
        "fps": float(fps) if not float(fps).is_integer() else int(fps),
        "frames": n,
        "size": [width, height],
        "source": "synthetic",
        "calibration": "calibration.toml",
        "cameras": entries,
        "ground_truth": "ground_truth.jsonl",
    }
    if scene_body.manifest_body() is not None:
        manifest["body"] = scene_body.manifest_body()
    manifest["info"] = {
        "generator": f"trackerd synth {__version__}",
        "motion": motion_name,
        "motion_start_s": float(start),
        "motion_fps": round(source_fps, 6),
        "credit": CMU_CREDIT if "cmu" in motion_name.lower() else "",
        "media": "mp4v video" if fmt == "mp4" else "png images (mp4v unavailable or --format png)",
        "seed": int(seed),
        "noise": float(noise),
        "shadow": float(shadow),
        "body_render": body_render,
        "rig": {"layout": layout, "radius": float(radius), "height": float(cam_height)},
        **scene_body.info(),
        "joints": list(JOINTS),
        **({"masks": MASKS_FILE} if masks else {}),
    }
    mpath = write_manifest(out, manifest)
    total = time.perf_counter() - t_start
    timings["total_s"] = total
    log.info("synth: %d frames x %d cameras at %dx%d (%s, %s) in %.1f s (render %.1f s)",
             n, len(rig), width, height, body_render, layout, total, timings["render_s"])
    gt_joints = scene_body.fk.joints if rt is not None else scene_body.subject.joints
    return SynthResult(out, mpath, rig, rt, n, total, timings, media, body_render,
                       None if rt is not None else scene_body.subject, gt_joints)
