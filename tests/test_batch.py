"""trackerd batch: every (recording, configuration, seed) tracked as trackerd track tracks it, on the
local pool of worker processes (and on Ray where it is installed); resumable; a killed task retried;
a failing one reported; a stop keeps what finished."""
import json
import shutil
from pathlib import Path

import pytest

from tiny import read_jsonl, tiny_recording, tiny_tracker
from trackerd.batch.execute import run_plan
from trackerd.batch.plan import (Configuration, finished_record, load_configurations, parse_seeds, plan_batch,
                                 tracker_configurations)
from trackerd.batch.runner import FAULT_ENV, open_runner
from trackerd.cli import main
from trackerd.errors import ConfigError

SEEDS = [1, 2]


def _tracker() -> dict:
    t = tiny_tracker(0)
    t.pop("seed")
    return t


def _poses(path: Path) -> list[dict]:
    """A poses file's lines without their timings (the only part that differs from run to run)."""
    lines = read_jsonl(path)
    for line in lines:
        line.pop("timings")
    return lines


def _tasks(out: Path) -> list[Path]:
    return sorted(out.glob("runs/*/*/*/task.json"))


@pytest.fixture(scope="module")
def recordings(tmp_path_factory) -> list[Path]:
    root = tmp_path_factory.mktemp("recs")
    return [tiny_recording(root / f"rec{n}", frames=n) for n in (3, 4, 5)]


@pytest.fixture(scope="module")
def batch(recordings, tmp_path_factory):
    """3 recordings x 2 seeds through ``trackerd batch`` on the local backend, 2 workers."""
    out = tmp_path_factory.mktemp("batch")
    rc = main(["batch", *map(str, recordings), "--out", str(out), "--seeds", "1-2", "--backend", "local",
               "--cpus", "2", "--tracker", "tiny=" + json.dumps(_tracker()), "--quiet"])
    return rc, out


def _track(recording: Path, seed: int, out: Path) -> Path:
    assert main(["track", str(recording), "--out", str(out), "--seed", str(seed), "--tracker",
                 json.dumps(_tracker()), "--quiet"]) == 0
    return out


def test_batch_poses_equal_trackerd_track(batch, recordings, tmp_path):
    rc, out = batch
    assert rc == 0
    tasks = _tasks(out)
    assert len(tasks) == 6
    seen = set()
    for meta in tasks:
        rec = json.loads(meta.read_text())
        assert rec["attempt"] == 1 and rec["configuration"] == "tiny"
        seed = rec["key"]["seed"]
        recording = Path(rec["recording"])
        seen.add((recording.name, seed))
        mine = _poses(meta.parent / "poses.jsonl")
        assert len(mine) == rec["frames"] == int(recording.name[3:])
        assert mine == _poses(_track(recording, seed, tmp_path / f"{recording.name}.{seed}.jsonl"))
        assert rec["accuracy"]["frames"] == rec["frames"]
    assert seen == {(r.name, s) for r in recordings for s in SEEDS}
    doc = json.loads((out / "summary.json").read_text())
    assert doc["tasks"] == {"planned": 6, "finished": 6, "finished_before": 0, "ran": 6, "failed": 0, "retried": 0,
                            "interrupted": False, "not_run": 0}
    rows = {r["recording"]: r for r in doc["recordings"]}
    assert sorted(rows) == ["rec3", "rec4", "rec5"]
    assert rows["rec4"]["frames"] == [4] and rows["rec4"]["done"] == SEEDS
    assert sum(rows["rec4"]["states"].values()) == 8
    assert rows["rec4"]["accuracy"]["seeds"] == 2
    md = (out / "summary.md").read_text()
    assert "| rec5 | tiny | 2/2 | 5 |" in md


def test_rerun_skips_finished_tasks(batch, recordings, capsys):
    _, out = batch
    stamps = {p: p.stat().st_mtime_ns for p in out.glob("runs/*/*/*/*")}
    rc = main(["batch", *map(str, recordings), "--out", str(out), "--seeds", "1-2", "--backend", "local",
               "--tracker", "tiny=" + json.dumps(_tracker()), "--quiet"])
    assert rc == 0
    assert "6 finished before, 0 to run" in capsys.readouterr().out
    assert {p: p.stat().st_mtime_ns for p in out.glob("runs/*/*/*/*")} == stamps
    assert json.loads((out / "summary.json").read_text())["tasks"]["finished_before"] == 6


