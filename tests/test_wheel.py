"""The package as a user installs it: a wheel built from the tree holds the body presets and the
bundled clip, reports the one version, and, unpacked outside the source tree (no editable install),
synthesises and tracks a recording with the default body."""
from __future__ import annotations

import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

from tiny import env_for_subprocess

ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("wheel")
    r = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w", str(out), str(ROOT)],
                       capture_output=True, text=True, timeout=600)
    if r.returncode != 0 and ("Could not find a version that satisfies" in r.stderr
                              or "No matching distribution" in r.stderr):
        pytest.skip("the build requirements (setuptools, wheel) cannot be fetched here")
    assert r.returncode == 0, r.stderr
    (whl,) = out.glob("trackerd-*.whl")
    return whl


def test_wheel_holds_the_data_and_one_version(wheel):
    import trackerd
    names = zipfile.ZipFile(wheel).namelist()
    for preset in ("xsmall", "small", "medium", "large"):
        assert f"trackerd/data/bodies/{preset}.yaml" in names
    assert "trackerd/data/cmu_131_01.bvh" in names
    assert not any(n.startswith(("tests/", "scripts/", "docs/")) for n in names)
    assert wheel.name.startswith(f"trackerd-{trackerd.__version__}-")


def test_unpacked_wheel_tracks_a_recording_with_the_default_body(wheel, tmp_path):
    site = tmp_path / "site"
    zipfile.ZipFile(wheel).extractall(site)
    env = env_for_subprocess()
    env["PYTHONPATH"] = str(site)          # this tree's trackerd is not importable
    env.pop("TRACKERD_BODIES", None)
    rec, poses = tmp_path / "rec", tmp_path / "poses.jsonl"
    run = lambda *a: subprocess.run([sys.executable, "-m", "trackerd", *a], cwd=tmp_path, env=env,
                                    capture_output=True, text=True, timeout=300)
    r = run("synth", "--cameras", "3", "--size", "120x68", "--frames", "4", "--out", str(rec))
    assert r.returncode == 0, r.stderr
    where = subprocess.run([sys.executable, "-c", "import trackerd; print(trackerd.__file__)"], env=env,
                           capture_output=True, text=True, cwd=tmp_path).stdout
    assert where.startswith(str(site)), where
    r = run("track", str(rec), "--out", str(poses), "--particles", "16", "--iterations", "2",
            "--tracker", '{"advanced": {"init_particles": 24, "init_iterations": 2, "init_rounds": 1, '
                         '"init_headings": 1}}')
    assert r.returncode == 0, r.stderr
    assert len(poses.read_text().splitlines()) == 4
