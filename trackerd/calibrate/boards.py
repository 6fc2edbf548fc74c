"""Calibration boards: the ``--board`` specification, the board's 3-D points, detection in an image and
rendering of the board's texture.

Specifications (sizes in metres):

* ``checkerboard:COLSxROWS:SQUARE`` -- a chessboard with COLS x ROWS **inner corners** (Pose2Sim's
  ``intrinsics_corners_nb``), squares SQUARE m a side: ``checkerboard:4x7:0.060``.
* ``charuco:COLSxROWS:SQUARE:MARKER:DICT`` -- a ChArUco board of COLS x ROWS **squares** (OpenCV's and
  anipose's convention), squares SQUARE m, ArUco markers MARKER m, dictionary DICT (``4X4_50``,
  ``DICT_5X5_100``, ...): ``charuco:5x7:0.040:0.030:4X4_50``.

Board frame (both kinds): x along a row of corners, y down the columns as the board's front is seen, z
into the board (x, y, z right-handed), metres, origin at corner 0. A checkerboard's corner 0 is the
one whose diagonal neighbour square inside the board is dark; detections are reordered to that
convention (:func:`canonical_checkerboard_order`), which makes the ordering unique when one of COLS,
ROWS is even and the other odd (:attr:`Board.orientation_unique`). ChArUco corners carry their ids, so
their ordering is always unique; the frame is OpenCV's (``CharucoBoard.getChessboardCorners``) moved
so that corner 0 is the origin.
"""
from __future__ import annotations

import re
from dataclasses import dataclass, field

import cv2
import numpy as np

from trackerd.errors import InputError

__all__ = ["Board", "Detection", "parse_board", "detect_board", "board_texture", "canonical_checkerboard_order",
           "ARUCO_DICTS"]

#: ArUco dictionaries accepted in a ChArUco specification (the name without ``DICT_`` is accepted too).
ARUCO_DICTS = tuple(sorted(n[5:] for n in dir(cv2.aruco) if n.startswith("DICT_") and n[5:].upper() == n[5:]))

_SPEC_HELP = ("checkerboard:COLSxROWS:SQUARE (inner corners, metres) or charuco:COLSxROWS:SQUARE:MARKER:DICT "
              "(squares, metres, ArUco dictionary such as 4X4_50)")

#: Largest image side searched at full resolution; larger images are searched on a reduced copy and the
#: corners refined at full resolution (the chessboard search is many times slower on 2-megapixel frames).
SEARCH_MAX_SIDE = 1100


@dataclass(frozen=True)
class Board:
    """A calibration board. See the module docstring for the frame."""

    kind: str                 # "checkerboard" | "charuco"
    cols: int                 # checkerboard: inner corners per row; charuco: squares per row
    rows: int                 # checkerboard: inner corners per column; charuco: squares per column
    square: float             # m
    marker: float = 0.0       # charuco marker side, m
    dictionary: str = ""      # charuco: ArUco dictionary name without DICT_
    spec: str = ""

    @property
    def corner_grid(self) -> tuple[int, int]:
        """(corners per row, corners per column)."""
        return (self.cols, self.rows) if self.kind == "checkerboard" else (self.cols - 1, self.rows - 1)

    @property
    def n_corners(self) -> int:
        a, b = self.corner_grid
        return a * b

    @property
    def object_points(self) -> np.ndarray:
        """(N, 3) float64 corner positions in the board frame (m), index = row * corners_per_row + col."""
        a, b = self.corner_grid
        jj, ii = np.mgrid[0:b, 0:a]
        pts = np.stack([ii.ravel() * self.square, jj.ravel() * self.square, np.zeros(a * b)], axis=1)
        return pts.astype(np.float64)

    @property
    def orientation_unique(self) -> bool:
        """Whether every detection has one ordering (so several cameras agree on the board's frame)."""
        return self.kind == "charuco" or (self.cols + self.rows) % 2 == 1

    @property
    def min_corners(self) -> int:
        """Fewest corners a detection needs to be used (a checkerboard is all or nothing)."""
        return self.n_corners if self.kind == "checkerboard" else max(6, self.n_corners // 4)

    def charuco_board(self):
        """The ``cv2.aruco.CharucoBoard`` of a ChArUco board."""
        d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, "DICT_" + self.dictionary))
        return cv2.aruco.CharucoBoard((self.cols, self.rows), self.square, self.marker, d)

    def size_m(self) -> tuple[float, float]:
        """Outer size of the printed pattern (width, height) in metres."""
        if self.kind == "checkerboard":
            return ((self.cols + 1) * self.square, (self.rows + 1) * self.square)
        return (self.cols * self.square, self.rows * self.square)


