"""The pose2sim wheel from PyPI (its demo data: calibration files, checkerboard images), downloaded
once into a cache with ``pip download`` and never committed; tests skip cleanly when it cannot be had."""
from __future__ import annotations

import os
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

P2S_VERSION = "0.10.49"


def cache_dir() -> Path:
    return Path(os.environ.get("TRACKERD_CACHE", Path.home() / ".cache" / "trackerd")) / "pose2sim"


def pose2sim_wheel(download: bool = True) -> Path:
    """The cached wheel; downloaded when missing (``download``), else the test is skipped."""
    cache = cache_dir()
    wheels = sorted(cache.glob(f"pose2sim-{P2S_VERSION}-*.whl"))
    if wheels:
        return wheels[0]
    if not download:
        pytest.skip("the pose2sim wheel is not cached")
    cache.mkdir(parents=True, exist_ok=True)
    try:
        r = subprocess.run([sys.executable, "-m", "pip", "download", "--no-deps", "--disable-pip-version-check",
                            f"pose2sim=={P2S_VERSION}", "-d", str(cache)], capture_output=True, text=True, timeout=600)
    except (OSError, subprocess.TimeoutExpired) as e:
        pytest.skip(f"cannot download pose2sim=={P2S_VERSION} (its demo data): {e}")
    wheels = sorted(cache.glob(f"pose2sim-{P2S_VERSION}-*.whl"))
    if r.returncode != 0 or not wheels:
        pytest.skip(f"cannot download pose2sim=={P2S_VERSION} (no network?): {r.stderr.strip()[-300:]}")
    return wheels[0]


def pose2sim_member_folder(prefix: str) -> Path:
    """The wheel's members under ``prefix`` (a folder path ending in '/'), extracted once into the cache;
    returns the extracted folder."""
    target = cache_dir() / P2S_VERSION / "files"
    folder = target / prefix
    done = folder / ".complete"
    if done.is_file():
        return folder
    wheel = pose2sim_wheel()
    try:
        with zipfile.ZipFile(wheel) as z:
            members = [n for n in z.namelist() if n.startswith(prefix) and not n.endswith("/")]
            if not members:
                pytest.skip(f"pose2sim {P2S_VERSION} has nothing under {prefix}")
            for n in members:
                out = target / n
                out.parent.mkdir(parents=True, exist_ok=True)
                tmp = out.with_name(out.name + ".part")
                tmp.write_bytes(z.read(n))
                tmp.replace(out)
    except (zipfile.BadZipFile, OSError) as e:
        pytest.skip(f"unusable pose2sim wheel {wheel}: {e}")
    done.write_text("")
    return folder