def test_changed_or_partial_result_is_tracked_again(batch, recordings, tmp_path):
    _, out = batch
    copy = tmp_path / "out"
    shutil.copytree(out, copy)
    conf = Configuration("tiny", {"tracker": _tracker()})
    plan = plan_batch(recordings, [conf], SEEDS, "cpu", copy)
    assert plan.todo == []
    victim = plan.tasks[0].folder / "poses.jsonl"
    victim.write_text(victim.read_text().splitlines(keepends=True)[0])      # a cut poses file
    (plan.tasks[1].folder / "task.json").unlink()                              # stopped before task.json
    plan = plan_batch(recordings, [conf], SEEDS, "cpu", copy)
    assert [t.id for t in plan.todo] == [plan.tasks[0].id, plan.tasks[1].id]
    # another configuration (a field changed) is another task, in a folder of its own
    other = plan_batch(recordings, [Configuration("tiny", {"tracker": {**_tracker(), "particles": 17}})], SEEDS,
                       "cpu", copy)
    assert len(other.todo) == 6 and not {t.folder for t in other.tasks} & {t.folder for t in plan.tasks}


def test_killed_task_is_retried_and_completes(recordings, tmp_path, monkeypatch):
    monkeypatch.setenv(FAULT_ENV, "exit:2")      # each first attempt's worker process ends at frame 2
    (tmp_path / "tmp").mkdir()
    monkeypatch.setenv("TMPDIR", str(tmp_path / "tmp"))     # the workers' temporary folders
    plan = plan_batch(recordings[:1], [Configuration("tiny", {"tracker": _tracker()})], [1], "cpu", tmp_path)
    with open_runner("local", cpus=1, progress=False) as runner:
        outcome, doc = run_plan(plan, runner)
    assert (outcome.done, outcome.failed, outcome.retried) == (1, 0, 1)
    assert list((tmp_path / "tmp").iterdir()) == []     # the killed worker's folder removed by the retry
    for t in plan.tasks:
        rec = finished_record(t)
        assert rec is not None and rec["attempt"] == 2
        assert _poses(t.folder / "poses.jsonl") == _poses(_track(Path(t.recording), t.key["seed"],
                                                                 tmp_path / f"track{t.key['seed']}.jsonl"))
    assert doc["tasks"]["retried"] == 1 and doc["tasks"]["failed"] == 0


def test_failing_task_is_reported_then_rerun(recordings, tmp_path, monkeypatch):
    conf = [Configuration("tiny", {"tracker": _tracker()})]
    monkeypatch.setenv(FAULT_ENV, "raise:1")     # every attempt fails at its first frame
    plan = plan_batch(recordings[:1], conf, [1], "cpu", tmp_path)
    with open_runner("local", cpus=1, progress=False) as runner:
        outcome, doc = run_plan(plan, runner)
    assert (outcome.done, outcome.failed) == (0, 1)
    folder = plan.tasks[0].folder
    failed = json.loads((folder / "failed.json").read_text())
    assert failed["attempts"] == 2 and "failure injected at frame 1" in failed["error"]
    assert "Traceback" in failed["detail"]
    assert not (folder / "task.json").exists()
    assert doc["failed"][0]["seed"] == 1 and "failure injected" in (tmp_path / "summary.md").read_text()
    monkeypatch.delenv(FAULT_ENV)
    plan = plan_batch(recordings[:1], conf, [1], "cpu", tmp_path)
    assert len(plan.todo) == 1
    with open_runner("local", cpus=1, progress=False) as runner:
        outcome, _ = run_plan(plan, runner)
    assert outcome.done == 1 and (folder / "task.json").exists() and not (folder / "failed.json").exists()


def test_stop_keeps_finished_tasks(recordings, tmp_path):
    conf = [Configuration("tiny", {"tracker": _tracker()})]
    plan = plan_batch(recordings[:2], conf, SEEDS, "cpu", tmp_path)

    def stop(task):
        raise KeyboardInterrupt       # Ctrl-C as the first result is stored

    with open_runner("local", cpus=1, progress=False) as runner:
        outcome, doc = run_plan(plan, runner, after_result=stop)
    assert outcome.interrupted and outcome.done == 1
    assert len(_tasks(tmp_path)) == 1
    assert doc["tasks"]["interrupted"] and doc["tasks"]["not_run"] == 3
    assert not list(tmp_path.rglob("*.tmp"))
    plan = plan_batch(recordings[:2], conf, SEEDS, "cpu", tmp_path)
    assert len(plan.todo) == 3


