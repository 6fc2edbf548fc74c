"""The web viewer in a real browser: ``trackerd replay --rerun web`` serves rerun's web viewer and its
relay; headless Chromium (Debian's package) driven by Playwright opens the printed URL, and the test
checks what is drawn: the 3D view holds the body's fitness colours where the body projects (from the
eye the blueprint sets), and the blueprint tree lists the views and, opened, the body and the
cameras (read with tesseract OCR: the viewer draws its UI into a canvas, so there is no DOM to query).

Needs ``chromium`` and ``tesseract-ocr`` (Debian) and ``playwright`` (PyPI); .ci/run installs them.
Without one, the test skips and names what is missing. ``TRACKERD_WEB_SHOTS=DIR`` also copies the
screenshots there (docs/img/web_viewer*.jpg are those, saved as JPEG).
"""
from __future__ import annotations

import colorsys
import contextlib
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from tiny import env_for_subprocess, tiny_recording

ROOT = Path(__file__).resolve().parent.parent
CHROMIUM = os.environ.get("TRACKERD_CHROMIUM", "/usr/bin/chromium")
# rerun 0.47's 3D eye, measured on the blueprint's eye (camera centres against their drawn position):
# focal length = 0.9 x the view's height in pixels (vertical field of view about 58 degrees).
FOCAL_PER_HEIGHT = 0.90
VIEWPORT = {"width": 1280, "height": 800}
CHROME_ARGS = ["--no-sandbox", "--disable-gpu", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
               "--no-first-run", "--disable-background-networking", "--disable-component-update", "--disable-sync"]
FRAME_WAIT_MS = 240_000         # one frame of the software rasterizer on a loaded 2-core machine
DEADLINE_S = 420.0


def _missing() -> str | None:
    what = []
    try:
        import playwright.sync_api  # noqa: F401
    except ImportError:
        what.append("the playwright package (pip install playwright)")
    if not Path(CHROMIUM).exists():
        what.append(f"{CHROMIUM} (apt-get install chromium)")
    if shutil.which("tesseract") is None:
        what.append("tesseract (apt-get install tesseract-ocr)")
    try:
        import rerun  # noqa: F401
    except ImportError:
        what.append("rerun-sdk")
    return "; ".join(what) or None


pytestmark = [pytest.mark.slow,
              pytest.mark.skipif(_missing() is not None, reason=f"real-browser test needs {_missing()}")]


# ------------------------------------------------------------------------------------------- the replay
class Replay:
    """``trackerd replay REC --rerun web 127.0.0.1:0`` in a subprocess; ``url`` once it printed it."""

    def __init__(self, recording: Path, tmp: Path, extra: list[str] = ()):
        self.poses = tmp / "poses.jsonl"
        tracker = {"advanced": {"init_particles": 40, "init_iterations": 3, "init_rounds": 1, "init_headings": 1}}
        # A short replay (its 40 frame sets at 1x) that keeps serving afterwards (--rerun-linger): the
        # browser, late on a loaded machine, still gets the whole run from the relay and draws it.
        cmd = [sys.executable, "-m", "trackerd", "replay", str(recording), "--speed", "1",
               "--tracking-size", "160x90", "--rerun-linger", "900",
               "--particles", "40", "--iterations", "4", "--device", "cpu", "--tracker", json.dumps(tracker),
               "--endpoint", "tcp://127.0.0.1:*", "--poses", str(self.poses),
               "--rerun", "web", "127.0.0.1:0", "--rerun-relay-port", "0", *extra]
        self.proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                                     env=env_for_subprocess(PYTHONPATH=str(ROOT)), cwd=str(tmp),
                                     preexec_fn=lambda: os.nice(5))
        self.lines: list[str] = []
        self.url: str | None = None
        self._got_url = threading.Event()
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        for line in self.proc.stdout:
            self.lines.append(line)
            m = re.search(r"rerun web viewer: open (http://\S+)", line)
            if m and self.url is None:
                self.url = m.group(1)
                self._got_url.set()
        self._got_url.set()

    def wait_url(self, timeout: float = 120.0) -> str:
        self._got_url.wait(timeout)
        assert self.url, "replay printed no web viewer URL:\n" + "".join(self.lines[-30:])
        return self.url

    def output(self) -> str:
        return "".join(self.lines)

    def stop(self, timeout: float = 30.0) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
        try:
            rc = self.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            rc = self.proc.wait(10)
        self._reader.join(5)
        return rc

    def poses_so_far(self) -> list[dict]:
        if not self.poses.exists():
            return []
        out = []
        for line in self.poses.read_text().splitlines():
            try:
                out.append(json.loads(line))
            except ValueError:      # the line being written
                pass
        return out


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    return tiny_recording(tmp_path_factory.mktemp("web") / "rec", frames=40, cameras=4, size=(240, 135))


