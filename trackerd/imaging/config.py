"""The image-processing stage's options (:class:`ProcessingConfig`, the ``processing`` section of the
configuration). Importing this module imports neither OpenCV nor a GPU stack."""
from __future__ import annotations

from typing import Annotated, Literal

from msgspec import Meta, Struct

from trackerd import schema

__all__ = ["ProcessingConfig", "BACKGROUND_METHODS", "EDGE_METHODS"]

BACKGROUND_METHODS = ("plate", "median", "mog2", "knn")
EDGE_METHODS = ("silhouette", "silhouette+canny", "canny")

Side = Annotated[int, Meta(ge=8)]
Unit = Annotated[float, Meta(ge=0.0, le=1.0)]
NonNegInt = Annotated[int, Meta(ge=0)]


class ProcessingConfig(Struct, frozen=True, forbid_unknown_fields=True, kw_only=True):
    """Options of the image-processing stage."""

    tracking_size: Annotated[tuple[Side, Side], Meta(description="[width, height] in pixels")] | None = (480, 270)
    """(width, height) in pixels that frames are resized to before segmentation; None keeps the input size."""
    background: Literal["plate", "median", "mog2", "knn"] = "plate"
    """Background model per camera (trackerd.imaging.processing)."""
    threshold: Annotated[float, Meta(ge=0.0, le=255.0)] = 30.0
    """Plate models: foreground candidate when max over B, G, R of |frame - plate| exceeds this (0..255)."""
    shadow_suppression: bool = True
    """Remove shadow pixels (plate: Horprasert test; MOG2/KNN: their shadow label)."""
    floor_shadows: bool = True
    """Plate models with a calibrated rig: keep a shadow pixel as foreground when another camera sees its floor point (z = 0, inside the tracker's volume) lit (trackerd.imaging.floor)."""
    shadow_brightness_min: Unit = 0.6
    """Darkest shadow accepted, as the brightness ratio alpha = I.E / E.E (a darker pixel is foreground)."""
    shadow_brightness_max: Unit = 0.97
    """Lightest shadow: alpha above this is not a shadow (the candidate is foreground)."""
    shadow_chroma_max: Annotated[float, Meta(ge=0.0)] = 0.10
    """Largest normalised chromaticity distortion |I - alpha E| / |E| of a shadow pixel."""
    median_frames: Annotated[int, Meta(ge=1)] = 30
    """MedianBackground: number of first frames whose per-pixel median becomes the plate."""
    mog2_var_threshold: Annotated[float, Meta(gt=0.0)] = 16.0
    """MOG2 varThreshold (squared Mahalanobis distance)."""
    knn_dist2_threshold: Annotated[float, Meta(gt=0.0)] = 400.0
    """KNN dist2Threshold (squared distance)."""
    adaptive_history: Annotated[int, Meta(ge=1)] = 500
    """MOG2/KNN history length (frames)."""
    warmup_frames: NonNegInt = 30
    """MOG2/KNN: frames learnt at OpenCV's automatic rate before observations are valid."""
    learning_rate: Unit = 0.0
    """MOG2/KNN learning rate after the warm-up; 0 freezes the model (a still subject does not fade)."""
    open_size: NonNegInt = 3
    """Elliptical kernel size of the morphological opening (0 or 1: none)."""
    close_size: NonNegInt = 7
    """Elliptical kernel size of the morphological closing (0 or 1: none)."""
    max_components: NonNegInt = 1
    """Keep at most this many connected components (largest first); 0 keeps all that pass the area tests."""
    keep_fraction: Unit = 0.2
    """Keep components with at least this fraction of the largest component's area."""
    min_component_area: NonNegInt = 50
    """Drop components smaller than this (pixels at tracking resolution)."""
    near_fraction: Annotated[float, Meta(ge=0.0, le=2.0)] = 0.25
    """Also keep every component of at least min_component_area with a pixel inside the largest one's bounding box grown by this fraction of its height on every side: the pieces of a subject that segmentation split (0: off)."""
    fill_holes_max: Unit = 0.05
    """Fill holes of at most this fraction of the silhouette area (0: no filling, 1: fill every hole)."""
    min_foreground_px: NonNegInt = 0
    """Observations with fewer silhouette pixels are marked invalid (0: never)."""
    edge_method: Literal["silhouette", "silhouette+canny", "canny"] = "silhouette+canny"
    """Edge pixels for the distance map: silhouette boundary, plus Canny inside it, or Canny only."""
    canny_low: Annotated[float, Meta(ge=0.0)] = 50.0
    """Canny lower hysteresis threshold."""
    canny_high: Annotated[float, Meta(ge=0.0)] = 150.0
    """Canny upper hysteresis threshold."""
    canny_dilate: NonNegInt = 5
    """Canny edges are kept inside the silhouette dilated by this kernel size."""
    distance_max: Annotated[float, Meta(gt=0.0)] = 30.0
    """Distance (pixels at tracking resolution) that maps to 1.0 in the normalised distance map."""

    def __post_init__(self):
        if self.shadow_brightness_min > self.shadow_brightness_max:
            raise ValueError("shadow_brightness_min: at most shadow_brightness_max")
        if self.canny_low > self.canny_high:
            raise ValueError("canny_low: at most canny_high")

    @classmethod
    def from_dict(cls, d: dict | None, source=None, prefix: str = "processing") -> "ProcessingConfig":
        """The options from plain data (parsed YAML or JSON); ConfigError naming the key otherwise."""
        return schema.convert(d or {}, cls, source=source, prefix=prefix)

    def replace(self, **changes) -> "ProcessingConfig":
        import msgspec

        return msgspec.structs.replace(self, **changes)