@dataclass
class Detection:
    """Board corners found in one image."""

    ids: np.ndarray           # (n,) int: indices into Board.object_points
    corners: np.ndarray       # (n, 2) float64 pixels (OpenCV convention: (0, 0) = centre of the top-left pixel)
    image_size: tuple[int, int]
    sharpness: float = 0.0    # variance of the Laplacian over the board's bounding box
    source: str = ""          # file name, or "video.mp4#frame"
    key: str = ""             # what synchronises views across cameras (image index or frame number)
    extra: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return int(self.ids.size)


def parse_board(spec: str) -> Board:
    """Parse a ``--board`` specification (module docstring); :class:`InputError` naming it otherwise."""
    text = str(spec).strip()
    parts = text.split(":")
    kind = parts[0].lower()
    if kind not in ("checkerboard", "charuco"):
        raise InputError(None, "--board", _SPEC_HELP, spec)
    want = 3 if kind == "checkerboard" else 5
    if len(parts) != want:
        raise InputError(None, "--board", f"{want} fields separated by ':' for a {kind}: {_SPEC_HELP}", spec)
    m = re.fullmatch(r"(\d+)[xX](\d+)", parts[1])
    if not m:
        raise InputError(None, "--board", f"COLSxROWS as two whole numbers such as 4x7 ({_SPEC_HELP})", parts[1])
    cols, rows = int(m.group(1)), int(m.group(2))
    low = 2 if kind == "checkerboard" else 3
    if cols < low or rows < low or cols > 100 or rows > 100:
        what = "inner corners" if kind == "checkerboard" else "squares"
        raise InputError(None, "--board", f"{low}..100 {what} per side", f"{cols}x{rows}")
    try:
        square = float(parts[2])
    except ValueError:
        raise InputError(None, "--board", "the square size in metres, such as 0.060", parts[2]) from None
    if not (np.isfinite(square) and 0.001 <= square <= 2.0):
        raise InputError(None, "--board", "a square size of 0.001..2 m (metres, not millimetres)", parts[2])
    if kind == "checkerboard":
        return Board("checkerboard", cols, rows, square, spec=text)
    try:
        marker = float(parts[3])
    except ValueError:
        raise InputError(None, "--board", "the marker size in metres, such as 0.030", parts[3]) from None
    if not (np.isfinite(marker) and 0 < marker < square):
        raise InputError(None, "--board", f"a marker size below the square size ({square:g} m)", parts[3])
    name = parts[4].upper()
    name = name[5:] if name.startswith("DICT_") else name
    if name not in ARUCO_DICTS:
        raise InputError(None, "--board", f"an ArUco dictionary, one of {', '.join(ARUCO_DICTS)}", parts[4])
    return Board("charuco", cols, rows, square, marker, name, spec=text)


# ----------------------------------------------------------------------------- detection
def _gray(image: np.ndarray) -> np.ndarray:
    if image.ndim == 2:
        return image
    return cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)


