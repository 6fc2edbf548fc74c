#!/usr/bin/env python3
"""Time per frame against particles (the paper's Fig. 9) from `trackerd bench --json` files.

  python scripts/plot_bench.py OUT.png LABEL=BENCH.json [LABEL=BENCH.json ...]

Each file contributes its 4-camera, 480x270 points (the particle sweep and the Table I rows) on each
device. The paper's GPU and CPU figures (4 cameras, 480x270, 10 iterations) are drawn beside them.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

PAPER = {"paper GPU (4x GTX 590)": {100: 45.4, 300: 61.7, 1000: 110.8},
         "paper CPU": {100: 169.5, 300: 439.8, 1000: 1378.1}}


def series(path: Path) -> dict[str, dict[int, float]]:
    """{device: {particles: mean ms}} over the file's 4-camera 480x270 rows."""
    doc = json.loads(path.read_text())
    out: dict[str, dict[int, float]] = {}
    for row in doc.get("results", []) + doc.get("sweeps", []):
        if row["cameras"] == 4 and (row["width"], row["height"]) == (480, 270):
            out.setdefault(row["device"], {})[int(row["particles"])] = float(row["mean_ms"])
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("out")
    ap.add_argument("inputs", nargs="+", metavar="LABEL=BENCH.json")
    a = ap.parse_args()
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(7, 4.5))
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    for spec in a.inputs:
        label, sep, file = spec.partition("=")
        if not sep:
            raise SystemExit(f"{spec}: expected LABEL=BENCH.json")
        for device, pts in sorted(series(Path(file)).items()):
            if not pts:
                continue
            xs = sorted(pts)
            ax.plot(xs, [pts[x] for x in xs], "o-", label=f"{label}, {device}")
    for label, pts in PAPER.items():
        xs = sorted(pts)
        ax.plot(xs, [pts[x] for x in xs], "s--", color="grey", alpha=0.7, label=label)
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("particles (4 cameras, 480x270, 10 iterations)")
    ax.set_ylabel("ms per frame")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(a.out, dpi=110)
    print(f"wrote {a.out}")


if __name__ == "__main__":
    main()
