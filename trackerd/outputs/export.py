"""Exporters: ``poses.jsonl`` -> TRC (OpenSim), C3D (biomechanics labs, mocap vendors), BVH (Blender,
MotionBuilder, ...) and CSV.

``poses.jsonl`` holds one JSON object per frame, as :meth:`trackerd.records.PoseEstimate.to_record`
writes it. :func:`read_poses` reads it strictly: a malformed line raises :class:`InputError` naming
the file and the line; only a truncated *last* line (no final newline: the process writing it was
killed mid-line) is skipped, with a warning.

Axes. trackerd's world is Z up, metres (the calibration's frame). TRC and BVH consumers expect Y up,
so both exporters apply the same proper rotation, the one Pose2Sim uses (``zup2yup``); C3D keeps trackerd's Z-up frame (the laboratory
convention of C3D files) in millimetres::

    (X, Y, Z)_out = (y, z, x)_trackerd        i.e.  p_out = P @ p,  P = [[0,1,0],[0,0,1],[1,0,0]]

A cyclic permutation of the axes: a rotation (det P = +1), not a mirror. Up (+z) becomes +Y; the
world's +x becomes +Z and +y becomes +X. A subject in trackerd's zero pose (facing +x, left side
towards +y) therefore faces +Z with the left side towards +X in the output -- the usual BVH rest
orientation (CMU files face +Z with the left at +X). CSV stays in trackerd's own Z-up frame.

BVH rotations are exact: each joint's local rotation matrix is computed from the 26-DOF state with
the formulas of :func:`trackerd.model.body.forward_kinematics`, conjugated into the output axes
(``P R P^T``) and decomposed into the Euler channel order declared for that joint
(:func:`euler_from_matrix`, general for all six Tait-Bryan orders). The orders are chosen so that
the decomposition reproduces the model's own composition where it is a product of elementary
rotations (e.g. a hip ``Ry(-flex) Rx(abd) Rz(twist)`` becomes ``Xrotation Zrotation Yrotation`` after
the axis change; the shoulder's swing-twist rotation is decomposed into the same channels), and
angles are kept continuous from frame to frame (the equivalent Euler triple nearest the previous
frame is chosen).
"""
from __future__ import annotations

import csv
import io
import json
import logging
import math
import os
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator

import numpy as np

from trackerd.model.body import (DOF_INDEX, DOF_NAMES, JOINT_INDEX, JOINTS, NDOF, NJOINT, BodyDims, forward_kinematics, get_body,
                   hip_rotation, shoulder_rotation)
from trackerd.errors import InputError
from trackerd.records import PoseEstimate

__all__ = ["PoseFile", "read_poses", "resolve_fps", "ZUP_TO_YUP", "zup_to_yup", "yup_to_zup",
           "write_trc", "read_trc", "TRCData", "write_csv", "read_csv", "CSVData",
           "BVHJointSpec", "bvh_skeleton", "local_rotations", "bvh_frame_channels", "write_bvh",
           "euler_from_matrix", "matrix_from_euler", "ExportSummary", "export_poses", "FORMATS",
           "DEFAULT_FPS", "CONVENTIONS", "OPENSIM_MARKERS", "marker_names", "write_c3d", "read_c3d", "C3DData"]

log = logging.getLogger(__name__)

FORMATS = ("trc", "c3d", "bvh", "csv")
DEFAULT_FPS = 25.0

#: Marker names of the TRC and C3D exports: ``trackerd`` (the joint names) or ``opensim`` (the names of
#: Pose2Sim's OpenSim models and marker sets, HALPE_26 / BODY_25B: Hip, Neck, Head, LShoulder, ...).
CONVENTIONS = ("trackerd", "opensim")
#: trackerd joint -> Pose2Sim/OpenSim marker. ``lumbar`` has no counterpart there and keeps its name
#: (OpenSim's inverse kinematics ignores a marker its model does not have).
OPENSIM_MARKERS = {
    "pelvis": "Hip", "lumbar": "lumbar", "neck": "Neck", "head_top": "Head",
    "l_shoulder": "LShoulder", "l_elbow": "LElbow", "l_wrist": "LWrist",
    "r_shoulder": "RShoulder", "r_elbow": "RElbow", "r_wrist": "RWrist",
    "l_hip": "LHip", "l_knee": "LKnee", "l_ankle": "LAnkle",
    "r_hip": "RHip", "r_knee": "RKnee", "r_ankle": "RAnkle",
}


def marker_names(convention: str = "trackerd") -> list[str]:
    """The 16 marker names, in :data:`trackerd.model.body.JOINTS` order, of a :data:`CONVENTIONS` entry."""
    if convention not in CONVENTIONS:
        raise InputError(None, "--convention", f"one of {', '.join(CONVENTIONS)}", convention)
    return list(JOINTS) if convention == "trackerd" else [OPENSIM_MARKERS[j] for j in JOINTS]

#: trackerd (Z up) -> output (Y up): p_out = ZUP_TO_YUP @ p. Pose2Sim's zup2yup: X->Y, Y->Z, Z->X.
ZUP_TO_YUP = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]])


def zup_to_yup(p: np.ndarray) -> np.ndarray:
    """Points (..., 3) from trackerd's Z-up world to the Y-up output frame."""
    return np.asarray(p, dtype=np.float64) @ ZUP_TO_YUP.T


