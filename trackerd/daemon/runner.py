"""Signal handling and the runner the commands use: start the pipeline, supervise it, stop it."""
from __future__ import annotations


import logging
import os
import signal
import threading
from dataclasses import dataclass
from typing import Callable


from trackerd.config import Config
from trackerd.daemon.pipeline import STOP_BUDGET_S, Pipeline, PipelineStats

log = logging.getLogger(__name__)


# ================================================================================ signals + runner
def install_signal_handlers(stop: threading.Event) -> Callable[[], None]:
    """SIGTERM / SIGINT set ``stop`` (main thread only); a second one exits at once (status 130).
    Returns a function restoring the previous handlers."""
    if threading.current_thread() is not threading.main_thread():
        return lambda: None
    previous = {}
    count = {"n": 0}

    def handler(signum, frame):
        count["n"] += 1
        if count["n"] > 1:
            log.error("second %s: exiting immediately", signal.Signals(signum).name)
            os._exit(130)
        log.info("%s received: stopping", signal.Signals(signum).name)
        stop.set()

    for sig in (signal.SIGTERM, signal.SIGINT):
        previous[sig] = signal.signal(sig, handler)

    def restore():
        for sig, h in previous.items():
            signal.signal(sig, h)

    return restore


@dataclass
class RunResult:
    reason: str                         # "eos" | "stopped" | "failed"
    stats: PipelineStats
    failure: str | None = None
    endpoint: str | None = None
    bad_input: bool = False             # the failure was bad input found at run time (frame size...)

    @property
    def exit_code(self) -> int:
        if self.reason != "failed":
            return 0
        return 78 if self.bad_input else 1


def linger_viewer(viewer, seconds: float, stop: threading.Event) -> None:
    """After the end of the stream, keep a serving viewer (``serve``/``web``) up for ``seconds`` or
    until ``stop`` (SIGTERM/SIGINT), so a browser opened late still gets the whole run."""
    if viewer is None or not seconds or seconds <= 0 or viewer.sink not in ("serve", "web"):
        return
    viewer.flush()
    where = viewer.web_url or viewer.uri
    print(f"stream ended; the viewer stays up for {seconds:g} s at {where} (Ctrl-C to exit)", flush=True)
    stop.wait(seconds)


def run_pipeline(cfg: Config, *, stop: threading.Event | None = None, viewer=None,
                 tracker_overrides: dict | None = None, on_estimate=None, notify: bool = True,
                 stop_timeout: float = STOP_BUDGET_S, on_ready: Callable[[Pipeline], None] | None = None,
                 viewer_options: dict | None = None) -> RunResult:
    """Start a pipeline, supervise it until the end of the stream or a stop request (SIGTERM/SIGINT
    when called from the main thread), and shut it down. Startup errors propagate (the CLI maps them
    to exit status 78 for bad input, 1 otherwise)."""
    from trackerd.daemon.notify import Watchdog

    stop = stop or threading.Event()
    restore = install_signal_handlers(stop)
    wd = Watchdog() if notify else None
    pipe = Pipeline(cfg, watchdog=wd, viewer=viewer, tracker_overrides=tracker_overrides, on_estimate=on_estimate,
                    viewer_options=viewer_options)
    try:
        pipe.start()
        if wd is not None:
            wd.ready(f"ready: {len(pipe.rig.cameras)} cameras, devices {', '.join(pipe.devices)}")
        if on_ready is not None:
            on_ready(pipe)
        reason = pipe.run_until(stop)
        if reason == "eos":
            log.info("end of stream")
            linger_viewer(pipe.viewer, cfg.rerun.linger_s if cfg.rerun.mode in ("serve", "web") else 0.0, stop)
        elif reason == "failed":
            log.error("stopping after a failure: %s", pipe.failure)
        st = pipe.stop(stop_timeout)
        return RunResult(reason, st, pipe.failure, pipe.publisher.endpoint if pipe.publisher else None,
                         bad_input=pipe._failed_input is not None)
    finally:
        if not pipe._stopped:
            pipe.stop(stop_timeout)
        restore()
