"""WCET timing log: real TimingLog files, summary statistics, truncation, the diagram and the CLI."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest

from trackerd.cli import main
from trackerd.errors import InputError
from trackerd.outputs.timing import TimingLog, draw_timing_diagram, format_summary, read_log, summarize

PERIOD = 1000.0 / 60.0


def write_log(path, n=200, seed=0, period=PERIOD, deadline=None, skip_every=0):
    """A log with random, realistic stage durations; returns the records TimingLog wrote."""
    rng = np.random.default_rng(seed)
    recs = []
    t_mono0 = time.monotonic()
    t_wall0 = time.time()
    with TimingLog(path, period, deadline_ms=deadline) as tl:
        frame = 0
        for i in range(n):
            if skip_every and i and i % skip_every == 0:
                frame += 1          # one frame never published
            tc = t_mono0 + frame * period / 1e3
            acq = (tc, tc + rng.uniform(0.5, 2.5) / 1e3)
            proc_start = acq[1] + rng.exponential(0.5) / 1e3
            proc = (proc_start, proc_start + rng.uniform(2, 5) / 1e3)
            est_end = proc[1] + rng.gamma(4.0, 2.5) / 1e3          # heavy tail: some > period
            est = (proc[1], est_end)
            pub = (est_end + 5e-5, est_end + 5e-5 + rng.uniform(0.02, 0.2) / 1e3)
            recs.append(tl.record(frame=frame, seq=i, spans={"acquisition": acq, "processing": proc,
                                                             "estimation": est, "publish": pub},
                                  t_capture=t_wall0 + (tc - t_mono0), t_publish=t_wall0 + (pub[1] - t_mono0),
                                  drops={"publish_queue": i // 50}))
            frame += 1
    return recs


def test_log_lines_are_json_with_spans(tmp_path):
    p = tmp_path / "timing.jsonl"
    recs = write_log(p, n=20)
    lines = p.read_text().splitlines()
    assert len(lines) == 21
    hdr = json.loads(lines[0])
    assert hdr["type"] == "header" and hdr["format"] == "trackerd-timing" and hdr["period_ms"] == pytest.approx(PERIOD)
    r = json.loads(lines[5])
    assert r == recs[4]
    assert set(r["ms"]) == {"acquisition", "queue_wait", "processing", "estimation", "publish"}
    for s, (a, b) in r["span"].items():
        assert b >= a and r["ms"][s] == pytest.approx((b - a) * 1e3, abs=1e-3)
    # queue_wait derived between acquisition end and processing start
    assert r["span"]["queue_wait"] == [r["span"]["acquisition"][1], r["span"]["processing"][0]]
    assert r["end_to_end_ms"] == pytest.approx((r["span"]["publish"][1] - r["span"]["acquisition"][0]) * 1e3, abs=1e-2)


def test_deadline_miss_and_overrun_definitions(tmp_path):
    with TimingLog(tmp_path / "t.jsonl", 10.0, deadline_ms=30.0) as tl:
        ok = tl.record(frame=0, seq=0, spans={"estimation": (0.0, 0.008)}, end_to_end_ms=25.0)
        late = tl.record(frame=1, seq=1, spans={"estimation": (0.0, 0.008)}, end_to_end_ms=31.0)
        slow = tl.record(frame=2, seq=2, spans={"estimation": (0.0, 0.012)}, end_to_end_ms=20.0)
        queued = tl.record(frame=3, seq=3, spans={"queue_wait": (0.0, 0.05), "estimation": (0.05, 0.055)},
                           end_to_end_ms=29.0)
    assert (ok["deadline_miss"], ok["overrun"]) == (False, False)
    assert (late["deadline_miss"], late["overrun"]) == (True, False)      # latency > deadline
    assert (slow["deadline_miss"], slow["overrun"]) == (False, True)      # a stage > period
    assert queued["overrun"] is False                                     # waiting is not work
    assert tl.deadline_misses == 1 and tl.overruns == 1 and tl.frames == 4


def test_summary_equals_numpy_percentiles(tmp_path):
    p = tmp_path / "timing.jsonl"
    recs = write_log(p, n=300, seed=3)
    s = summarize(p)
    assert s["frames"] == 300 and s["runs"] == 1
    for stage in ("acquisition", "queue_wait", "processing", "estimation", "publish"):
        v = np.array([r["ms"][stage] for r in recs])
        st = s["stages"][stage]
        assert st["count"] == 300
        assert st["mean"] == pytest.approx(v.mean())
        for q in (50, 95, 99):
            assert st[f"p{q}"] == pytest.approx(np.percentile(v, q))
        assert st["max"] == pytest.approx(v.max())
    e = np.array([r["end_to_end_ms"] for r in recs])
    assert s["end_to_end"]["p99"] == pytest.approx(np.percentile(e, 99))
    assert s["end_to_end"]["max"] == pytest.approx(e.max())
    assert s["deadline_misses"] == int((e > PERIOD).sum()) > 0
    assert s["overruns"] == sum(r["overrun"] for r in recs) > 0
    assert s["drops"] == {"publish_queue": 299 // 50} and s["drops_total"] == 5
    # another deadline re-evaluates latency misses only
    s2 = summarize(p, deadline_ms=25.0)
    assert s2["deadline_misses"] == int((e > 25.0).sum()) and s2["deadline_ms"] == 25.0
    text = format_summary(s)
    assert "estimation" in text and "p99" in text and "deadline misses" in text and "not representative" in text


def test_frames_skipped_counts_gaps(tmp_path):
    p = tmp_path / "t.jsonl"
    write_log(p, n=50, skip_every=10)
    assert summarize(p)["frames_skipped"] == 4


def test_truncated_last_line_is_tolerated(tmp_path, caplog):
    p = tmp_path / "t.jsonl"
    write_log(p, n=30)
    with open(p, "ab") as f:
        f.write(b'{"type":"frame","frame":30,"seq":30,"t_cap')       # killed mid-write
    s = summarize(p)
    assert s["frames"] == 30 and s["truncated"] is True
    assert any("line 32" in w for w in s["warnings"])
    assert "incomplete" in caplog.text
    # a new run appends after the fragment: the fragment is terminated, both runs are read
    write_log(p, n=10)
    d = read_log(p)
    assert len(d.headers) == 2 and len(d.frames) == 40 and d.truncated


def test_sigkill_leaves_only_complete_lines(tmp_path):
    p = tmp_path / "t.jsonl"
    code = textwrap.dedent(f"""
        import time, sys
        from trackerd.outputs.timing import TimingLog
        tl = TimingLog({str(p)!r}, 16.0)
        i = 0
        while True:
            t = time.monotonic()
            tl.record(frame=i, seq=i, spans={{"estimation": (t, t + 0.001), "publish": (t + 0.001, t + 0.0011)}},
                      end_to_end_ms=5.0, drops={{"publish_queue": 0}}, extra={{"pad": "x" * 300}})
            if i == 200:
                print("go", flush=True)
            i += 1
    """)
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE)
    assert proc.stdout.readline().strip() == b"go"
    time.sleep(0.05)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait(timeout=10)
    s = summarize(p)            # must not raise
    assert s["frames"] > 200
    lines = p.read_bytes().split(b"\n")
    for line in lines[:-1]:
        json.loads(line)


def test_rejects_files_that_are_not_timing_logs(tmp_path):
    p = tmp_path / "poses.jsonl"
    p.write_text('{"frame": 0, "joints": {}}\n')
    with pytest.raises(InputError) as ei:
        summarize(p)
    assert ei.value.field == "line 1" and str(p) in str(ei.value)
    with pytest.raises(InputError):
        TimingLog(p, 16.0)              # refuses to append to a foreign file
    assert p.read_text() == '{"frame": 0, "joints": {}}\n'
    q = tmp_path / "t.jsonl"
    write_log(q, n=5)
    lines = q.read_text().splitlines()
    lines[3] = "{not json"
    q.write_text("\n".join(lines) + "\n")
    with pytest.raises(InputError) as ei:
        summarize(q)
    assert ei.value.field == "line 4"
    lines[3] = json.dumps({"type": "frame", "frame": "x"})
    q.write_text("\n".join(lines) + "\n")
    with pytest.raises(InputError) as ei:
        summarize(q)
    assert ei.value.field == "line 4" and "frame" in str(ei.value)
    e = tmp_path / "empty.jsonl"
    e.write_text("")
    with pytest.raises(InputError):
        summarize(e)
    with pytest.raises(InputError):
        summarize(tmp_path / "missing.jsonl")


def test_a_gzip_compressed_log_reads_the_same(tmp_path):
    import gzip
    path = tmp_path / "t.jsonl"
    write_log(path, n=50)
    gz = tmp_path / "t.jsonl.gz"
    gz.write_bytes(gzip.compress(path.read_bytes()))
    a, b = read_log(path), read_log(gz)
    assert len(b.frames) == 50 and a.frames == b.frames and a.headers == b.headers
    bad = tmp_path / "bad.jsonl.gz"
    bad.write_bytes(path.read_bytes()[:200])           # not gzip at all
    with pytest.raises(InputError, match="gzip"):
        read_log(bad)


def test_bad_period_is_rejected(tmp_path):
    with pytest.raises(InputError):
        TimingLog(tmp_path / "t.jsonl", 0)
    with pytest.raises(InputError):
        TimingLog(tmp_path / "t.jsonl", 16.0, deadline_ms=float("nan"))


def test_diagram_png(tmp_path):
    p = tmp_path / "t.jsonl"
    write_log(p, n=60)
    png = draw_timing_diagram(p, tmp_path / "fig" / "timing.png", start=10, frames=6)
    data = png.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 20_000
    import cv2
    img = cv2.imread(str(png))
    assert img is not None and img.shape[0] > 400 and img.shape[1] > 800
    assert img.std() > 10           # not a blank canvas
    with pytest.raises(InputError):
        draw_timing_diagram(p, tmp_path / "x.png", start=10_000)


def test_cli_timing(tmp_path, capsys):
    p = tmp_path / "t.jsonl"
    write_log(p, n=40)
    png = tmp_path / "d.png"
    assert main(["timing", str(p), "--png", str(png), "--deadline", "20"]) == 0
    out = capsys.readouterr().out
    assert "end_to_end" in out and "deadline 20.000 ms" in out and png.stat().st_size > 10_000
    assert main(["timing", str(p), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["frames"] == 40
    bad = tmp_path / "bad.jsonl"
    bad.write_text("hello\n")
    assert main(["timing", str(bad)]) == 78
    assert "line 1" in capsys.readouterr().err
