"""``trackerd bench --pipeline`` on the CPU device with tiny sizes: the stage table and the daemon runs."""
from __future__ import annotations

import json

import pytest
import yaml

from tiny import tiny_tracker
from trackerd.cli import main


@pytest.mark.timeout(240)
def test_bench_pipeline_cpu_tiny(tmp_path, capsys):
    cfg = tmp_path / "tracker.yaml"
    cfg.write_text(yaml.safe_dump({"tracker": tiny_tracker(3)}))
    out = tmp_path / "b.json"
    rc = main(["bench", "--pipeline", "--device", "cpu", "--cameras", "2", "--input-size", "128x72",
               "--tracking-size", "64x36", "--pipeline-frames", "6", "--stage-sets", "4", "--warmup", "1",
               "--tracker-config", str(cfg), "--json", str(out)])
    assert rc == 0
    text = capsys.readouterr().out
    doc = json.loads(out.read_text())
    assert doc["setup"]["cameras"] == 2 and doc["setup"]["tracking"] == "64x36"
    assert doc["setup"]["particles"] == 16 and doc["setup"]["iterations"] == 2
    names = list(doc["stages"])
    assert names[0] == "decode" and "processing device" in names
    assert "PSO frame, host maps" in names and "PSO frame, device maps" in names
    for name, st in doc["stages"].items():
        assert st["n"] == (5 if name == "decode" else 3) and 0 < st["p50"] <= st["max"], name
        assert f"| {name} |" in text
    assert [r["path"] for r in doc["daemon"]] == ["host", "device"]
    for r in doc["daemon"]:
        assert r["frames"] == r["tracked"] == 6 and r["drops"] == 0
        assert r["sets_per_s"] > 0 and r["latency"]["n"] == 5
        assert r["stages"]["estimation"] > 0 and r["stages"]["processing"] > 0
        assert f"| {r['path']} | " in text


def test_bench_pipeline_rejects_a_list_of_cameras(tmp_path, capsys):
    assert main(["bench", "--pipeline", "--device", "cpu", "--cameras", "1,2", "--json", str(tmp_path / "x.json")]) != 0
    assert "--cameras" in capsys.readouterr().err
