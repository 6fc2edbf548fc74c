"""The size policy: a calibration made at one image size applied to a video of another (padding,
exact rescaling), or refused."""
from __future__ import annotations

import logging
from dataclasses import replace
from fractions import Fraction


from trackerd.errors import CalibrationError
from trackerd.model.camera import Camera

log = logging.getLogger(__name__)


# ============================================================================ video size check
#: Largest size difference taken for encoder padding (H.264 pads to 16-pixel macroblocks) ...
PAD_MAX_PX = 16
#: ... provided it is also below this fraction of the calibrated size.
PAD_MAX_FRACTION = 0.02
#: Rescales accepted are ratios p/q of whole numbers up to this (1/2, 2/3, 3/4, 1/8, 2 ...).
MAX_SCALE_TERM = 8


def _is_padding(cw: int, ch: int, w: int, h: int) -> bool:
    dw, dh = abs(w - cw), abs(h - ch)
    return dw <= PAD_MAX_PX and dh <= PAD_MAX_PX and dw < PAD_MAX_FRACTION * cw and dh < PAD_MAX_FRACTION * ch


def check_image_size(camera: Camera, width: int, height: int, source=None) -> Camera:
    """Reconcile a camera's calibrated size with the size of the video frames it delivers.

    * Same size: the camera is returned unchanged.
    * A few pixels off (at most 16 px and under 2 % in each dimension): encoder padding or cropping at
      the right/bottom edge. A warning is logged and a copy with the video's size is returned; K is
      unchanged because pixel coordinates are measured from the top-left corner.
    * A uniform rescale (1920x1080 -> 960x540), possibly plus such padding: logged at info level and
      ``camera.scaled(...)`` is returned (then resized to the video's size if padding remains).
    * Anything else (another aspect ratio, another camera): :class:`CalibrationError` naming the camera,
      the source and both sizes.

    Args:
        camera: the calibrated camera.
        width, height: the video's frame size in pixels.
        source: the video file (or stream) name, for messages.
    """
    w, h = int(width), int(height)
    cw, ch = camera.width, camera.height
    src = "" if source is None else f"{source}: "
    if (w, h) == (cw, ch):
        return camera
    if w <= 0 or h <= 0:
        raise CalibrationError(source, f"camera {camera.name!r}.size", "a video frame size of positive width "
                                                                      "and height", [w, h])
    if _is_padding(cw, ch, w, h):
        log.warning("%scamera %s: video frames are %dx%d but the calibration says %dx%d; taking the difference "
                    "for encoder padding/cropping at the right/bottom edge (principal point unchanged)",
                    src, camera.name, w, h, cw, ch)
        return replace(camera, width=w, height=h)
    # a uniform rescale by a simple ratio (1/2, 2/3, 3/4, 2 ...), judged from each dimension, possibly
    # with padding left over; keep the candidate leaving the smallest residual
    best = None
    for ratio in (w / cw, h / ch):
        frac = Fraction(ratio).limit_denominator(MAX_SCALE_TERM)
        if frac == 1 or frac.numerator > MAX_SCALE_TERM or abs(float(frac) - ratio) > PAD_MAX_FRACTION * ratio:
            continue
        s = float(frac)
        sw, sh = max(1, round(cw * s)), max(1, round(ch * s))
        if (sw, sh) == (w, h) or _is_padding(sw, sh, w, h):
            resid = max(abs(sw - w), abs(sh - h))
            if best is None or resid < best[0]:
                best = (resid, sw, sh, frac)
    if best is not None:
        _, sw, sh, s = best
        scaled = camera.scaled(sw, sh)
        log.info("%scamera %s: video frames are %dx%d, the calibration %dx%d: rescaling the camera by %s",
                 src, camera.name, w, h, cw, ch, s)
        if (sw, sh) != (w, h):
            log.warning("%scamera %s: after rescaling to %dx%d, %dx%d remains; taking the difference for "
                        "encoder padding", src, camera.name, sw, sh, w, h)
            scaled = replace(scaled, width=w, height=h)
        return scaled
    raise CalibrationError(source, f"camera {camera.name!r}.size",
                           f"video frames of the calibrated size {cw}x{ch} (or a uniform rescale of it, "
                           f"allowing {PAD_MAX_PX} px of encoder padding)", f"{w}x{h}")
