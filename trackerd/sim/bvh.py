"""A small, strict BVH reader and the forward kinematics of the BVH skeleton (numpy).

BVH is a text format: a ``HIERARCHY`` of ``ROOT``/``JOINT`` blocks, each with an ``OFFSET`` (the
joint's position in its parent's frame, in the file's length unit) and ``CHANNELS`` (how many values
of each motion line belong to the joint, and what they mean), ``End Site`` leaves, then ``MOTION``,
``Frames: N``, ``Frame Time: T`` and N lines of channel values.

Strictness: anything this reader does not understand is a :class:`~trackerd.errors.BVHError` naming
the file, the line and what was expected -- a wrong keyword, a number that is not a plain decimal
number (no ``nan``/``inf``), a repeated or unknown channel, a joint name used twice, a frame line with
the wrong number of values, fewer or more frame lines than ``Frames:`` says. The parser never raises
anything else for any text input (tests fuzz it).

Kinematics (the usual BVH convention, used by CMU, Blender, MotionBuilder):
  * a joint's local transform is a translation by ``OFFSET`` plus its position channels (if any),
    then the rotation channels applied in the order they are listed: for
    ``Zrotation Yrotation Xrotation`` the local rotation is ``Rz @ Ry @ Rx`` (angles in degrees);
  * ``world(child) = world(parent) @ local(child)``; a joint's position is the origin of its frame.
End Sites are kept as joints named ``<parent>_End`` without channels (e.g. ``Head_End``, the top of
the head in CMU files).
"""
from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from trackerd.errors import BVHError

__all__ = ["BVHJoint", "BVH", "parse_bvh", "load_bvh", "CHANNEL_NAMES", "rotation_matrix"]

CHANNEL_NAMES = ("Xposition", "Yposition", "Zposition", "Xrotation", "Yrotation", "Zrotation")
_CHANNEL_CANON = {c.lower(): c for c in CHANNEL_NAMES}
_NUM_RE = re.compile(r"[+-]?(?:\d+\.?\d*|\.\d+)(?:[eE][+-]?\d+)?\Z")
_INT_RE = re.compile(r"\d+\Z")
_MOTION_CHARS = re.compile(r"[^0-9eE+\-.\s]")
_NAME_RE = re.compile(r"[^\s{}]+\Z")
_MAX_DEPTH = 256


@dataclass
class BVHJoint:
    """One joint (or End Site) of the hierarchy."""

    name: str
    parent: int                      # index into BVH.joints, -1 for the root
    offset: np.ndarray               # (3,) in the file's unit, parent frame
    channels: list[str]              # canonical names from CHANNEL_NAMES, in file order
    channel_start: int               # column of the first channel in BVH.motion
    is_end: bool = False             # an End Site (no channels)
    line: int = 0                    # line of the ROOT/JOINT/End Site keyword


