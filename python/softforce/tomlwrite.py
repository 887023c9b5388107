"""Writing TOML, which the standard library only reads: ``toml_line`` is one ``key = value``,
with floats written exactly so a file reads back equal."""

from __future__ import annotations

import json
import math
from typing import Any


def toml_value(value: Any) -> str:
    """One TOML value: arrays, booleans, integers, strings, and floats written exactly."""
    if isinstance(value, list | tuple):
        return "[" + ", ".join(toml_value(v) for v in value) + "]"
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, str):
        return json.dumps(value)  # a JSON string is a valid TOML basic string
    if isinstance(value, float):
        if math.isnan(value):
            return "nan"
        if math.isinf(value):
            return "inf" if value > 0 else "-inf"
        return repr(value)  # the shortest repr that round-trips exactly
    raise TypeError(f"cannot write {value!r} to TOML")


def toml_key(key: str) -> str:
    """A bare key where TOML allows one, else a quoted key."""
    return key if key.replace("_", "").replace("-", "").isalnum() else json.dumps(key)


def toml_line(key: str, value: Any) -> str:
    """``key = value``, one line of a TOML table."""
    return f"{toml_key(key)} = {toml_value(value)}"
