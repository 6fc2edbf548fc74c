"""The one rule of every command that writes a poses file (``track --out``, ``replay``/``demo
--poses``, ``listen --jsonl``; docs/outputs.md, "Poses files"):

* An existing file is refused before anything starts, unless the command is given ``--overwrite``
  or ``--append``.
* ``--overwrite``: the new poses go to ``OUT.partial`` beside ``OUT`` and replace it in one rename
  when the run ends, so an earlier ``OUT`` stays as it was until then (and for good if the run
  fails or is killed).
* ``--append``: the new poses go after the existing ones.
* ``track`` is a batch job and always writes through ``OUT.partial``; only a run that tracked every
  frame renames it to ``OUT`` (with ``--append``: the existing lines, then the new ones, renamed
  over ``OUT`` in one step). A ``track`` stopped by Ctrl-C or SIGTERM leaves ``OUT`` untouched and
  its own poses in ``OUT.partial``.
* The streams (``replay``, ``demo``, ``listen``) write a new file, or append, line by line as the
  poses arrive, so it can be followed while they run; for them a Ctrl-C or SIGTERM is the normal end
  of the run. ``replay -c CONFIG`` applies the rule to the configuration's
  ``publisher.poses_jsonl`` as to ``--poses``.
* The daemon (``trackerd run``, a service that systemd restarts) appends to its configured
  ``publisher.poses_jsonl``: a restart goes on in the same file.

Every line is complete: a writer killed mid-line leaves at most one cut last line, which the next
appending writer terminates and the readers skip.
"""
from __future__ import annotations

import argparse
import logging
import os
import shutil
from pathlib import Path

from trackerd.errors import InputError

__all__ = ["MODES", "PoseTarget", "add_mode_arguments", "mode_from_args", "PARTIAL_SUFFIX"]

log = logging.getLogger(__name__)

MODES = ("new", "overwrite", "append")
PARTIAL_SUFFIX = ".partial"

def add_mode_arguments(parser: argparse.ArgumentParser, option: str) -> None:
    """``--overwrite`` / ``--append`` for the poses file that ``option`` names."""
    g = parser.add_mutually_exclusive_group()
    g.add_argument("--overwrite", action="store_true",
                   help=f"replace an existing {option} file (the new one is renamed over it when the run ends)")
    g.add_argument("--append", action="store_true",
                   help=f"add the poses after those of an existing {option} file")


def mode_from_args(args) -> str:
    """"overwrite", "append" or "new" from the parsed ``--overwrite`` / ``--append``."""
    if getattr(args, "overwrite", False):
        return "overwrite"
    if getattr(args, "append", False):
        return "append"
    return "new"


class PoseTarget:
    """Where one run's poses go, by the module's rule.

    Args:
        path: the poses file the user named.
        mode: "new" (refuse an existing file), "overwrite" or "append".
        option: the command-line option that named it (for the messages).
        staged: write through ``path.partial`` even for a new file or ``--append`` (``track``).

    :attr:`write_path` is the file to write to; :meth:`commit` at the normal end of the run puts it
    in place; :meth:`abandon` after a failure or a stop keeps what was written and says where.
    """

    def __init__(self, path, mode: str = "new", option: str = "--out", *, staged: bool = False):
        if mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, not {mode!r}")
        self.path = Path(path).absolute()
        self.mode = mode
        self.option = option
        self.staged = staged or mode == "overwrite"
        self.partial = self.path.with_name(self.path.name + PARTIAL_SUFFIX)
        self._done = False
        if self.path.is_dir():
            raise InputError(self.path, option, "a poses file (JSONL), not a folder", "a folder")
        if mode == "new" and self.path.exists():
            raise InputError(self.path, option, "a new poses file (pass --overwrite to replace it, or --append "
                                                "to add the new poses after it)", "an existing file")
        self.path.parent.mkdir(parents=True, exist_ok=True)
        if self.staged and self.partial.exists():
            log.warning("%s: removing the poses of an earlier run that did not finish there", self.partial)
            self.partial.unlink()

    @property
    def write_path(self) -> Path:
        """The file the run writes its poses to (``OUT.partial`` when staged, else ``OUT``)."""
        return self.partial if self.staged else self.path

    def commit(self) -> Path:
        """The run ended normally: put its poses in place (rename, or append in one step)."""
        if self._done or not self.staged:
            self._done = True
            return self.path
        self._done = True
        if not self.partial.exists():          # a run without a single pose still ends with a file
            open(self.partial, "wb").close()
        if self.mode == "append" and self.path.exists():
            tmp = self.path.with_name(f".{self.path.name}.{os.getpid()}.tmp")
            try:
                with open(tmp, "wb") as out, open(self.path, "rb") as old, open(self.partial, "rb") as new:
                    shutil.copyfileobj(old, out)
                    if out.tell() > 0:
                        old.seek(-1, os.SEEK_END)
                        if old.read(1) != b"\n":       # a cut last line of a killed writer
                            out.write(b"\n")
                    shutil.copyfileobj(new, out)
                os.replace(tmp, self.path)
            except BaseException:
                tmp.unlink(missing_ok=True)
                raise
            self.partial.unlink()
        else:
            os.replace(self.partial, self.path)
        return self.path

    def abandon(self) -> Path | None:
        """The run did not end normally: ``OUT`` is left as it was; returns the file holding this
        run's poses (``OUT.partial``; None when nothing was staged)."""
        self._done = True
        if not self.staged or not self.partial.exists():
            return None
        if self.partial.stat().st_size == 0:      # stopped before the first pose: nothing to keep
            self.partial.unlink()
            return None
        return self.partial

    def lines_written(self) -> int:
        """Complete lines in :attr:`write_path` so far (for the messages)."""
        try:
            with open(self.write_path, "rb") as f:
                return f.read().count(b"\n")
        except OSError:
            return 0