def yup_to_zup(p: np.ndarray) -> np.ndarray:
    """The inverse of :func:`zup_to_yup`."""
    return np.asarray(p, dtype=np.float64) @ ZUP_TO_YUP


# ============================================================================ reading poses.jsonl
@dataclass
class PoseFile:
    """The records of a poses.jsonl file, in file order (frame numbers strictly increasing)."""

    path: Path
    estimates: list[PoseEstimate]
    fps: float | None = None          # a positive ``fps`` recorded in the first record, if any
    truncated_last_line: bool = False  # the last line was cut off and skipped

    def __len__(self) -> int:
        return len(self.estimates)

    def __iter__(self) -> Iterator[PoseEstimate]:
        return iter(self.estimates)

    def __getitem__(self, i):
        return self.estimates[i]

    @property
    def frames(self) -> np.ndarray:
        return np.array([e.frame for e in self.estimates], dtype=np.int64)

    @property
    def states(self) -> np.ndarray:
        """(F, 26) float64, NaN where the file had null."""
        return np.stack([e.state for e in self.estimates])

    @property
    def joints(self) -> np.ndarray:
        """(F, 16, 3) float64 metres, Z up, NaN where the file had null."""
        return np.stack([e.joints for e in self.estimates])

    @property
    def body(self) -> str:
        """The body preset named by the first record that names one ("" if none does)."""
        return next((e.body for e in self.estimates if e.body), "")


def _is_num(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _num_or_nan(v, path, where: str, expected: str) -> float:
    if v is None:
        return math.nan
    if not _is_num(v):
        raise InputError(path, where, expected, v)
    return float(v)


def _num_list(v, n: int | None, path, where: str) -> list[float]:
    what = f"a list of {n} numbers (or null)" if n is not None else "a list of numbers (or null)"
    if not isinstance(v, list) or (n is not None and len(v) != n):
        raise InputError(path, where, what, v)
    return [_num_or_nan(x, path, f"{where}[{i}]", "a number or null") for i, x in enumerate(v)]


def _parse_record(rec, path, line: int) -> tuple[PoseEstimate, dict]:
    """Validate one decoded record and turn it into a PoseEstimate (plus the keys it doesn't model)."""
    at = f"line {line}"
    if not isinstance(rec, dict):
        raise InputError(path, at, "a JSON object (one pose record per line)", type(rec).__name__)
    for key in ("frame", "joints", "state"):
        if key not in rec:
            raise InputError(path, f"{at}: {key}", "a pose record with frame, joints and state (key missing)")
    frame = rec["frame"]
    if not isinstance(frame, int) or isinstance(frame, bool) or frame < 0:
        raise InputError(path, f"{at}: frame", "a non-negative integer frame index", frame)
    joints_in = rec["joints"]
    if not isinstance(joints_in, dict):
        raise InputError(path, f"{at}: joints", f"an object {{name: [x, y, z]}} with the {NJOINT} joints",
                         type(joints_in).__name__)
    missing = [n for n in JOINTS if n not in joints_in]
    extra = [n for n in joints_in if n not in JOINT_INDEX]
    if missing or extra:
        raise InputError(path, f"{at}: joints", f"exactly the joints {JOINTS}",
                         f"missing {missing}, unknown {extra}")
    joints = np.array([_num_list(joints_in[n], 3, path, f"{at}: joints.{n}") for n in JOINTS])
    state = np.array(_num_list(rec["state"], NDOF, path, f"{at}: state"))
    fitness = _num_or_nan(rec.get("fitness"), path, f"{at}: fitness", "a number or null")
    cam_fit = _num_list(rec.get("camera_fitness", []), None, path, f"{at}: camera_fitness")
    cam_ovl = _num_list(rec.get("camera_overlap", []), None, path, f"{at}: camera_overlap")
    gbest = _num_list(rec.get("gbest_history", []), None, path, f"{at}: gbest_history")
    ts = rec.get("tracking_state", "")
    if not isinstance(ts, str):
        raise InputError(path, f"{at}: tracking_state", "a string (initializing, tracking or lost)", ts)
    body = rec.get("body", "")
    if not isinstance(body, str):
        raise InputError(path, f"{at}: body", "a body preset name (string)", body)
    ints = {}
    for key in ("iterations", "particles"):
        v = rec.get(key, 0)
        if not isinstance(v, int) or isinstance(v, bool) or v < 0:
            raise InputError(path, f"{at}: {key}", "a non-negative integer", v)
        ints[key] = v
    timings_in = rec.get("timings", {})
    if not isinstance(timings_in, dict):
        raise InputError(path, f"{at}: timings", "an object {stage: milliseconds}", timings_in)
    timings = {str(k): _num_or_nan(v, path, f"{at}: timings.{k}", "a number of milliseconds")
               for k, v in timings_in.items()}
    if "fps" in rec and not (_is_num(rec["fps"]) and math.isfinite(rec["fps"]) and rec["fps"] > 0):
        raise InputError(path, f"{at}: fps", "a positive frame rate in Hz", rec["fps"])
    est = PoseEstimate(frame=frame, state=state, joints=joints, fitness=fitness, camera_fitness=cam_fit,
                       camera_overlap=cam_ovl, tracking_state=ts, body=body, iterations=ints["iterations"],
                       particles=ints["particles"], gbest_history=gbest, timings=timings)
    return est, rec


def read_poses(path) -> PoseFile:
    """Read a poses.jsonl file strictly (see the module docstring).

    Raises:
        InputError: naming the file and the line for unreadable files, lines that are not JSON
            objects, records with missing or malformed fields, frame numbers that do not increase,
            or a file without any record.
    """
    path = Path(path)
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise InputError(path, "(file)", "an existing poses.jsonl file") from None
    except OSError as e:
        raise InputError(path, "(file)", "a readable poses.jsonl file", str(e)) from None
    lines = data.split(b"\n")
    # A file ending in "\n" splits into [..., b""]: the last element is an unterminated tail otherwise.
    tail_unterminated = lines[-1] != b""
    if not tail_unterminated:
        lines = lines[:-1]
    estimates: list[PoseEstimate] = []
    fps = None
    truncated = False
    prev_frame = None
    for i, raw in enumerate(lines):
        line = i + 1
        if not raw.strip():
            continue
        last = i == len(lines) - 1
        try:
            rec = json.loads(raw.decode("utf-8"))
        except (UnicodeDecodeError, json.JSONDecodeError) as e:
            if last and tail_unterminated:
                log.warning("%s: line %d is truncated (no final newline: the writer was probably killed); "
                            "skipped it", path, line)
                truncated = True
                break
            raise InputError(path, f"line {line}", "one JSON object per line", f"{type(e).__name__}: {e}") from None
        est, full = _parse_record(rec, path, line)
        if prev_frame is not None and est.frame <= prev_frame:
            raise InputError(path, f"line {line}: frame", f"a frame index greater than the previous ({prev_frame})",
                             est.frame)
        prev_frame = est.frame
        if not estimates and "fps" in full:
            fps = float(full["fps"])
        estimates.append(est)
    if not estimates:
        raise InputError(path, "(file)", "at least one pose record", "no records")
    return PoseFile(path=path, estimates=estimates, fps=fps, truncated_last_line=truncated)


def resolve_fps(poses: PoseFile, fps: float | None) -> float:
    """The frame rate to export at: ``fps`` if given, else the file's, else :data:`DEFAULT_FPS`."""
    if fps is not None:
        if not (math.isfinite(fps) and fps > 0):
            raise InputError(None, "--fps", "a positive frame rate in Hz", fps)
        return float(fps)
    if poses.fps is not None:
        return poses.fps
    log.info("%s records no fps; exporting at %.6g Hz (pass --fps to change)", poses.path, DEFAULT_FPS)
    return DEFAULT_FPS


# ============================================================================ output helpers
def _umask() -> int:
    """The process's umask (read by setting it, then putting it back)."""
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def _atomic_write_text(path: Path, text: str) -> Path:
    """Write ``text`` to a temporary sibling and rename it over ``path`` (never a half-written file)."""
    path = Path(path)
    parent = path.parent if str(path.parent) else Path(".")
    if not parent.is_dir():
        raise InputError(path, "(output)", "a path inside an existing directory", str(parent))
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=parent)
    try:
        # mkstemp makes the file 0600; the export gets the permissions any new file gets (the umask)
        os.fchmod(fd, 0o666 & ~_umask())
        with os.fdopen(fd, "w", encoding="utf-8", newline="") as f:
            f.write(text)
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise
    return path


