"""``trackerd`` command line. Each sub-command lives in ``trackerd/commands/<name>.py`` and defines
``add_arguments(parser)`` and ``run(args) -> int``; modules are imported only when their command runs."""
from __future__ import annotations

import argparse
import importlib
import logging
import os
import sys

from trackerd.errors import InputError, TrackerdError

COMMANDS: dict[str, tuple[str, str]] = {
    "demo": ("demo", "synthesize a 4-camera recording from the bundled CMU clip and track it live"),
    "synth": ("synth", "render a synthetic multi-camera recording with ground truth from a BVH clip"),
    "track": ("track", "track a recording offline, frame by frame, into poses.jsonl"),
    "batch": ("batch", "track many recordings x configurations x seeds (local processes or Ray), resumable"),
    "eval": ("evaluate", "joint error of poses.jsonl against ground truth; --views: quality without it"),
    "calib": ("calib", "calibrate the rig from board images, check, convert or show calibration files"),
    "run": ("run", "run the daemon (the systemd service) from a configuration file"),
    "replay": ("replay", "replay a recording as a live stream through the daemon"),
    "record": ("record", "record what the configured sources deliver as a recording folder"),
    "plate": ("plate", "capture clean background plates from the live cameras"),
    "listen": ("listen", "print poses published by a running daemon"),
    "timing": ("timing", "summarize a WCET timing log (and draw the timing diagram)"),
    "bench": ("bench", "benchmark the PSO (the paper's Table I grid, CPU and GPU)"),
    "view": ("view", "show a running daemon's pose stream live in rerun"),
    "export": ("export", "convert poses.jsonl to TRC, C3D, BVH or CSV"),
    "keygen": ("keygen", "generate ZeroMQ CURVE key pairs for remote subscribers"),
}

EXIT_INPUT = 78  # EX_CONFIG: bad configuration or input (systemd: RestartPreventExitStatus=78)


def _top_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="trackerd", description="trackerd: real-time multi-camera markerless human motion capture",
                                formatter_class=argparse.RawDescriptionHelpFormatter,
                                epilog="commands:\n" + "\n".join(f"  {k:8s} {v[1]}" for k, v in COMMANDS.items()))
    p.add_argument("--version", action="store_true", help="print the version and exit")
    p.add_argument("-v", "--verbose", action="count", default=0,
                   help="more output: -v adds Warp's start-up banner, module loads and driver warnings, -vv debug logging")
    p.add_argument("command", nargs="?", choices=list(COMMANDS), metavar="COMMAND")
    return p


EXIT_PIPE = 141   # 128 + SIGPIPE: what a shell reports for a writer whose reader went away


def _stdout_to_devnull() -> None:
    """The reader of stdout is gone (``trackerd ... | head -1``): point descriptor 1 at /dev/null so
    the output still buffered, and the interpreter's flush at exit, go nowhere instead of raising
    again (the recipe of the Python docs, "Note on SIGPIPE")."""
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        os.close(devnull)
    except (OSError, ValueError):
        pass


class _LogHandler(logging.StreamHandler):
    """The console log handler: a closed pipe silences the console instead of printing a
    "Logging error" traceback for every later record (logging runs in every pipeline thread)."""

    def handleError(self, record: logging.LogRecord) -> None:
        if isinstance(sys.exc_info()[1], BrokenPipeError):
            _stdout_to_devnull()
            return
        super().handleError(record)


def main(argv: list[str] | None = None) -> int:
    """Run one ``trackerd`` command; returns its exit status. A closed stdout (``| head``) ends any
    command quietly with status 141."""
    try:
        try:
            return _main(argv)
        finally:
            sys.stdout.flush()   # surface a closed pipe here (also after --help), not at interpreter exit
    except BrokenPipeError:
        _stdout_to_devnull()
        return EXIT_PIPE


def _main(argv: list[str] | None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    top = _top_parser()
    # split: global options, command, command's options
    idx = next((i for i, a in enumerate(argv) if a in COMMANDS), None)
    head = argv if idx is None else argv[: idx + 1]
    rest = [] if idx is None else argv[idx + 1:]
    ns = top.parse_args(head)
    if ns.version:
        from trackerd import __version__
        print(f"trackerd {__version__}")
        return 0
    if ns.command is None:
        top.print_help()
        return 2
    from trackerd.warp_setup import set_verbose
    set_verbose(ns.verbose > 0)
    handler = _LogHandler(sys.stdout)
    handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
    logging.basicConfig(level=logging.DEBUG if ns.verbose > 1 else logging.INFO, handlers=[handler])
    mod = importlib.import_module(f"trackerd.commands.{COMMANDS[ns.command][0]}")
    sub = argparse.ArgumentParser(prog=f"trackerd {ns.command}", description=COMMANDS[ns.command][1])
    mod.add_arguments(sub)
    args = sub.parse_args(rest)
    try:
        return int(mod.run(args) or 0)
    except InputError as e:
        print(f"trackerd {ns.command}: error: {e}", file=sys.stderr)
        return EXIT_INPUT
    except TrackerdError as e:
        print(f"trackerd {ns.command}: error: {e}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