def test_configuration_errors_name_file_and_key(tmp_path, recordings):
    bad = tmp_path / "batch.yaml"
    bad.write_text("configurations:\n  fast: {tracker: {particles: 100}, seed: 3}\n")
    with pytest.raises(ConfigError, match=r"batch.yaml: configurations.fast.seed: expected no seed here"):
        load_configurations(bad)
    bad.write_text("configurations:\n  fast: {trackr: {}}\n")
    with pytest.raises(ConfigError, match=r"configurations.fast.trackr: expected one of particles"):
        load_configurations(bad)
    bad.write_text("configurations:\n  fast: {tracker: {no_such_field: 1}}\n")
    with pytest.raises(ConfigError, match="no_such_field"):
        plan_batch(recordings[:1], load_configurations(bad), [1], "cpu", tmp_path / "out")
    with pytest.raises(ConfigError, match=r"--tracker: \(value\): expected a JSON object or LABEL=JSON"):
        tracker_configurations(["fast"])
    assert parse_seeds("1-3,7,2") == [1, 2, 3, 7]
    with pytest.raises(Exception, match="seeds like 1-10"):
        parse_seeds("3-1")
    with pytest.raises(ConfigError, match="--address: expected no cluster address with --backend local"):
        open_runner("local", address="auto")


@pytest.mark.slow
def test_ray_backend(recordings, tmp_path, monkeypatch):
    """A local Ray cluster of 2 CPU workers: 3 recordings x 2 seeds equal trackerd track; a rerun
    skips all six; a task whose worker is killed mid-way is retried and the batch completes."""
    ray = pytest.importorskip("ray")
    conf = [Configuration("tiny", {"tracker": _tracker()})]
    monkeypatch.setenv(FAULT_ENV, "exit:2")
    try:
        with open_runner("ray", cpus=2, progress=False) as runner:
            plan = plan_batch(recordings, conf, SEEDS, "cpu", tmp_path / "out")
            outcome, doc = run_plan(plan, runner)
    finally:
        if ray.is_initialized():
            ray.shutdown()
    assert (outcome.done, outcome.failed, outcome.retried) == (6, 0, 6)
    for t in plan.tasks:
        assert finished_record(t)["attempt"] == 2
        assert _poses(t.folder / "poses.jsonl") == _poses(
            _track(Path(t.recording), t.key["seed"], tmp_path / f"{t.id}.jsonl"))
    assert plan_batch(recordings, conf, SEEDS, "cpu", tmp_path / "out").todo == []


def test_shipped_recording_tracks_the_same(batch, recordings, tmp_path):
    """A recording sent with its task (unpacked by the worker) gives the poses of the folder read in place."""
    _, out = batch
    conf = [Configuration("tiny", {"tracker": _tracker()})]
    plan = plan_batch(recordings[:1], conf, [1], "cpu", tmp_path, ship="always")
    with open_runner("local", cpus=1, progress=False) as runner:
        outcome, _ = run_plan(plan, runner)
    assert outcome.done == 1 and finished_record(plan.tasks[0])["shipped"] is True
    here = plan_batch(recordings[:1], conf, [1], "cpu", out).tasks[0]
    assert here.record is not None and not here.record["shipped"]
    assert _poses(plan.tasks[0].folder / "poses.jsonl") == _poses(here.folder / "poses.jsonl")


def test_config_file_configurations(recordings, tmp_path):
    """Configurations from a YAML file, one of two passes: each equals trackerd track with those options."""
    conf = tmp_path / "batch.yaml"
    tiny = json.dumps(_tracker())
    conf.write_text(f"configurations:\n  one: {{frames: 3, tracker: {tiny}}}\n"
                    f"  two_pass: {{frames: 3, passes: 2, tracker: {tiny}}}\n")
    out = tmp_path / "out"
    assert main(["batch", str(recordings[1]), "--out", str(out), "--config", str(conf), "--seeds", "4",
                 "--backend", "local", "--cpus", "1", "--quiet"]) == 0
    rows = {r["configuration"]: r for r in json.loads((out / "summary.json").read_text())["recordings"]}
    for label, extra in (("one", []), ("two_pass", ["--passes", "2"])):
        (meta,) = out.glob(f"runs/*/{label}.*/seed4.cpu/task.json")
        mine = _poses(meta.parent / "poses.jsonl")
        ref = tmp_path / f"{label}.jsonl"
        assert main(["track", str(recordings[1]), "--out", str(ref), "--seed", "4", "--frames", "3", "--tracker", tiny,
                     "--quiet", *extra]) == 0
        assert mine == _poses(ref)
        assert rows[label]["frames"] == [3]
        assert rows[label]["from_backward"] == sum(line.get("pass") == "backward" for line in mine)
    assert {line["pass"] for line in mine} <= {"forward", "backward"}
