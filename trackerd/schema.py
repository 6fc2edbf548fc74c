"""The schema layer: plain data (parsed YAML, JSON, msgpack) into typed records, with errors that name
the file, the key path, what was expected and what was found.

Records are :class:`msgspec.Struct` types with their constraints in the annotations
(``Annotated[int, Meta(ge=1)]``); :func:`convert` turns a mapping into one, and every rejection into
the caller's :class:`~trackerd.errors.InputError` subclass (:class:`~trackerd.errors.ConfigError` by
default): ``tracker.particles: expected an integer >= 1, got 0``. An unknown key names the closest
known one (``did you mean 'particles'?``). Floats must be finite unless a field says otherwise.
"""
from __future__ import annotations

import difflib
import math
import re
import textwrap
from typing import Any, TypeVar

import msgspec

from trackerd.errors import ConfigError, InputError

__all__ = ["convert", "known_keys", "merge", "to_builtins"]

T = TypeVar("T")

_AT = re.compile(r"^(?P<msg>.*?)(?: - at (?P<iskey>`key` in )?`\$(?P<path>[^`]*)`)?$", re.S)
_TYPE_WORDS = {"int": "an integer", "float": "a number", "str": "a string", "bool": "true or false",
               "array": "a list", "object": "a mapping", "null": "null"}


def convert(doc: Any, typ: type[T], *, source=None, prefix: str = "", error: type[InputError] = ConfigError) -> T:
    """``doc`` as an instance of the Struct type ``typ``; ``error(source, key, expected, got)`` on any
    mismatch, ``key`` the dotted path below ``prefix``."""
    try:
        out = msgspec.convert(doc if doc is not None else {}, typ, str_keys=True)
    except msgspec.ValidationError as e:
        raise _translate(str(e), doc, typ, source, prefix, error) from None
    _check_finite(out, prefix, source, error)
    return out


def merge(base: dict | None, over: dict | None) -> dict:
    """``base`` with ``over``'s keys put in, mappings merged key by key (``{"advanced": {"w": 1}}``
    changes one advanced key and keeps the others)."""
    out = dict(base or {})
    for k, v in (over or {}).items():
        out[k] = merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def unknown_key_text(name: str, names: list[str], section: str) -> str:
    """What an unknown key ``name`` of ``section`` should have been: the closest known key, or the
    known keys, wrapped."""
    section = section or "the top level"
    close = difflib.get_close_matches(name, names, n=1, cutoff=0.6)
    if close:
        return f"a key of {section} (did you mean {close[0]!r}?)"
    if not names:
        return f"a key of {section}"
    if len(names) <= 6:
        return f"a key of {section} ({', '.join(names)})"
    listing = textwrap.fill(", ".join(names), width=96, initial_indent="  ", subsequent_indent="  ")
    return f"a key of {section}, one of:\n{listing}\n"


def to_builtins(obj: Any) -> Any:
    """A record as plain dicts, lists and scalars (for JSON and YAML)."""
    return msgspec.to_builtins(obj)


def known_keys(typ: type) -> list[str]:
    """The field names of a Struct type, in declaration order."""
    return list(typ.__struct_fields__)


def _join(prefix: str, path: str) -> str:
    return (prefix + path if path.startswith("[") else f"{prefix}.{path}") if prefix and path else (prefix or path)


def _split(path: str) -> list[str | int]:
    """``.a.b[2].c`` -> ["a", "b", 2, "c"]; ``[...]`` (a mapping's value) -> "..."."""
    out: list[str | int] = []
    for name, index in re.findall(r"\.([^.\[]+)|\[([^\]]*)\]", path):
        out.append(name if name else (int(index) if index.isdigit() else "..."))
    return out


def _value_at(doc: Any, parts: list) -> Any:
    cur = doc
    for p in parts:
        if isinstance(p, int) and isinstance(cur, (list, tuple)) and 0 <= p < len(cur):
            cur = cur[p]
        elif isinstance(p, str) and isinstance(cur, dict) and p in cur:
            cur = cur[p]
        else:
            return None
    return cur