@dataclass
class BVH:
    """A parsed BVH file: the joints in file order (parents before children) and the motion table."""

    source: str
    joints: list[BVHJoint]
    frame_time: float                # seconds per frame
    motion: np.ndarray               # (frames, channels) float64, as in the file (degrees, file units)
    _index: dict[str, int] = field(default_factory=dict, repr=False)

    def __post_init__(self) -> None:
        self._index = {j.name: i for i, j in enumerate(self.joints)}

    @property
    def n_frames(self) -> int:
        return int(self.motion.shape[0])

    @property
    def n_channels(self) -> int:
        return int(self.motion.shape[1])

    @property
    def fps(self) -> float:
        return 1.0 / self.frame_time

    @property
    def duration(self) -> float:
        """Seconds from the first to the last frame."""
        return max(self.n_frames - 1, 0) * self.frame_time

    @property
    def names(self) -> list[str]:
        return [j.name for j in self.joints]

    def index(self, name: str) -> int:
        """Index of the joint called ``name`` (exact), KeyError if absent."""
        return self._index[name]

    def find(self, name: str) -> int | None:
        """Index of a joint by case-insensitive name, or None."""
        if name in self._index:
            return self._index[name]
        low = name.lower()
        for n, i in self._index.items():
            if n.lower() == low:
                return i
        return None

    def children(self, index: int) -> list[int]:
        return [i for i, j in enumerate(self.joints) if j.parent == index]

    def rest_positions(self) -> np.ndarray:
        """(J, 3) joint positions with every channel zero (the skeleton's rest pose), file units."""
        return self.forward_kinematics(np.zeros((1, self.n_channels)))[0]

    def forward_kinematics(self, motion: np.ndarray | None = None, scale: float = 1.0,
                           return_rotations: bool = False):
        """World positions (F, J, 3) of every joint for each motion row (default: all frames).

        Positions are in the file's axes, multiplied by ``scale`` (e.g. 0.056444 for CMU units -> m).
        With ``return_rotations`` also the joints' world rotations (F, J, 3, 3) (columns: the joint
        frame's axes in world axes).
        """
        m = self.motion if motion is None else np.atleast_2d(np.asarray(motion, dtype=np.float64))
        if m.shape[1] != self.n_channels:
            raise ValueError(f"motion has {m.shape[1]} columns, the skeleton {self.n_channels} channels")
        f = m.shape[0]
        nj = len(self.joints)
        pos = np.zeros((f, nj, 3))
        rot = np.zeros((f, nj, 3, 3))
        eye = np.broadcast_to(np.eye(3), (f, 3, 3))
        for i, j in enumerate(self.joints):
            trans = np.broadcast_to(j.offset, (f, 3)).copy()
            R = eye
            for k, ch in enumerate(j.channels):
                v = m[:, j.channel_start + k]
                axis = "XYZ".index(ch[0])
                if ch.endswith("position"):
                    trans[:, axis] += v
                else:
                    R = R @ rotation_matrix(axis, np.radians(v))
            if j.parent < 0:
                pos[:, i] = trans
                rot[:, i] = R
            else:
                Rp = rot[:, j.parent]
                pos[:, i] = pos[:, j.parent] + np.einsum("fij,fj->fi", Rp, trans)
                rot[:, i] = Rp @ R
        return (pos * scale, rot) if return_rotations else pos * scale


def rotation_matrix(axis: int, angle: np.ndarray) -> np.ndarray:
    """(N, 3, 3) right-handed rotations by ``angle`` (radians, (N,)) about axis 0=x, 1=y, 2=z."""
    a = np.asarray(angle, dtype=np.float64)
    c, s = np.cos(a), np.sin(a)
    R = np.zeros(a.shape + (3, 3))
    i, j = [(1, 2), (2, 0), (0, 1)][axis]
    R[..., axis, axis] = 1.0
    R[..., i, i] = c
    R[..., j, j] = c
    R[..., i, j] = -s
    R[..., j, i] = s
    return R


# ----------------------------------------------------------------------------- parsing
class _Tokens:
    """Whitespace tokens of the HIERARCHY part with their line numbers."""

    def __init__(self, lines: list[str], source: str, first_line: int, last_line: int):
        self.source = source
        self.toks: list[tuple[str, int]] = []
        for n in range(first_line, last_line):
            for t in lines[n].split():
                self.toks.append((t, n + 1))
        self.pos = 0
        self.eof_line = last_line  # 1-based line where the next section (MOTION) starts, or EOF

    def error(self, expected: str, got=None, line: int | None = None) -> BVHError:
        if line is None:
            line = self.toks[self.pos][1] if self.pos < len(self.toks) else self.eof_line
        return BVHError(self.source, f"line {line}", expected, got)

    def peek(self) -> str | None:
        return self.toks[self.pos][0] if self.pos < len(self.toks) else None

    def line(self) -> int:
        return self.toks[self.pos][1] if self.pos < len(self.toks) else self.eof_line

    def next(self, expected: str) -> tuple[str, int]:
        if self.pos >= len(self.toks):
            raise self.error(expected, "end of the HIERARCHY section")
        t = self.toks[self.pos]
        self.pos += 1
        return t

    def keyword(self, word: str) -> int:
        t, n = self.next(repr(word))
        if t != word:
            raise BVHError(self.source, f"line {n}", repr(word), t)
        return n

    def number(self, what: str) -> float:
        t, n = self.next(what)
        if not _NUM_RE.match(t):
            raise BVHError(self.source, f"line {n}", f"{what} (a decimal number)", t)
        v = float(t)
        if not np.isfinite(v):
            raise BVHError(self.source, f"line {n}", f"{what} (a finite number)", t)
        return v