def _fmt(v: float, digits: int = 6) -> str:
    """Fixed-point number, or an empty cell for a missing (NaN) value."""
    return "" if not math.isfinite(v) else f"{v:.{digits}f}"


def _cell(s: str, path, where: str) -> float:
    if s.strip() == "":
        return math.nan
    try:
        return float(s)
    except ValueError:
        raise InputError(path, where, "a number or an empty cell", s) from None


# ============================================================================ TRC
@dataclass
class TRCData:
    """A TRC file's contents (positions as written: the file's units and axes)."""

    data_rate: float
    camera_rate: float
    units: str
    markers: list[str]
    frame_numbers: np.ndarray    # (F,) the Frame# column (1-based)
    times: np.ndarray            # (F,) seconds
    positions: np.ndarray        # (F, M, 3), NaN for empty cells
    orig_data_start_frame: int = 1


def write_trc(poses: PoseFile, path, fps: float, convention: str = "trackerd") -> Path:
    """Write the joints as a TRC marker file for OpenSim, in Pose2Sim's header layout.

    Markers are the 16 joints (:data:`trackerd.model.body.JOINTS`), named by ``convention``
    (:func:`marker_names`), metres, Y up (:func:`zup_to_yup`).
    ``Frame#`` is 1-based (the record's frame + 1) and ``Time`` is ``frame / fps`` (frame 0 at t = 0),
    so dropped frames keep their true times. Missing values (null in poses.jsonl) are empty cells,
    which OpenSim reads as missing markers.
    """
    path = Path(path)
    J = zup_to_yup(poses.joints)
    frames = poses.frames
    n_frames, n_markers = len(frames), NJOINT
    rate = f"{fps:.6g}"
    out = io.StringIO()
    out.write(f"PathFileType\t4\t(X/Y/Z)\t{path.name}\n")
    out.write("DataRate\tCameraRate\tNumFrames\tNumMarkers\tUnits\tOrigDataRate\tOrigDataStartFrame\tOrigNumFrames\n")
    out.write(f"{rate}\t{rate}\t{n_frames}\t{n_markers}\tm\t{rate}\t{int(frames[0]) + 1}\t{n_frames}\n")
    out.write("Frame#\tTime\t" + "\t\t\t".join(marker_names(convention)) + "\t\t\n")
    out.write("\t\t" + "\t".join(f"X{i + 1}\tY{i + 1}\tZ{i + 1}" for i in range(n_markers)) + "\n")
    for k in range(n_frames):
        cells = [str(int(frames[k]) + 1), f"{frames[k] / fps:.6f}"]
        cells += [_fmt(v) for v in J[k].reshape(-1)]
        out.write("\t".join(cells) + "\n")
    return _atomic_write_text(path, out.getvalue())


