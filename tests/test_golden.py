"""The golden track (tests/golden.py): the shipped tracker on a small synthetic recording, fixed seeds,
CPU device, gives exactly the poses of tests/data/golden_track.json. A change to the tracker's code
that is not meant to change its tracks (a refactoring, a removed option) must keep this passing."""
import json

import pytest

import golden


@pytest.fixture(scope="module")
def rec(tmp_path_factory):
    return golden.recording(tmp_path_factory.mktemp("golden") / "rec")


@pytest.mark.parametrize("name", sorted(golden.RUNS))
def test_golden_track(rec, tmp_path, name):
    want = json.loads(golden.GOLDEN.read_text())[name]
    got = golden.track(rec, tmp_path / "p.jsonl", golden.RUNS[name])
    assert len(got) == len(want) == golden.FRAMES
    for k, (g, w) in enumerate(zip(got, want)):
        assert g == w, f"{name}: frame {k} differs from the golden track"