# ------------------------------------------------------------------------------------------- the picture
def view_rect(img: np.ndarray) -> tuple[int, int, int, int]:
    """(x0, y0, x1, y1) of the 3D view: the bounding box of its solid background colour."""
    from trackerd.outputs.viewer import VIEW_BACKGROUND

    bgr = np.array(VIEW_BACKGROUND[::-1], dtype=np.int16)
    mask = np.all(np.abs(img.astype(np.int16) - bgr) <= 3, axis=2)
    assert mask.sum() > 50_000, "no 3D view with the blueprint's background colour on the page"
    ys, xs = np.nonzero(mask)
    return int(xs.min()), int(ys.min()), int(xs.max()) + 1, int(ys.max()) + 1


def project(points: np.ndarray, eye: np.ndarray, target: np.ndarray, rect) -> np.ndarray:
    """World points -> page pixels for the 3D view's eye (pinhole, Z up)."""
    fwd = target - eye
    fwd /= np.linalg.norm(fwd)
    right = np.cross(fwd, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    up = np.cross(right, fwd)
    d = np.asarray(points, dtype=np.float64) - eye
    x, y, z = d @ right, d @ up, d @ fwd
    x0, y0, x1, y1 = rect
    f = FOCAL_PER_HEIGHT * (y1 - y0)
    return np.stack([(x0 + x1) / 2 + f * x / z, (y0 + y1) / 2 - f * y / z], axis=1)


def fitness_hue_mask(img: np.ndarray, hues: tuple[float, float]) -> np.ndarray:
    """Pixels saturated enough to be the body's fitness colour, with a hue in ``hues`` (degrees)."""
    import cv2

    hsv = cv2.cvtColor(img, cv2.COLOR_BGR2HSV).astype(np.float64)
    h = hsv[..., 0] * 2.0
    lo, hi = hues
    return (hsv[..., 1] > 90) & (hsv[..., 2] > 50) & (h >= lo) & (h <= hi)


def body_box(poses: list[dict], eye, target, rect, pad: float = 0.2) -> tuple[int, int, int, int]:
    """Page box around where the body of every pose so far projects (joints padded by the cones' radii)."""
    J = np.array([list(p["joints"].values()) for p in poses], dtype=np.float64).reshape(-1, 3)
    lo, hi = J.min(axis=0) - pad, J.max(axis=0) + pad
    corners = np.array([[a, b, c] for a in (lo[0], hi[0]) for b in (lo[1], hi[1]) for c in (lo[2], hi[2])])
    uv = project(corners, eye, target, rect)
    x0, y0, x1, y1 = rect
    return (max(int(uv[:, 0].min()), x0), max(int(uv[:, 1].min()), y0),
            min(int(uv[:, 0].max()) + 1, x1), min(int(uv[:, 1].max()) + 1, y1))


def expected_hues(poses: list[dict]) -> tuple[float, float]:
    """The hue range (degrees) of the fitness colours of the poses so far, widened for shading."""
    from trackerd.outputs.viewer import fitness_color

    hs = []
    for p in poses:
        r, g, b = (fitness_color(p["fitness"])[:3] / 255.0).tolist()
        hs.append(colorsys.rgb_to_hsv(r, g, b)[0] * 360.0)
    return max(min(hs) - 12.0, 0.0), max(hs) + 12.0


# ------------------------------------------------------------------------------------------- OCR
def ocr_words(img: np.ndarray, region) -> list[tuple[str, int, int, int, int]]:
    """Words (text, x, y, w, h in page pixels) that tesseract reads in ``region`` (x0, y0, x1, y1), over
    several scalings (one reading misses a character that another gets)."""
    import cv2

    x0, y0, x1, y1 = region
    gray = cv2.cvtColor(img[y0:y1, x0:x1], cv2.COLOR_BGR2GRAY)
    words = []
    for scale, binar in ((2, False), (3, True), (4, True), (4, False)):
        big = cv2.resize(gray, None, fx=scale, fy=scale, interpolation=cv2.INTER_LANCZOS4)
        if binar:
            big = cv2.threshold(big, 0, 255, cv2.THRESH_BINARY + cv2.THRESH_OTSU)[1]
        ok, png = cv2.imencode(".png", big)
        res = subprocess.run(["tesseract", "stdin", "stdout", "--psm", "6", "tsv"], input=png.tobytes(),
                             capture_output=True, timeout=120)
        for row in res.stdout.decode("utf-8", "replace").splitlines()[1:]:
            f = row.split("\t")
            if len(f) == 12 and f[11].strip():
                words.append((f[11].strip(), x0 + int(f[6]) // scale, y0 + int(f[7]) // scale,
                              int(f[8]) // scale, int(f[9]) // scale))
    return words


# tesseract's usual misreadings in the viewer's small UI font (read, meant)
_CONFUSED = {("i", "1"), ("l", "1"), ("|", "1"), ("o", "0")}


def _reads_as(read: str, name: str) -> bool:
    """``read`` is ``name``, allowing the usual misread characters and an icon glued to the front."""
    read = re.sub(r"[^\w.,()]", "", read).strip("().,").lower()
    name = name.lower()
    for cand in {read, read[-len(name):]} if len(read) <= len(name) + 2 else {read}:
        if len(cand) == len(name) and all(a == b or (a, b) in _CONFUSED for a, b in zip(cand, name)):
            return True
    return False


def find_word(words, name: str):
    """The first word read as ``name`` (see :func:`_reads_as`), or None."""
    return next((w for w in words if _reads_as(w[0], name)), None)


# ------------------------------------------------------------------------------------------- the test
def _shot(page, path: Path) -> np.ndarray:
    import cv2

    page.screenshot(path=str(path), timeout=FRAME_WAIT_MS)
    return cv2.imread(str(path))


def _keep(paths: list[Path]) -> None:
    out = os.environ.get("TRACKERD_WEB_SHOTS")
    if out:
        Path(out).mkdir(parents=True, exist_ok=True)
        for p in paths:
            shutil.copy(p, Path(out) / p.name)


TREE_INDENT = 19        # px per level of rerun's blueprint tree (the expander sits left of the row's icon)


def _tree_row(words, name: str) -> tuple[float, float]:
    """(x of the word's left edge, y of its middle) of the tree row ``name``."""
    w = find_word(words, name)
    assert w is not None, f"{name!r} not in the blueprint tree; read: {sorted({x[0] for x in words})}"
    return w[1], w[2] + w[4] / 2


def _click(page, x: float, y: float) -> None:
    """Click, then park the pointer on the 3D view (a hovered row is drawn highlighted, which OCR misreads)."""
    page.mouse.click(x, y)
    time.sleep(1.0)
    page.mouse.move(500, 120)
    time.sleep(2.0)


def _swarm_mask(img: np.ndarray) -> np.ndarray:
    """Pixels of the particles' colour (SWARM_COLOR blended over the dark background: a light blue)."""
    import cv2

    hsv = cv2.cvtColor(img, cv2.COLOR_BGR2HSV).astype(np.float64)
    h = hsv[..., 0] * 2.0
    return (hsv[..., 1] > 60) & (hsv[..., 2] > 80) & (h >= 190) & (h <= 225)


def _wait_for_body(page, rp: Replay, eye, target, tmp_path: Path, *, swarm: bool = False):
    """Screenshots until the 3D view shows the body's fitness colours where the body projects (and,
    with ``swarm``, the particles' colour there too): (screenshot path, image), or a failed assertion."""
    t0 = time.monotonic()
    i = 0
    path = None
    while time.monotonic() - t0 < DEADLINE_S:
        time.sleep(5.0)
        path = tmp_path / f"web_viewer_{i}.png"
        img = _shot(page, path)
        i += 1
        if rp.proc.poll() is not None:
            break
        poses = rp.poses_so_far()
        if len(poses) < 3 or "stream ended" not in rp.output():
            continue
        try:
            rect = view_rect(img)
        except AssertionError:
            continue        # the viewer is still loading
        bx0, by0, bx1, by1 = body_box(poses, eye, target, rect)
        w, h = bx1 - bx0, by1 - by0
        ok = True
        for mask, need in ((fitness_hue_mask(img, expected_hues(poses)), 60),) + (((_swarm_mask(img), 15),) if swarm
                                                                                else ()):
            inside = int(mask[by0:by1, bx0:bx1].sum())
            # the same box in the view's top corner (floor far away and sky, never the body) as a control
            control = int(mask[rect[1]:rect[1] + h, rect[0]:rect[0] + w].sum())
            ok = ok and inside >= need and inside > 5 * control
        if ok:
            return path, img
    assert rp.proc.poll() is None, "the replay died:\n" + rp.output()[-3000:]
    raise AssertionError(f"no {'body and swarm' if swarm else 'body'} colours where the body projects within "
                         f"{DEADLINE_S:.0f} s ({len(rp.poses_so_far())} poses published); last screenshot {path}")


def _check_exit(rp: Replay, rc: int) -> None:
    out = rp.output()
    assert rc == 0, out[-3000:]
    m = re.search(r"replay finished \(eos\): (\d+) frame sets produced, (\d+) tracked, (\d+) poses published", out)
    assert m and int(m.group(3)) > 0, out[-3000:]


PANEL = (0, 190, 200, VIEWPORT["height"] - 30)      # the blueprint tree on the page


@contextlib.contextmanager
def viewer_page(recording: Path, tmp_path: Path, extra: list[str] = ()):
    """A replay with ``--rerun web`` (and ``extra``), its URL open in headless Chromium: yields
    (replay, url, page, shots); the shots are kept (TRACKERD_WEB_SHOTS) and the replay's clean exit
    checked when the block ends."""
    from playwright.sync_api import sync_playwright

    rp = Replay(recording, tmp_path, extra)
    shots: list[Path] = []
    try:
        url = rp.wait_url()
        with sync_playwright() as pw:
            browser = pw.chromium.launch(executable_path=CHROMIUM, headless=True, args=CHROME_ARGS)
            try:
                page = browser.new_page(viewport=VIEWPORT)
                page.goto(url, timeout=FRAME_WAIT_MS)
                yield rp, url, page, shots
            finally:
                browser.close()
    finally:
        _keep(shots)
        rc = rp.stop()
    _check_exit(rp, rc)


def _eye(recording: Path):
    from trackerd.formats.calibration import load_calibration
    from trackerd.outputs.viewer import default_eye

    return default_eye(load_calibration(recording / "calibration.toml"))


def test_browser_draws_the_replay_body_and_lists_the_entities(recording, tmp_path):
    eye, target = _eye(recording)
    with viewer_page(recording, tmp_path) as (rp, url, page, shots):
        assert url.startswith("http://127.0.0.1:") and "url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A" in url
        path, img = _wait_for_body(page, rp, eye, target, tmp_path)
        shutil.copy(path, tmp_path / "web_viewer.jpg")
        shots.append(tmp_path / "web_viewer.jpg")

        # the blueprint tree: the views, then (opened) the entities under the 3D view
        words = ocr_words(img, PANEL)
        for name in ("3D", "tracking", "cameras", "cam1", "cam2", "cam3", "cam4", "fitness", "latency"):
            assert find_word(words, name), f"view {name!r} not in the blueprint tree; read: " \
                                           f"{sorted({w[0] for w in words})}"
        arrow = None
        for name, child in (("3D", "world"), ("world", "estimate"), ("estimate", "body")):
            left, y = _tree_row(words, name)
            # the expander: left of the row's icon; one indent further right per level
            arrow = left - 31 if arrow is None else arrow + TREE_INDENT
            for _ in range(4):      # the loaded browser drops a click now and then: try again
                _click(page, arrow, y)
                img = _shot(page, tmp_path / f"web_viewer_tree_{name}.png")
                words = ocr_words(img, PANEL)
                if find_word(words, child):
                    break
        shots.append(tmp_path / "web_viewer_tree_estimate.png")
        for name in ("estimate", "body", "joints"):
            assert find_word(words, name), f"entity {name!r} not in the opened tree; read: " \
                                           f"{sorted({w[0] for w in words})}"
        rows = {round(w[2] / 8) for w in words if _reads_as(w[0], "cameras")}
        assert len(rows) >= 2, "the opened tree lists no /world/cameras entity beside the cameras view"


def test_browser_draws_the_swarm_with_rerun_swarm(recording, tmp_path):
    """``--rerun-swarm``: the particles in the 3D view around the body, and the gbest-per-iteration plot."""
    eye, target = _eye(recording)
    with viewer_page(recording, tmp_path, ["--rerun-swarm"]) as (rp, url, page, shots):
        path, img = _wait_for_body(page, rp, eye, target, tmp_path, swarm=True)
        shutil.copy(path, tmp_path / "web_viewer_swarm.jpg")
        shots.append(tmp_path / "web_viewer_swarm.jpg")
        words = ocr_words(img, PANEL)
        assert find_word(words, "gbest"), f"no 'PSO gbest' view in the tree; read: {sorted({w[0] for w in words})}"
