"""What the web viewer costs the tracker: a 1x replay on the CPU with ``--rerun web`` and a headless
Chromium connected to it, against the same replay without a viewer, alternated ``--runs`` times.

The replay is pinned to one core (``taskset``) and the browser to the other, so the numbers hold the
viewer's cost inside the tracker's process (logging thread, relay server), not the browser's own
rendering, which runs on the operator's laptop in practice. The replay is live (latest frame set
wins) and the swarm is big enough that the tracker cannot keep up with 25 fps: its tracked rate is
the throughput.

    python scripts/web_viewer_overhead.py RECORDING [--runs 3] [--frames 500] [--particles 100]

Prints one line per run and the medians. Needs playwright and Debian's chromium (as the browser test).
"""
from __future__ import annotations

import argparse
import json
import os
import re
import statistics
import subprocess
import sys
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
# the threads that exist only for the viewer: ours (the logging thread) and rerun's (batcher, relay
# server, web server); their CPU share of the replay's process is what the viewer takes from the tracker
VIEWER_THREADS = ("rerun-viewer", "ChunkBatcher", "RecordingStream", "re_web_viewer", "relay_server", "tokio-rt-worker")
CHROME_ARGS = ["--no-sandbox", "--disable-gpu", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
               "--no-first-run", "--disable-background-networking", "--disable-component-update", "--disable-sync"]


def replay(rec: str, a, web: bool):
    """One replay; (tracked per second, tracked, produced, elapsed s, CPU s of the replay's process,
    {thread name: CPU s})."""
    tracker = {"advanced": {"init_particles": 100, "init_iterations": 4, "init_rounds": 1, "init_headings": 1}}
    cmd = ["taskset", "-c", a.tracker_cpu, sys.executable, "-m", "trackerd", "replay", rec, "--speed", "1",
           "--loop", "--frames", str(a.frames), "--particles", str(a.particles), "--iterations", str(a.iterations),
           "--device", "cpu", "--tracker", json.dumps(tracker), "--endpoint", "tcp://127.0.0.1:*"]
    if web:
        cmd += ["--rerun", "web", "127.0.0.1:0", "--rerun-relay-port", "0"]
    env = dict(os.environ, PYTHONPATH=str(ROOT), PYTHONUNBUFFERED="1")
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)
    lines: list[str] = []
    browser_done = threading.Event()

    def browse(url: str) -> None:
        from playwright.sync_api import sync_playwright
        try:
            with sync_playwright() as pw:
                b = pw.chromium.launch(executable_path="/usr/bin/chromium", headless=True,
                                       args=CHROME_ARGS)
                page = b.new_page(viewport={"width": 1280, "height": 800})
                page.goto(url, timeout=300_000)
                while p.poll() is None:
                    time.sleep(0.5)
                b.close()
        finally:
            browser_done.set()

    threads: dict[int, tuple[str, float]] = {}      # tid -> (name, CPU s so far)
    tick = os.sysconf("SC_CLK_TCK")

    def sample() -> None:
        while p.poll() is None:
            for task in Path(f"/proc/{p.pid}/task").glob("*"):
                try:
                    stat = (task / "stat").read_text()
                except OSError:
                    continue
                name = stat[stat.index("(") + 1:stat.rindex(")")]
                f = stat[stat.rindex(")") + 2:].split()
                threads[int(task.name)] = (name, (int(f[11]) + int(f[12])) / tick)
            time.sleep(0.25)

    threading.Thread(target=sample, daemon=True).start()
    t = None
    for line in p.stdout:
        lines.append(line)
        m = re.search(r"rerun web viewer: open (http://\S+)", line)
        if m and web:
            # the browser on the other core: taskset applies to this process's children (Chromium)
            os.sched_setaffinity(0, {int(c) for c in a.browser_cpu.split(",")})
            t = threading.Thread(target=browse, args=(m.group(1),), daemon=True)
            t.start()
    _, status, usage = os.wait4(p.pid, 0)       # this child's own CPU time (taskset execs the replay)
    p.returncode = os.waitstatus_to_exitcode(status)
    cpu = usage.ru_utime + usage.ru_stime
    if t is not None:
        browser_done.wait(60)
    out = "".join(lines)
    m = re.search(r"replay finished \(\w+\): (\d+) frame sets produced, (\d+) tracked, \d+ poses published in "
                  r"([\d.]+) s", out)
    if not m:
        raise SystemExit("no summary from the replay:\n" + out[-2000:])
    produced, tracked, secs = int(m.group(1)), int(m.group(2)), float(m.group(3))
    by_name: dict[str, float] = {}
    for name, c in threads.values():
        by_name[name] = by_name.get(name, 0.0) + c
    return tracked / secs, tracked, produced, secs, cpu, by_name


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("recording")
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--frames", type=int, default=500, help="frame sets per replay (at 25 fps: 20 s)")
    ap.add_argument("--particles", type=int, default=100)
    ap.add_argument("--iterations", type=int, default=5)
    ap.add_argument("--tracker-cpu", default="0")
    ap.add_argument("--browser-cpu", default="1")
    a = ap.parse_args()
    os.sched_setaffinity(0, set(range(os.cpu_count() or 1)))
    rates = {False: [], True: []}
    cpu_per = {False: [], True: []}
    viewer_share = {False: [], True: []}
    for i in range(a.runs):
        for web in (False, True):
            os.sched_setaffinity(0, set(range(os.cpu_count() or 1)))
            r, tracked, produced, secs, cpu, by_name = replay(a.recording, a, web)
            rates[web].append(r)
            cpu_per[web].append(1000.0 * cpu / max(tracked, 1))
            print(f"run {i + 1} {'web viewer' if web else 'no viewer '}: {tracked}/{produced} frame sets tracked "
                  f"in {secs:.1f} s = {r:.2f} /s; replay process {cpu:.1f} CPU s = "
                  f"{cpu_per[web][-1]:.0f} CPU ms per tracked frame set", flush=True)
            top = sorted(by_name.items(), key=lambda kv: -kv[1])
            viewer = sum(c for n, c in top if n.startswith(VIEWER_THREADS))
            viewer_share[web].append(viewer / max(sum(by_name.values()), 1e-9))
            print("    CPU s by thread: " + ", ".join(f"{n} {c:.1f}" for n, c in top[:8])
                  + f"; viewer threads {viewer:.2f} s = {100 * viewer_share[web][-1]:.1f} % of the process", flush=True)
    base, web = statistics.median(rates[False]), statistics.median(rates[True])
    cb, cw = statistics.median(cpu_per[False]), statistics.median(cpu_per[True])
    print(f"median tracked rate: no viewer {base:.2f} /s, web viewer connected {web:.2f} /s "
          f"({100.0 * (web - base) / base:+.1f} %)")
    print(f"median CPU per tracked frame set: no viewer {cb:.0f} ms, web viewer connected {cw:.0f} ms "
          f"({100.0 * (cw - cb) / cb:+.1f} %)")
    print(f"median share of the replay's CPU in the viewer's threads (web viewer connected): "
          f"{100 * statistics.median(viewer_share[True]):.1f} %")
    return 0


if __name__ == "__main__":
    sys.exit(main())
