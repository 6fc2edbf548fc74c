"""Error types. Every rejection of bad input names the file, the field (or line) and what was expected."""
from __future__ import annotations

__all__ = ["TrackerdError", "InputError", "ConfigError", "CalibrationError", "RecordingError",
           "BVHError", "DecodeError", "DeviceError"]


class TrackerdError(Exception):
    """Base class of trackerd's own errors."""


class InputError(TrackerdError, ValueError):
    """Bad input: ``source`` (a file, or None), ``field`` (key path or line), what was ``expected``, what was ``got``."""

    kind = "input"

    def __init__(self, source, field: str, expected: str, got=None):
        self.source = None if source is None else str(source)
        self.field = field
        self.expected = expected
        self.got = got
        where = f"{self.source}: " if self.source else ""
        msg = f"{where}{field}: expected {expected}"
        if got is not None:
            g = repr(got)
            msg += f", got {g[:200] + '...' if len(g) > 200 else g}"
        super().__init__(msg)

    def __reduce__(self):
        # picklable with its fields (the default pickles only the message): an error raised in a
        # worker process reaches the parent (multiprocessing) instead of breaking its result queue
        return self.__class__, (self.source, self.field, self.expected, self.got)


class ConfigError(InputError):
    kind = "configuration"


class CalibrationError(InputError):
    kind = "calibration"


class RecordingError(InputError):
    kind = "recording"


class BVHError(InputError):
    kind = "bvh"


class DecodeError(InputError):
    """A malformed message on the wire (ZeroMQ pose stream)."""

    kind = "message"


class DeviceError(TrackerdError, RuntimeError):
    """A compute device (GPU) is missing or failed."""
