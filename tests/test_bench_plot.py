"""scripts/plot_bench.py: the time-against-particles figure from a committed benchmark JSON."""
import subprocess
import sys
from pathlib import Path

import cv2

ROOT = Path(__file__).resolve().parent.parent


def test_plot_from_the_h100_benchmark(tmp_path):
    src = ROOT / "docs" / "bench" / "h100_s4" / "bench_gpu.json"
    spec = ROOT / "scripts" / "plot_bench.py"
    sys.path.insert(0, str(spec.parent))
    try:
        import plot_bench
    finally:
        sys.path.pop(0)
    pts = plot_bench.series(src)
    assert set(pts) == {"cpu", "cuda:0"} and sorted(pts["cuda:0"]) == [100, 300, 1000, 2000, 5000, 10000]
    assert pts["cuda:0"][10000] > pts["cuda:0"][100] and pts["cpu"][1000] > 100 * pts["cuda:0"][1000]
    out = tmp_path / "fig.png"
    r = subprocess.run([sys.executable, str(spec), str(out), f"H100={src}"], capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 0, r.stderr
    img = cv2.imread(str(out))
    assert img is not None and img.shape[0] > 300 and img.shape[1] > 500 and img.std() > 10
    bad = subprocess.run([sys.executable, str(spec), str(out), str(src)], capture_output=True, text=True, timeout=120)
    assert bad.returncode != 0 and "LABEL=BENCH.json" in bad.stderr