def _read_text(path: Path, expected: str) -> str:
    """The file's UTF-8 text; a missing file is an InputError naming it."""
    try:
        return path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise InputError(path, "(file)", expected) from None


def read_trc(path) -> TRCData:
    """Parse a TRC file (the layout :func:`write_trc` and Pose2Sim write); strict about the header."""
    path = Path(path)
    text = _read_text(path, "an existing TRC file")
    lines = text.split("\n")
    if len(lines) < 5:
        raise InputError(path, "(header)", "5 header lines (PathFileType, rate names, rate values, markers, axes)",
                         f"{len(lines)} lines")
    if not lines[0].startswith("PathFileType\t4"):
        raise InputError(path, "line 1", "'PathFileType\\t4\\t(X/Y/Z)\\t<name>'", lines[0][:60])
    keys = lines[1].rstrip("\r").split("\t")
    vals = lines[2].rstrip("\r").split("\t")
    if len(keys) != len(vals):
        raise InputError(path, "line 3", f"{len(keys)} values for the keys of line 2", len(vals))
    hdr = dict(zip(keys, vals))
    for k in ("DataRate", "CameraRate", "NumFrames", "NumMarkers", "Units"):
        if k not in hdr:
            raise InputError(path, "line 2", f"a {k} column", keys)
    try:
        data_rate, camera_rate = float(hdr["DataRate"]), float(hdr["CameraRate"])
        n_frames, n_markers = int(hdr["NumFrames"]), int(hdr["NumMarkers"])
        start = int(hdr.get("OrigDataStartFrame", "1"))
    except ValueError:
        raise InputError(path, "line 3", "numeric DataRate, CameraRate, NumFrames, NumMarkers", vals) from None
    names_row = lines[3].rstrip("\r").split("\t")
    if names_row[:2] != ["Frame#", "Time"]:
        raise InputError(path, "line 4", "'Frame#\\tTime\\t<marker names>'", names_row[:2])
    markers = [n for n in names_row[2:] if n != ""]
    if len(markers) != n_markers:
        raise InputError(path, "line 4", f"NumMarkers = {n_markers} marker names", len(markers))
    rows = [ln.rstrip("\r") for ln in lines[5:]]
    rows = [r for r in rows if r.strip() != ""]
    if len(rows) != n_frames:
        raise InputError(path, "(data)", f"NumFrames = {n_frames} data rows", len(rows))
    fnum = np.zeros(n_frames, dtype=np.int64)
    times = np.zeros(n_frames)
    pos = np.full((n_frames, n_markers, 3), np.nan)
    for k, r in enumerate(rows):
        cells = r.split("\t")
        where = f"line {6 + k}"
        if len(cells) < 2 + 3 * n_markers:
            raise InputError(path, where, f"{2 + 3 * n_markers} tab-separated cells", len(cells))
        try:
            fnum[k] = int(cells[0])
        except ValueError:
            raise InputError(path, f"{where}: Frame#", "an integer", cells[0]) from None
        times[k] = _cell(cells[1], path, f"{where}: Time")
        pos[k] = np.array([_cell(c, path, where) for c in cells[2:2 + 3 * n_markers]]).reshape(n_markers, 3)
    return TRCData(data_rate=data_rate, camera_rate=camera_rate, units=hdr["Units"], markers=markers,
                   frame_numbers=fnum, times=times, positions=pos, orig_data_start_frame=start)


# ============================================================================ C3D
@dataclass
class C3DData:
    """A C3D file's point data as :func:`read_c3d` returns it."""

    rate: float
    units: str
    labels: list[str]
    first_frame: int             # 1-based C3D frame number of the first frame (= trackerd frame + 1)
    positions: np.ndarray        # (F, M, 3) in ``units``, NaN where the point is invalid
    residuals: np.ndarray        # (F, M); -1 marks an invalid (missing) point


def _ezc3d():
    try:
        import ezc3d
    except ImportError:
        raise InputError(None, "--to c3d", "the ezc3d package (pip install ezc3d, or trackerd[c3d])",
                         "not installed") from None
    return ezc3d


