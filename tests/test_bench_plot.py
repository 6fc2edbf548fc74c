"""scripts/plot_bench.py: the time-against-particles figure from `trackerd bench --json` files."""
import json
import subprocess
import sys
from pathlib import Path

import cv2
import pytest

ROOT = Path(__file__).resolve().parent.parent


def _row(device, cameras, particles, mean_ms, width=480, height=270):
    """One row as `trackerd bench --json` writes it (trackerd.bench.pso.BenchResult)."""
    return {"device": device, "cameras": cameras, "particles": particles, "iterations": 10, "width": width,
            "height": height, "frames": 10, "mean_ms": mean_ms, "sd_ms": 0.01 * mean_ms, "p50_ms": mean_ms,
            "max_ms": 1.1 * mean_ms, "graph": True, "covered_px": 4000.0}


def _bench_json(path: Path) -> Path:
    """A bench file with Table I rows (1 and 4 cameras) and a GPU sweep (sizes and particles)."""
    results = [_row(dev, cams, p, ms * cams * p / 100)
               for dev, ms in (("cpu", 70.0), ("cuda:0", 0.4)) for cams in (1, 4) for p in (100, 300, 1000)]
    sweeps = [_row("cuda:0", 4, p, 0.4 * 4 * p / 100) for p in (2000, 10000)]
    sweeps += [_row("cuda:0", 4, 300, 99.0, 960, 540)]          # another size: not a point of the figure
    path.write_text(json.dumps({"environment": "test", "iterations": 10, "results": results, "sweeps": sweeps}))
    return path


def test_plot_from_bench_json(tmp_path):
    src = _bench_json(tmp_path / "bench.json")
    spec = ROOT / "scripts" / "plot_bench.py"
    sys.path.insert(0, str(spec.parent))
    try:
        import plot_bench
    finally:
        sys.path.pop(0)
    pts = plot_bench.series(src)
    # only the 4-camera 480x270 rows, from Table I and the sweep alike, per device
    assert set(pts) == {"cpu", "cuda:0"}
    assert sorted(pts["cpu"]) == [100, 300, 1000]
    assert sorted(pts["cuda:0"]) == [100, 300, 1000, 2000, 10000]
    assert pts["cuda:0"][300] == pytest.approx(4.8) and pts["cpu"][1000] == pytest.approx(2800.0)
    out = tmp_path / "fig.png"
    r = subprocess.run([sys.executable, str(spec), str(out), f"GPU={src}"], capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 0, r.stderr
    img = cv2.imread(str(out))
    assert img is not None and img.shape[0] > 300 and img.shape[1] > 500 and img.std() > 10
    bad = subprocess.run([sys.executable, str(spec), str(out), str(src)], capture_output=True, text=True, timeout=120)
    assert bad.returncode != 0 and "LABEL=BENCH.json" in bad.stderr