def _struct_at(typ: Any, parts: list) -> Any:
    """The Struct type found by following ``parts`` from ``typ`` (None where it ends elsewhere)."""
    cur = typ
    for p in parts:
        cur = _unwrap(cur)
        if isinstance(p, str) and _is_struct(cur):
            hints = msgspec.structs.fields(cur)
            cur = next((f.type for f in hints if f.encode_name == p), None)
        elif isinstance(p, int):
            args = getattr(cur, "__args__", ())
            cur = args[0] if args else None
        else:
            return None
    cur = _unwrap(cur)
    return cur if _is_struct(cur) else None


def _unwrap(t: Any) -> Any:
    """Annotated[X, ...] -> X; X | None -> X."""
    while True:
        if getattr(t, "__metadata__", None) is not None:
            t = t.__origin__
            continue
        args = getattr(t, "__args__", None)
        if args and type(None) in args and len(args) == 2:
            t = next(a for a in args if a is not type(None))
            continue
        return t


def _is_struct(t: Any) -> bool:
    return isinstance(t, type) and issubclass(t, msgspec.Struct)


def _translate(text: str, doc, typ, source, prefix: str, error) -> InputError:
    m = _AT.match(text)
    msg, path = m.group("msg"), (m.group("path") or "").lstrip(".")
    parts = _split("." + path if path and not path.startswith("[") else path)
    if m.group("iskey"):                # a mapping's key is not one of the allowed names
        enum = re.match(r"Invalid enum value (.+)", msg)
        choices = _choices(_field_type(typ, parts), key=True)
        bad = enum.group(1) if enum else msg
        return error(source, _join(_join(prefix, path), bad.strip("'\"")),
                     f"a key among {choices}" if choices else "an allowed key", bad.strip("'\""))
    unknown = re.match(r"Object contains unknown field `(.+)`", msg)
    if unknown:
        name = unknown.group(1)
        where = _struct_at(typ, parts)
        names = known_keys(where) if where is not None else []
        nested = [f"{f.encode_name}.{name}" for f in (msgspec.structs.fields(where) if where is not None else ())
                  if _is_struct(_unwrap(f.type)) and name in known_keys(_unwrap(f.type))]
        text = (f"a key of {_join(prefix, path) or 'the top level'} (did you mean {nested[0]!r}?)" if nested
                else unknown_key_text(name, names, _join(prefix, path)))
        return error(source, _join(_join(prefix, path), name), text, name)
    missing = re.match(r"Object missing required field `(.+)`", msg)
    if missing:
        return error(source, _join(_join(prefix, path), missing.group(1)), "a value (this key is required)", None)
    key = _join(prefix, path.replace("[...]", "")) or "(top level)"
    own = re.match(r"^(\w+): (.+)$", msg, re.S)
    where = _struct_at(typ, parts)
    if own and where is not None and own.group(1) in known_keys(where):
        # a record's own check (__post_init__) names its field: "volume_min: below volume_max ..."
        return error(source, _join(key if path else prefix, own.group(1)), own.group(2),
                     _value_at(doc, parts + [own.group(1)]))
    if msg.startswith("Invalid enum value"):
        choices = _choices(_field_type(typ, parts))
        return error(source, key, f"one of {choices}" if choices else "an allowed value", _value_at(doc, parts))
    expected = _expected(msg)
    bounded = _range_text(_field_type(typ, parts))
    if bounded and re.match(r"Expected `(int|float)` [<>]", msg):
        expected = bounded
    described = _description(_field_type(typ, parts))
    if described:
        expected = f"{expected} ({described})"
    return error(source, key, expected, _value_at(doc, parts))