def write_c3d(poses: PoseFile, path, fps: float, convention: str = "trackerd") -> Path:
    """Write the joints as C3D points with ezc3d.

    Points are the 16 joints labelled by ``convention`` (:func:`marker_names`), in millimetres in
    trackerd's Z-up world, at ``POINT:RATE`` = ``fps``. Frames are contiguous from the first record's
    frame to the last's: the file's first frame number (1-based, as C3D readers count) is the first
    record's frame + 1, as in the TRC export, so C3D frame n is recording frame n - 1. A joint that is
    missing (null, or a frame number absent from poses.jsonl) is an invalid point (residual -1);
    trackerd measures no per-point residual, so a valid point has residual 0. Written to a temporary
    sibling, read back with ezc3d and compared, then renamed over ``path``.
    """
    ezc3d = _ezc3d()
    path = Path(path)
    parent = path.parent if str(path.parent) else Path(".")
    if not parent.is_dir():
        raise InputError(path, "(output)", "a path inside an existing directory", str(parent))
    frames = poses.frames
    first, n = int(frames[0]), int(frames[-1]) - int(frames[0]) + 1
    J = np.full((n, NJOINT, 3), np.nan)
    J[frames - first] = poses.joints * 1000.0
    valid = np.all(np.isfinite(J), axis=2)                         # (F, M)
    pts = np.zeros((4, NJOINT, n))
    pts[:3] = np.where(valid[..., None], J, 0.0).transpose(2, 1, 0)
    pts[3] = 1.0
    c = ezc3d.c3d()
    c["parameters"]["POINT"]["RATE"]["value"] = [float(fps)]
    c["parameters"]["POINT"]["LABELS"]["value"] = tuple(marker_names(convention))
    c["parameters"]["POINT"]["DESCRIPTIONS"]["value"] = tuple(f"trackerd joint {j}" for j in JOINTS)
    c["parameters"]["POINT"]["UNITS"]["value"] = ["mm"]
    c["data"]["points"] = pts
    c["data"]["meta_points"] = {"residuals": np.where(valid, 0.0, -1.0).T[None].astype(np.float64)}
    c["header"]["points"]["first_frame"] = first
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".c3d", dir=parent)
    os.close(fd)
    try:
        c.write(tmp)
        back = read_c3d(tmp)
        ok = (back.positions.shape == (n, NJOINT, 3) and back.first_frame == first + 1
              and np.array_equal(np.isfinite(back.positions[..., 0]), valid)
              and np.allclose(back.positions[valid], J[valid], atol=1e-3, rtol=1e-6))
        if not ok:
            raise InputError(path, "(output)", "a C3D file that reads back as written", "a different file")
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return path


def read_c3d(path) -> C3DData:
    """Read a C3D file's points with ezc3d (invalid points -- residual < 0 -- as NaN)."""
    ezc3d = _ezc3d()
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "(file)", "an existing C3D file")
    try:
        c = ezc3d.c3d(str(path))
    except Exception as e:        # ezc3d raises plain RuntimeError/IOError for malformed files
        raise InputError(path, "(file)", "a readable C3D file", f"{type(e).__name__}: {e}") from None
    P = c["parameters"]["POINT"]
    pts = np.asarray(c["data"]["points"], dtype=np.float64)           # (4, M, F)
    res = np.asarray(c["data"]["meta_points"]["residuals"], dtype=np.float64)[0].T   # (F, M)
    pos = pts[:3].transpose(2, 1, 0).copy()
    pos[res < 0] = np.nan
    units = P["UNITS"]["value"][0] if P["UNITS"]["value"] else ""
    return C3DData(rate=float(P["RATE"]["value"][0]), units=str(units).strip(),
                   labels=[str(x).strip() for x in P["LABELS"]["value"]],
                   first_frame=int(c["header"]["points"]["first_frame"]) + 1, positions=pos, residuals=res)


# ============================================================================ CSV
CSV_FIXED = ["frame", "time", "tracking_state", "fitness"]


def csv_columns() -> list[str]:
    """Header of the CSV export: fixed columns, then joint coordinates, then the 26 DOFs."""
    return CSV_FIXED + [f"{j}_{a}" for j in JOINTS for a in "xyz"] + list(DOF_NAMES)


@dataclass
class CSVData:
    frames: np.ndarray           # (F,)
    times: np.ndarray            # (F,)
    tracking_state: list[str]
    fitness: np.ndarray          # (F,)
    joints: np.ndarray           # (F, 16, 3) metres, trackerd's Z-up world
    states: np.ndarray           # (F, 26)


def write_csv(poses: PoseFile, path, fps: float) -> Path:
    """One row per record: frame, time (frame / fps), tracking state, fitness, joints (m, Z up), DOFs.

    DOF columns are in :data:`trackerd.model.body.DOF_NAMES` order: positions in metres, angles in radians.
    Missing values are empty cells.
    """
    out = io.StringIO()
    w = csv.writer(out, lineterminator="\n")
    w.writerow(csv_columns())
    for e in poses:
        w.writerow([str(e.frame), f"{e.frame / fps:.6f}", e.tracking_state, _fmt(e.fitness, 9)]
                   + [_fmt(v) for v in np.asarray(e.joints).reshape(-1)] + [_fmt(v) for v in e.state])
    return _atomic_write_text(Path(path), out.getvalue())