def _parse_hierarchy(tk: _Tokens) -> list[BVHJoint]:
    joints: list[BVHJoint] = []
    names: dict[str, int] = {}
    ncol = 0
    # Explicit stack instead of recursion: each entry is the index of an open ROOT/JOINT block.
    stack: list[int] = []

    def open_joint(kind: str, parent: int) -> None:
        nonlocal ncol
        kw_line = tk.line()
        if kind == "End":
            tk.next("'End'")
            t, n = tk.next("'Site'")
            if t != "Site":
                raise BVHError(tk.source, f"line {n}", "'Site' after 'End'", t)
            tk.keyword("{")
            tk.keyword("OFFSET")
            off = np.array([tk.number(f"End Site OFFSET {a}") for a in "xyz"])
            tk.keyword("}")
            base = joints[parent].name + "_End"
            name, k = base, 1
            while name in names:
                k += 1
                name = f"{base}{k}"
            names[name] = len(joints)
            joints.append(BVHJoint(name, parent, off, [], ncol, True, kw_line))
            return
        tk.next(repr(kind))
        name, n = tk.next("a joint name")
        if not _NAME_RE.match(name) or name in ("{", "}"):
            raise BVHError(tk.source, f"line {n}", "a joint name", name)
        if name in names:
            raise BVHError(tk.source, f"line {n}", f"a joint name not used before (line {joints[names[name]].line})",
                           name)
        tk.keyword("{")
        tk.keyword("OFFSET")
        off = np.array([tk.number(f"OFFSET {a} of {name}") for a in "xyz"])
        tk.keyword("CHANNELS")
        t, n = tk.next("the channel count")
        if not _INT_RE.match(t) or int(t) > 6:
            raise BVHError(tk.source, f"line {n}", f"a channel count 0..6 for {name}", t)
        chans: list[str] = []
        for _ in range(int(t)):
            c, n = tk.next(f"a channel name of {name}")
            canon = _CHANNEL_CANON.get(c.lower())
            if canon is None:
                raise BVHError(tk.source, f"line {n}", f"a channel name ({', '.join(CHANNEL_NAMES)})", c)
            if canon in chans:
                raise BVHError(tk.source, f"line {n}", f"each channel at most once per joint ({name})", c)
            chans.append(canon)
        names[name] = len(joints)
        joints.append(BVHJoint(name, parent, off, chans, ncol, False, kw_line))
        ncol += len(chans)
        stack.append(len(joints) - 1)
        if len(stack) > _MAX_DEPTH:
            raise BVHError(tk.source, f"line {kw_line}", f"at most {_MAX_DEPTH} nested joints", len(stack))

    tk.keyword("HIERARCHY")
    if tk.peek() != "ROOT":
        raise tk.error("'ROOT'", tk.peek() or "end of the HIERARCHY section")
    open_joint("ROOT", -1)
    while stack:
        t = tk.peek()
        if t == "JOINT":
            open_joint("JOINT", stack[-1])
        elif t == "End":
            open_joint("End", stack[-1])
        elif t == "}":
            tk.next("'}'")
            stack.pop()
        else:
            raise tk.error(f"'JOINT', 'End Site' or '}}' inside {joints[stack[-1]].name}",
                           t if t is not None else "end of the HIERARCHY section")
    if tk.peek() is not None:
        t, n = tk.next("'MOTION'")
        if t == "ROOT":
            raise BVHError(tk.source, f"line {n}", "a single ROOT skeleton followed by 'MOTION'", t)
        raise BVHError(tk.source, f"line {n}", "'MOTION' after the ROOT block", t)
    return joints


