"""Warp's start-up output: quiet unless asked for.

``wp.init()`` prints a banner (version, devices, kernel cache) and every module load on stdout
through Warp's logger, and its C library writes ``Warp CUDA warning: Could not find or load the
NVIDIA CUDA driver ...`` straight to file descriptor 2 on every machine without an NVIDIA driver;
no Warp setting turns that line off (``wp.config.quiet`` does not exist in Warp 1.20, the logger's
threshold is ``wp.config.log_level``). trackerd reports the devices it uses itself (and a missing
GPU as a :class:`~trackerd.errors.DeviceError` naming the device), so by default :func:`init_warp`
sets Warp's threshold to warnings and runs ``wp.init()`` with descriptor 2 pointed at a temporary
file, dropping only the driver line and passing everything else on. ``trackerd -v`` (or
:func:`set_verbose`) shows all of it.
"""
from __future__ import annotations

import contextlib
import os
import sys
import tempfile
import threading

__all__ = ["set_verbose", "init_warp", "DRIVER_WARNING"]

DRIVER_WARNING = b"Could not find or load the NVIDIA CUDA driver"

_lock = threading.Lock()
_verbose = False
_initialised = False


def set_verbose(verbose: bool) -> None:
    """Show Warp's banner, module loads and driver warning (the CLI's ``-v``); call before :func:`init_warp`."""
    global _verbose
    _verbose = bool(verbose)


@contextlib.contextmanager
def _stderr_without(marker: bytes):
    """Run the body with descriptor 2 redirected to a temporary file, then write back every line
    that does not contain ``marker`` (native code writes to the descriptor, not to ``sys.stderr``)."""
    try:
        sys.stderr.flush()
        saved = os.dup(2)
    except (OSError, ValueError, AttributeError):     # no usable descriptor 2: nothing to filter
        yield
        return
    with tempfile.TemporaryFile() as tmp:
        os.dup2(tmp.fileno(), 2)
        try:
            yield
        finally:
            try:
                sys.stderr.flush()
            except (OSError, ValueError):
                pass
            os.dup2(saved, 2)
            os.close(saved)
            tmp.seek(0)
            kept = [line for line in tmp.read().splitlines(keepends=True) if marker not in line]
            if kept:
                os.write(2, b"".join(kept))


def init_warp() -> None:
    """``wp.init()``, quietly unless :func:`set_verbose` asked for Warp's output (idempotent)."""
    global _initialised
    import warp as wp

    with _lock:
        if _initialised:
            return
        if _verbose:
            wp.config.log_level = min(wp.config.log_level, wp.LOG_INFO)
            wp.init()
        else:
            wp.config.log_level = max(wp.config.log_level, wp.LOG_WARNING)
            with _stderr_without(DRIVER_WARNING):
                wp.init()
        _initialised = True