def read_csv(path) -> CSVData:
    """Parse a CSV written by :func:`write_csv` (strict about the header)."""
    path = Path(path)
    text = _read_text(path, "an existing CSV file")
    rows = list(csv.reader(io.StringIO(text)))
    if not rows or rows[0] != csv_columns():
        raise InputError(path, "line 1", "the header of trackerd's CSV export", rows[0][:6] if rows else None)
    body = rows[1:]
    n = len(body)
    frames = np.zeros(n, dtype=np.int64)
    times = np.zeros(n)
    fit = np.zeros(n)
    states = np.zeros((n, NDOF))
    joints = np.zeros((n, NJOINT, 3))
    ts = []
    ncol = len(rows[0])
    for k, r in enumerate(body):
        where = f"line {k + 2}"
        if len(r) != ncol:
            raise InputError(path, where, f"{ncol} columns", len(r))
        try:
            frames[k] = int(r[0])
        except ValueError:
            raise InputError(path, f"{where}: frame", "an integer", r[0]) from None
        times[k] = _cell(r[1], path, f"{where}: time")
        ts.append(r[2])
        fit[k] = _cell(r[3], path, f"{where}: fitness")
        vals = [_cell(c, path, where) for c in r[4:]]
        joints[k] = np.array(vals[:3 * NJOINT]).reshape(NJOINT, 3)
        states[k] = np.array(vals[3 * NJOINT:])
    return CSVData(frames=frames, times=times, tracking_state=ts, fitness=fit, joints=joints, states=states)


# ============================================================================ rotations / Euler
_AXIS = {"X": 0, "Y": 1, "Z": 2}