def parse_bvh(text: str, source: str | Path | None = None) -> BVH:
    """Parse BVH ``text``; ``source`` names the file in errors."""
    src = str(source) if source is not None else "<bvh>"
    if text.startswith("\ufeff"):
        text = text[1:]
    lines = text.splitlines()
    # Find the MOTION keyword (alone on its line, possibly with whitespace).
    motion_line = next((i for i, ln in enumerate(lines) if ln.strip() == "MOTION"), None)
    hier_end = len(lines) if motion_line is None else motion_line
    tk = _Tokens(lines, src, 0, hier_end)
    tk.eof_line = hier_end + 1
    if tk.peek() is None:
        raise BVHError(src, f"line {hier_end + 1 if motion_line is not None else 1}", "'HIERARCHY'",
                       "MOTION" if motion_line is not None else "an empty file")
    joints = _parse_hierarchy(tk)
    if motion_line is None:
        raise BVHError(src, f"line {len(lines) + 1}", "'MOTION' after the HIERARCHY section", "end of file")
    nchan = sum(len(j.channels) for j in joints)

    # Header lines after MOTION (blank lines are skipped).
    i = motion_line + 1

    def header(prefix: str, what: str) -> tuple[str, int]:
        nonlocal i
        while i < len(lines) and not lines[i].strip():
            i += 1
        if i >= len(lines):
            raise BVHError(src, f"line {i + 1}", f"'{prefix} {what}'", "end of file")
        ln = lines[i].strip()
        i += 1
        if not ln.startswith(prefix):
            raise BVHError(src, f"line {i}", f"'{prefix} {what}'", ln[:60])
        return ln[len(prefix):].strip(), i

    val, n = header("Frames:", "<count>")
    if not _INT_RE.match(val):
        raise BVHError(src, f"line {n}", "a frame count (a non-negative integer) after 'Frames:'", val)
    nframes = int(val)
    val, n = header("Frame Time:", "<seconds>")
    if not _NUM_RE.match(val) or not (0.0 < float(val) < 3600.0):
        raise BVHError(src, f"line {n}", "a positive frame time in seconds after 'Frame Time:'", val)
    frame_time = float(val)

    body = lines[i:]
    # Trailing blank lines are fine; blank lines between frames are not (a frame would be missing).
    end = len(body)
    while end > 0 and not body[end - 1].strip():
        end -= 1
    if end > nframes:
        raise BVHError(src, f"line {i + nframes + 1}", f"{nframes} frame lines as 'Frames:' says",
                       f"{end} lines")
    # Never allocate from the header's count alone: a corrupt 'Frames:' must not exhaust memory.
    motion = np.empty((min(nframes, end), nchan))
    for k in range(nframes):
        lineno = i + k + 1
        if k >= end:
            raise BVHError(src, f"line {lineno}", f"frame {k} of {nframes} ({nchan} channel values)",
                           "end of file (truncated)")
        ln = body[k]
        bad = _MOTION_CHARS.search(ln)
        if bad:
            raise BVHError(src, f"line {lineno}", f"frame {k}: {nchan} decimal numbers", ln.strip()[:60])
        toks = ln.split()
        if len(toks) != nchan:
            raise BVHError(src, f"line {lineno}", f"frame {k}: {nchan} channel values", f"{len(toks)} values")
        try:
            row = [float(t) for t in toks]
        except ValueError:
            tok = next(t for t in toks if not _NUM_RE.match(t))
            raise BVHError(src, f"line {lineno}", f"frame {k}: decimal numbers", tok) from None
        motion[k] = row
    if not np.all(np.isfinite(motion)):
        k = int(np.nonzero(~np.all(np.isfinite(motion), axis=1))[0][0])
        raise BVHError(src, f"line {i + k + 1}", f"frame {k}: finite channel values", "a value out of range")
    return BVH(src, joints, frame_time, motion)


def load_bvh(path: str | Path) -> BVH:
    """Read and parse a BVH file (UTF-8 or Latin-1 text)."""
    p = Path(path)
    try:
        raw = p.read_bytes()
    except FileNotFoundError:
        raise BVHError(p, "(file)", "an existing BVH file") from None
    except IsADirectoryError:
        raise BVHError(p, "(file)", "a BVH file, not a directory") from None
    except OSError as e:
        raise BVHError(p, "(file)", "a readable BVH file", str(e)) from None
    if b"\0" in raw:
        raise BVHError(p, "(file)", "a BVH text file", "binary data (NUL bytes)")
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError:
        text = raw.decode("latin-1")
    return parse_bvh(text, p)
