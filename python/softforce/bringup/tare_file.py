"""The tare in the calibration TOML file: ``save_tare`` replaces its ``[tare]`` section and
keeps every other line; ``read_tare`` reads it back."""

from __future__ import annotations

import datetime
import math
import tomllib
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import config_error
from ..files import write_text
from ..tomlwrite import toml_line


def save_tare(path: str | Path, offset_kpa: Any) -> Path:
    """Store the tare in the calibration TOML ``path``: its ``[tare]`` section is replaced (or
    added) and every other line of the file is kept as it was; a missing file is created with
    only the ``[tare]`` section (``softforce calibrate --out`` the same file keeps it)."""
    path = Path(path)
    values = [float(v) for v in np.atleast_1d(offset_kpa)]
    if not all(math.isfinite(v) for v in values):
        raise config_error("pressure_offset_kpa", f"must be finite; got {values}")
    stamp = datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds")
    section = [
        "[tare]",
        f"# the bring-up tare of {stamp}: each transducer's zero offset (kPa)",
        toml_line("pressure_offset_kpa", values),
    ]
    old = path.read_text().splitlines() if path.exists() else []
    kept: list[str] = []
    inside = False
    for line in old:
        stripped = line.strip()
        if stripped.startswith("[") and not stripped.startswith("[["):
            inside = stripped == "[tare]"
        if not inside:
            kept.append(line)
    while kept and not kept[-1].strip():
        kept.pop()
    text = "\n".join(([*kept, ""] if kept else []) + section) + "\n"
    tomllib.loads(text)  # never write a file that does not read back
    return write_text(path, text)


def read_tare(path: str | Path) -> np.ndarray | None:
    """The ``[tare]`` offsets of a calibration TOML file (None without that section)."""
    with open(path, "rb") as f:
        data = tomllib.load(f)
    tare_section = data.get("tare")
    if tare_section is None:
        return None
    return np.asarray(tare_section["pressure_offset_kpa"], dtype=float)