def _rot(axis: int, a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    if axis == 0:
        return np.array([[1.0, 0, 0], [0, c, -s], [0, s, c]])
    if axis == 1:
        return np.array([[c, 0, s], [0, 1.0, 0], [-s, 0, c]])
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def _check_order(order: str) -> tuple[int, int, int]:
    if len(order) != 3 or set(order) != {"X", "Y", "Z"}:
        raise ValueError(f"Euler order must be a permutation of 'XYZ', got {order!r}")
    return _AXIS[order[0]], _AXIS[order[1]], _AXIS[order[2]]


def matrix_from_euler(order: str, angles) -> np.ndarray:
    """``R = R_{order[0]}(a0) @ R_{order[1]}(a1) @ R_{order[2]}(a2)`` (radians) -- BVH's convention:
    channels listed left to right multiply left to right, acting on the child's column vectors."""
    i, j, k = _check_order(order)
    a = np.asarray(angles, dtype=np.float64)
    return _rot(i, a[0]) @ _rot(j, a[1]) @ _rot(k, a[2])


def _wrap_near(a: float, ref: float) -> float:
    return a + 2.0 * math.pi * round((ref - a) / (2.0 * math.pi))


def euler_from_matrix(R, order: str, ref=None) -> np.ndarray:
    """Angles (a0, a1, a2) in radians with ``matrix_from_euler(order, angles) == R``.

    Works for every Tait-Bryan order. With ``ref`` (the previous frame's angles) the equivalent triple
    nearest to it is returned -- both solution branches ``(a0, a1, a2)`` and ``(a0 + pi, pi - a1,
    a2 + pi)``, each unwrapped by multiples of 2 pi -- so that channel curves stay continuous.
    Without ``ref``, the branch with the middle angle in [-pi/2, pi/2].
    At gimbal lock (middle angle +-pi/2) the last angle is set to 0 (or to ``ref``'s).
    """
    i, j, k = _check_order(order)
    R = np.asarray(R, dtype=np.float64)
    # +1 for an even permutation (XYZ, YZX, ZXY), -1 for an odd one.
    sign = 1.0 if (j - i) % 3 == 1 else -1.0
    sb = float(np.clip(sign * R[i, k], -1.0, 1.0))
    b = math.asin(sb)
    cb = math.hypot(R[i, i], R[i, j])
    if cb > 1e-9:
        a = math.atan2(-sign * R[j, k], R[k, k])
        c = math.atan2(-sign * R[i, j], R[i, i])
    else:
        # R = R_i(a) R_j(+-pi/2) R_k(c): only a -/+ c is determined; fix c and solve a from R e_j
        # after removing R_k(c) (R e_j = R_i(a) R_j(b) R_k(c) e_j; with c fixed, R R_k(-c) e_j = R_i(a) e_j).
        c = 0.0 if ref is None else float(ref[2])
        M = R @ _rot(k, -c)
        a = math.atan2(sign * M[k, j], M[j, j])
    sols = [np.array([a, b, c])]
    if cb > 1e-9:
        sols.append(np.array([a + math.pi, math.pi - b, c + math.pi]))
    if ref is None:
        return np.array([(x + math.pi) % (2 * math.pi) - math.pi for x in sols[0]])
    ref = np.asarray(ref, dtype=np.float64)
    best = None
    for s in sols:
        s = np.array([_wrap_near(s[m], ref[m]) for m in range(3)])
        d = float(np.sum((s - ref) ** 2))
        if best is None or d < best[0]:
            best = (d, s)
    return best[1]


# ============================================================================ BVH
#: Per-joint BVH rotation channel order. After the change of axes P (x->Z, y->X, z->Y):
#: Rz(yaw) Ry(pitch) Rx(roll) -> Y X Z; limbs Ry(flex) Rx(abd) Rz(twist) -> X Z Y; Ry(flex) alone -> X.
ROOT_ORDER = "YXZ"
JOINT_ORDER = "XZY"


@dataclass
class BVHJointSpec:
    """One BVH joint: its parent (None for the root), OFFSET (output axes, metres) and channels."""

    name: str
    parent: str | None
    offset: np.ndarray
    order: str                        # rotation order, e.g. "XZY" -> "Xrotation Zrotation Yrotation"
    end_site: np.ndarray | None = None
    children: list[str] = field(default_factory=list)

    @property
    def channels(self) -> list[str]:
        rot = [f"{a}rotation" for a in self.order]
        return (["Xposition", "Yposition", "Zposition"] + rot) if self.parent is None else rot


def bvh_skeleton(body: BodyDims) -> list[BVHJointSpec]:
    """The BVH hierarchy of the 26-DOF model, depth-first (the order of the channels in MOTION).

    pelvis (root) -> lumbar -> {neck -> head_top, l_shoulder -> l_elbow -> l_wrist, r_...},
    pelvis -> l_hip -> l_knee -> l_ankle, r_... . The shoulders hang off the lumbar joint (not the neck as in
    :data:`trackerd.model.body.JOINT_PARENTS`, which is for drawing): in the model they move with the torso
    and not with the head nod. The leaf joints (head, wrists, ankles) have zero rotations in the model
    and an End Site for the hand, foot and crown, which carries no data (cosmetic lengths).
    """
    d = body
    P = ZUP_TO_YUP
    z = lambda v: P @ np.asarray(v, dtype=np.float64)  # noqa: E731 - local shorthand for "to output axes"
    spec = [
        ("pelvis", None, [0, 0, 0], ROOT_ORDER, None),
        ("lumbar", "pelvis", [0, 0, d.pelvis_len], JOINT_ORDER, None),
        ("neck", "lumbar", [0, 0, d.torso_len], JOINT_ORDER, None),
        ("head_top", "neck", [0, 0, d.head_len], JOINT_ORDER, [0, 0, 0.25 * d.head_len]),
    ]
    for side, s in (("l", 1.0), ("r", -1.0)):
        spec += [
            (f"{side}_shoulder", "lumbar", [0, s * d.shoulder_half_width, d.torso_len - d.shoulder_drop],
             JOINT_ORDER, None),
            (f"{side}_elbow", f"{side}_shoulder", [0, 0, -d.upper_arm_len], JOINT_ORDER, None),
            (f"{side}_wrist", f"{side}_elbow", [0, 0, -d.lower_arm_len], JOINT_ORDER, [0, 0, -0.35 * d.lower_arm_len]),
        ]
    for side, s in (("l", 1.0), ("r", -1.0)):
        spec += [
            (f"{side}_hip", "pelvis", [0, s * d.hip_half_width, 0], JOINT_ORDER, None),
            (f"{side}_knee", f"{side}_hip", [0, 0, -d.upper_leg_len], JOINT_ORDER, None),
            (f"{side}_ankle", f"{side}_knee", [0, 0, -d.lower_leg_len], JOINT_ORDER,
             [0.3 * d.lower_leg_len, 0, -d.ankle_height]),
        ]
    joints = {name: BVHJointSpec(name, parent, z(off), order, None if end is None else z(end))
              for name, parent, off, order, end in spec}
    for j in joints.values():
        if j.parent is not None:
            joints[j.parent].children.append(j.name)
    # depth-first order from the root (children in declaration order)
    out: list[BVHJointSpec] = []

    def visit(name):
        out.append(joints[name])
        for c in joints[name].children:
            visit(c)

    visit("pelvis")
    return out


def local_rotations(state) -> dict[str, np.ndarray]:
    """Each joint's rotation relative to its BVH parent, in trackerd's axes, for one (26,) state.

    The same products as :func:`trackerd.model.body.forward_kinematics`.
    """
    x = np.asarray(state, dtype=np.float64)
    g = lambda n: float(x[DOF_INDEX[n]])  # noqa: E731
    Rx, Ry, Rz = (lambda a: _rot(0, a)), (lambda a: _rot(1, a)), (lambda a: _rot(2, a))
    I3 = np.eye(3)
    rots = {
        "pelvis": Rz(g("root_yaw")) @ Ry(g("root_pitch")) @ Rx(g("root_roll")),
        "lumbar": Ry(g("torso_flex")) @ Rx(g("torso_lateral")) @ Rz(g("torso_twist")),
        "neck": Ry(g("head_flex")),
        "head_top": I3,
    }
    for side, s in (("l", 1.0), ("r", -1.0)):
        rots[f"{side}_shoulder"] = shoulder_rotation(*(g(f"{side}_shoulder_{d}") for d in ("flex", "abd", "twist")), s)
        rots[f"{side}_elbow"] = Ry(-g(f"{side}_elbow_flex"))
        rots[f"{side}_wrist"] = I3
        rots[f"{side}_hip"] = hip_rotation(*(g(f"{side}_hip_{d}") for d in ("flex", "abd", "twist")), s)
        rots[f"{side}_knee"] = Ry(g(f"{side}_knee_flex"))
        rots[f"{side}_ankle"] = I3
    return rots


def bvh_frame_channels(state, skeleton: list[BVHJointSpec], ref: np.ndarray | None = None) -> np.ndarray:
    """The MOTION values of one frame: root position (output axes, metres), then for each joint its
    Euler angles in **degrees** in the joint's channel order. ``ref`` = the previous frame's values."""
    x = np.asarray(state, dtype=np.float64)
    rots = local_rotations(x)
    P = ZUP_TO_YUP
    vals = [P @ x[0:3]]
    pos = 3
    for j in skeleton:
        Rout = P @ rots[j.name] @ P.T
        r = None if ref is None else np.radians(ref[pos:pos + 3])
        vals.append(np.degrees(euler_from_matrix(Rout, j.order, r)))
        pos += 3
    return np.concatenate(vals)


def _bvh_hierarchy_text(skeleton: list[BVHJointSpec]) -> str:
    by_name = {j.name: j for j in skeleton}
    lines = ["HIERARCHY"]

    def f(v):
        return " ".join(f"{c:.6f}" for c in v)

    def emit(j: BVHJointSpec, depth: int):
        ind = "\t" * depth
        kw = "ROOT" if j.parent is None else "JOINT"
        lines.append(f"{ind}{kw} {j.name}")
        lines.append(f"{ind}{{")
        lines.append(f"{ind}\tOFFSET {f(j.offset)}")
        lines.append(f"{ind}\tCHANNELS {len(j.channels)} {' '.join(j.channels)}")
        for c in j.children:
            emit(by_name[c], depth + 1)
        if j.end_site is not None:
            lines.append(f"{ind}\tEnd Site")
            lines.append(f"{ind}\t{{")
            lines.append(f"{ind}\t\tOFFSET {f(j.end_site)}")
            lines.append(f"{ind}\t}}")
        lines.append(f"{ind}}}")

    emit(skeleton[0], 0)
    return "\n".join(lines) + "\n"


@dataclass
class ExportSummary:
    path: Path
    format: str
    frames: int               # rows / BVH frames written
    fps: float
    body: str = ""
    filled_frames: int = 0    # BVH: frames filled in (gaps in the frame numbers, records without a state)
    max_joint_error_m: float = 0.0   # BVH: largest |FK(state, body) - recorded joint|


def write_bvh(poses: PoseFile, path, fps: float, body: BodyDims) -> ExportSummary:
    """Write a BVH file: the model's hierarchy with OFFSETs from ``body`` and the per-frame channels.

    BVH frames are uniformly spaced at ``1/fps``: frame numbers missing from poses.jsonl and records
    whose state has missing values hold the previous valid pose (counted in ``filled_frames``).
    Warns when the body's FK does not reproduce the recorded joints (> 5 mm): the file was tracked with
    other dimensions, pass ``--body``.
    """
    states = poses.states
    frames = poses.frames
    ok = np.all(np.isfinite(states), axis=1)
    if not ok.any():
        raise InputError(poses.path, "state", "at least one record with a complete 26-value state")
    # FK check on the valid records
    J = forward_kinematics(states[ok], body).joints
    rec = poses.joints[ok]
    err = np.abs(J - rec)
    max_err = float(np.nanmax(err)) if np.isfinite(err).any() else 0.0
    if max_err > 5e-3:
        log.warning("%s: body %r does not reproduce the recorded joints (max deviation %.1f mm); the BVH "
                    "follows the states with this body's dimensions -- pass --body with the tracked body",
                    poses.path, body.name, max_err * 1000)
    skeleton = bvh_skeleton(body)
    first = int(frames[0])
    n_out = int(frames[-1]) - first + 1
    by_frame = {int(f): states[k] for k, f in enumerate(frames) if ok[k]}
    current = states[int(np.argmax(ok))]     # leading frames without a state take the first valid one
    out = io.StringIO()
    out.write(_bvh_hierarchy_text(skeleton))
    out.write(f"MOTION\nFrames: {n_out}\nFrame Time: {1.0 / fps:.8f}\n")
    ref = None
    filled = 0
    for f in range(first, first + n_out):
        s = by_frame.get(f)
        if s is None:
            filled += 1
        else:
            current = s
        vals = bvh_frame_channels(current, skeleton, ref)
        ref = vals
        out.write(" ".join(f"{v:.6f}" for v in vals) + "\n")
    if filled:
        (log.warning if filled > len(poses) else log.info)(
            "%s: %d of %d BVH frames held the previous pose (missing frame numbers or states)", path, filled, n_out)
    p = _atomic_write_text(Path(path), out.getvalue())
    return ExportSummary(path=p, format="bvh", frames=n_out, fps=fps, body=body.name, filled_frames=filled,
                         max_joint_error_m=max_err)


# ============================================================================ front end
def export_poses(src, fmt: str, out, *, fps: float | None = None, body: str | BodyDims | None = None,
                 convention: str = "trackerd") -> ExportSummary:
    """Read ``src`` (poses.jsonl) and write ``out`` as ``fmt`` (trc, c3d, bvh or csv).

    ``body`` (BVH only): a preset name, a preset YAML path or BodyDims; default: the preset the
    records name (``body`` field), else "medium". ``convention`` (TRC and C3D): the marker names,
    :data:`CONVENTIONS`.
    """
    if fmt not in FORMATS:
        raise InputError(None, "--to", f"one of {', '.join(FORMATS)}", fmt)
    marker_names(convention)
    poses = read_poses(src)
    rate = resolve_fps(poses, fps)
    if fmt == "trc":
        p = write_trc(poses, out, rate, convention)
        return ExportSummary(path=p, format=fmt, frames=len(poses), fps=rate)
    if fmt == "c3d":
        p = write_c3d(poses, out, rate, convention)
        return ExportSummary(path=p, format=fmt, frames=int(poses.frames[-1] - poses.frames[0]) + 1, fps=rate)
    if fmt == "csv":
        p = write_csv(poses, out, rate)
        return ExportSummary(path=p, format=fmt, frames=len(poses), fps=rate)
    if isinstance(body, BodyDims):
        dims = body
    else:
        name = body or poses.body or "medium"
        dims = get_body(name)
    return write_bvh(poses, out, rate, dims)