def _sharpness(gray: np.ndarray, corners: np.ndarray) -> float:
    x0, y0 = np.floor(corners.min(axis=0)).astype(int)
    x1, y1 = np.ceil(corners.max(axis=0)).astype(int)
    h, w = gray.shape
    x0, y0, x1, y1 = max(0, x0), max(0, y0), min(w, x1 + 1), min(h, y1 + 1)
    if x1 - x0 < 3 or y1 - y0 < 3:
        return 0.0
    return float(cv2.Laplacian(gray[y0:y1, x0:x1], cv2.CV_64F).var())


def _sample(gray: np.ndarray, pts: np.ndarray, radius: int) -> np.ndarray:
    """Mean intensity in a (2r+1)^2 window around each point (clipped to the image)."""
    h, w = gray.shape
    out = np.empty(len(pts))
    for k, (x, y) in enumerate(pts):
        xi, yi = int(round(x)), int(round(y))
        win = gray[max(0, yi - radius): min(h, yi + radius + 1), max(0, xi - radius): min(w, xi + radius + 1)]
        out[k] = float(win.mean()) if win.size else np.nan
    return out


def canonical_checkerboard_order(gray: np.ndarray, corners: np.ndarray, cols: int, rows: int) -> np.ndarray:
    """Reorder detected checkerboard corners (rows of ``cols``) to the board convention.

    1. Mirror the rows if the board's x, y axes appear clockwise-reversed (the board seen from the front
       has x right-ish and y down-ish in the image: a positive 2-D cross product, z into the image).
    2. Turn the order by 180 degrees if the square diagonally inside from corner 0 is the light one
       (compared with its neighbour along the row, so that lighting does not matter).
    """
    G = np.asarray(corners, dtype=np.float64).reshape(rows, cols, 2)
    vx = G[0, -1] - G[0, 0]
    vy = G[-1, 0] - G[0, 0]
    if vx[0] * vy[1] - vx[1] * vy[0] < 0:
        G = G[:, ::-1]
    spacing = float(np.median(np.linalg.norm(np.diff(G, axis=1), axis=-1)))
    r = max(1, int(0.15 * spacing))
    first = G[0:2, 0:2].reshape(-1, 2).mean(axis=0)
    if cols >= 3:
        beside = G[0:2, 1:3].reshape(-1, 2).mean(axis=0)
    else:
        beside = G[1:3, 0:2].reshape(-1, 2).mean(axis=0)
    a, b = _sample(gray, np.stack([first, beside]), r)
    if a > b:
        G = G[::-1, ::-1]
    return G.reshape(-1, 2)


def _find_checkerboard(gray: np.ndarray, cols: int, rows: int) -> np.ndarray | None:
    h, w = gray.shape
    s = min(1.0, SEARCH_MAX_SIDE / max(h, w))
    small = gray if s == 1.0 else cv2.resize(gray, (round(w * s), round(h * s)), interpolation=cv2.INTER_AREA)
    ok, c = cv2.findChessboardCornersSB(small, (cols, rows), flags=cv2.CALIB_CB_EXHAUSTIVE)
    if not ok:
        # the classic detector, with its quick test for a board first (without it, a frame without the
        # board costs seconds)
        ok, c = cv2.findChessboardCorners(small, (cols, rows), flags=cv2.CALIB_CB_ADAPTIVE_THRESH
                                          | cv2.CALIB_CB_NORMALIZE_IMAGE | cv2.CALIB_CB_FAST_CHECK)
    if not ok:
        return None
    c = c.reshape(-1, 2).astype(np.float64)
    if s != 1.0:
        sx, sy = small.shape[1] / w, small.shape[0] / h
        c = np.stack([(c[:, 0] + 0.5) / sx - 0.5, (c[:, 1] + 0.5) / sy - 0.5], axis=1)
    # refinement window: a third of the smallest corner spacing, so that it never reaches a neighbour
    G = c.reshape(rows, cols, 2)
    gaps = [np.linalg.norm(np.diff(G, axis=1), axis=-1).min() if cols > 1 else np.inf,
            np.linalg.norm(np.diff(G, axis=0), axis=-1).min() if rows > 1 else np.inf]
    half = int(np.clip(min(gaps) / 3.0, 2, 11))
    crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 50, 1e-4)
    ref = cv2.cornerSubPix(gray, c.astype(np.float32).reshape(-1, 1, 2), (half, half), (-1, -1), crit)
    return ref.reshape(-1, 2).astype(np.float64)