def _metas(t: Any) -> tuple[list, Any]:
    """The ``msgspec.Meta`` annotations of a field type (outermost first, through ``X | None``) and
    the type they annotate."""
    args = getattr(t, "__args__", None)
    if args and type(None) in args and len(args) == 2 and getattr(t, "__metadata__", None) is None:
        t = next(a for a in args if a is not type(None))
    metas = []
    while getattr(t, "__metadata__", None) is not None:
        metas += [m for m in t.__metadata__ if isinstance(m, msgspec.Meta)]
        t = t.__origin__
    return metas, t


def _description(t: Any) -> str | None:
    """The ``Meta(description=...)`` of an annotated field: what its value means (e.g. "[width, height]")."""
    return next((m.description for m in _metas(t)[0] if m.description), None)


def _range_text(t: Any) -> str | None:
    """"a number in (0, 1]" for a field bounded on both sides (msgspec names only the side the
    value broke)."""
    lo = hi = None
    lo_open = hi_open = False
    metas, base = _metas(t)
    for meta in metas:
        if meta.ge is not None:
            lo = meta.ge
        if meta.gt is not None:
            lo, lo_open = meta.gt, True
        if meta.le is not None:
            hi = meta.le
        if meta.lt is not None:
            hi, hi_open = meta.lt, True
    if lo is None or hi is None:
        return None
    word = "an integer" if base is int else "a number"
    num = lambda x: f"{x:g}"
    return f"{word} in {'(' if lo_open else '['}{num(lo)}, {num(hi)}{')' if hi_open else ']'}"


def _field_type(typ: Any, parts: list) -> Any:
    """The annotated type of the field at ``parts`` (list items and mapping values followed)."""
    cur = typ
    for p in parts:
        cur = _unwrap(cur)
        if isinstance(p, str) and p != "..." and _is_struct(cur):
            cur = next((f.type for f in msgspec.structs.fields(cur) if f.encode_name == p), None)
        else:
            args = getattr(cur, "__args__", ())
            cur = args[-1] if args else None
    return cur


def _choices(t: Any, key: bool = False) -> str | None:
    """The allowed values of a Literal type (of a mapping's keys with ``key``), as text."""
    t = _unwrap(t)
    if key:
        args = getattr(t, "__args__", ())
        t = _unwrap(args[0]) if args else None
    values = getattr(t, "__args__", None)
    if not values or not all(isinstance(v, (str, int)) for v in values):
        return None
    return ", ".join(str(v) for v in values)


def _expected(msg: str) -> str:
    """msgspec's "Expected `int` >= 1, got `str`" as "an integer >= 1"; other messages as they are."""
    m = re.match(r"Expected `([^`]+)`(.*?)(?:, got .*)?$", msg)
    if not m:
        enum = re.match(r"Invalid enum value (.+)", msg)
        return "one of the allowed values" if enum else msg
    kinds = [_TYPE_WORDS.get(k.strip(), k.strip()) for k in m.group(1).split("|")]
    rest = m.group(2).strip()
    rest = re.sub(r"of length (\d+)", r"of \1 items", rest)
    rest = re.sub(r"of length >= (\d+)", r"of at least \1 items", rest)
    rest = re.sub(r"of length <= (\d+)", r"of at most \1 items", rest)
    return " or ".join(kinds) + (f" {rest}" if rest else "")


def _check_finite(obj: Any, path: str, source, error) -> None:
    """Every float of a record is finite (YAML's .nan and .inf are numbers to msgspec)."""
    if isinstance(obj, float):
        if not math.isfinite(obj):
            raise error(source, path or "(top level)", "a finite number", obj)
    elif isinstance(obj, msgspec.Struct):
        for name in obj.__struct_fields__:
            _check_finite(getattr(obj, name), _join(path, name), source, error)
    elif isinstance(obj, (list, tuple)):
        for i, v in enumerate(obj):
            _check_finite(v, f"{path}[{i}]", source, error)
    elif isinstance(obj, dict):
        for k, v in obj.items():
            _check_finite(v, _join(path, str(k)), source, error)
