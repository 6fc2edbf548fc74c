"""The subcommands of ``trackerd``, one module each, and what several of them share."""
from __future__ import annotations

import json

from trackerd.errors import ConfigError


def json_option(text, option: str, what: str) -> dict:
    """A command-line option holding a JSON object (``--tracker``, ``--processing``); {} when not given."""
    if not text:
        return {}
    try:
        d = json.loads(text)
    except json.JSONDecodeError as e:
        raise ConfigError(option, "(json)", f"a JSON object of {what}", str(e)) from None
    if not isinstance(d, dict):
        raise ConfigError(option, "(json)", f"a JSON object of {what}", d)
    return d