def detect_board(image: np.ndarray, board: Board, *, source: str = "", key: str = "") -> Detection | None:
    """Find ``board`` in ``image`` (BGR or grey). None when it is not found (or too few ChArUco corners).

    Checkerboards: OpenCV's sector-based detector (``findChessboardCornersSB``), the classic one (with
    its quick check) when it fails, on a copy reduced to :data:`SEARCH_MAX_SIDE`, then ``cornerSubPix`` at full resolution and
    the canonical ordering. ChArUco: ``cv2.aruco.CharucoDetector`` (markers, then interpolated and
    sub-pixel refined chessboard corners).
    """
    gray = _gray(np.asarray(image))
    if gray.dtype != np.uint8:
        raise InputError(source or None, "image", "8-bit images", str(gray.dtype))
    h, w = gray.shape
    if board.kind == "checkerboard":
        c = _find_checkerboard(gray, board.cols, board.rows)
        if c is None:
            return None
        c = canonical_checkerboard_order(gray, c, board.cols, board.rows)
        ids = np.arange(board.n_corners)
    else:
        det = cv2.aruco.CharucoDetector(board.charuco_board())
        cc, ci, _, _ = det.detectBoard(gray)
        if ci is None or len(ci) < board.min_corners:
            return None
        c = cc.reshape(-1, 2).astype(np.float64)
        ids = ci.reshape(-1).astype(np.int64)
        order = np.argsort(ids)
        c, ids = c[order], ids[order]
    return Detection(ids=ids, corners=c, image_size=(w, h), sharpness=_sharpness(gray, c), source=source, key=key)


# ----------------------------------------------------------------------------- rendering
def board_texture(board: Board, px_per_square: int = 64, margin_squares: float = 0.5) -> tuple[np.ndarray, np.ndarray]:
    """The board's printed pattern as an 8-bit grey image, and the 3x3 map from board metres to its pixels.

    Returns ``(image, H)`` with ``[u, v, 1] ~ H @ [x, y, 1]`` for a point (x, y) of the board frame; a white
    margin of ``margin_squares`` squares surrounds the pattern. Pixel centres are at integer coordinates.
    """
    s = board.square
    ppm = px_per_square / s
    if board.kind == "checkerboard":
        nx, ny = board.cols + 1, board.rows + 1
        # the pattern's outer corner in board coordinates: one square before corner 0
        ox, oy = -s, -s
        pat = np.zeros((ny * px_per_square, nx * px_per_square), np.uint8)
        for b in range(ny):
            for a in range(nx):
                if (a + b) % 2 == 1:    # square (1, 1), inside from corner 0, is dark
                    pat[b * px_per_square:(b + 1) * px_per_square, a * px_per_square:(a + 1) * px_per_square] = 255
    else:
        nx, ny = board.cols, board.rows
        ox, oy = -s, -s    # OpenCV's first inner corner is one square in from the pattern's corner
        pat = board.charuco_board().generateImage((nx * px_per_square, ny * px_per_square), marginSize=0)
    m = int(round(margin_squares * px_per_square))
    img = cv2.copyMakeBorder(pat, m, m, m, m, cv2.BORDER_CONSTANT, value=255)
    # pixel u covers [u - 0.5, u + 0.5]: the pattern's outer corner (board ox, oy) is at pixel m - 0.5
    H = np.array([[ppm, 0.0, m - 0.5 - ox * ppm], [0.0, ppm, m - 0.5 - oy * ppm], [0.0, 0.0, 1.0]])
    return img, H
