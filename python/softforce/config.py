"""ControllerConfig: the loop's configuration, with the paper's symbols as field names."""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Any

import numpy as np

from . import _core
from .errors import ConfigError, config_error, unknown_key
from .files import write_text
from .tomlwrite import toml_line

# Field name -> (kind, description with shape and unit), from the one table in sfa_core
# (ControllerConfig::FIELDS). Kinds: "scalar", "int", "vector" (n, or "n or 1"), "matrix",
# "choice" (one of the names CHOICES gives).
FIELDS: dict[str, tuple[str, str]] = {
    name: (kind, description) for name, kind, _shape, _unit, description in _core.CONFIG_FIELDS
}
CHOICES: dict[str, tuple[str, ...]] = {
    name: tuple(shape.split("|"))
    for name, kind, shape, _unit, _description in _core.CONFIG_FIELDS
    if kind == "choice"
}


class ControllerConfig:
    """Configuration of the force loop. Every field is an attribute (see ``FIELDS``).

    Build one from the paper (``sfa_paper()``, ``see_paper()``), from a TOML file
    (``from_toml``), or from keywords on top of the SFA paper defaults. Values are checked when a
    file is read, when a controller starts, or by ``validate()``: a broken rule raises
    ``ConfigError`` naming the field.
    """

    __slots__ = tuple(FIELDS)

    def __init__(self, **fields: Any) -> None:
        base = _core.paper_config("sfa")
        unknown = set(fields) - set(FIELDS)
        if unknown:
            raise unknown_key(sorted(unknown)[0], tuple(FIELDS), "a ControllerConfig")
        for name in FIELDS:
            setattr(self, name, fields.get(name, base[name]))

    @classmethod
    def sfa_paper(cls) -> ControllerConfig:
        """The paper's single SFA: PD control, G_P 1.97, G_D 0.2, a = 1/48.5 N/kPa."""
        return cls(**_core.paper_config("sfa"))

    @classmethod
    def see_paper(cls) -> ControllerConfig:
        """The paper's SEE: three SFAs, its K_V estimate, PI control (G_P 1.97, G_I 0.02)."""
        return cls(**_core.paper_config("see"))

    @classmethod
    def paper(cls, robot: str) -> ControllerConfig:
        """The paper's configuration of ``robot``, "sfa" or "see" (ConfigError otherwise)."""
        return cls(**_core.paper_config(robot))

    @property
    def n(self) -> int:
        """Number of actuators (rows of k_v)."""
        return int(np.atleast_2d(np.asarray(self.k_v, dtype=float)).shape[0])

    @property
    def m(self) -> int:
        """Number of Cartesian force axes (rows of h)."""
        return int(np.atleast_2d(np.asarray(self.h, dtype=float)).shape[0])

    def to_dict(self) -> dict[str, Any]:
        """Plain Python values (lists for arrays), as the Rust core takes them."""
        out: dict[str, Any] = {}
        for name, (kind, _) in FIELDS.items():
            value = getattr(self, name)
            try:
                if kind == "matrix":
                    array = np.asarray(value, dtype=float)
                    if array.size == 0:  # a table with no rows (ha_table unused)
                        out[name] = []
                        continue
                    if array.ndim != 2:
                        raise config_error(name, f"must be a 2-D array; got {array.ndim}-D")
                    out[name] = array.tolist()
                elif kind == "vector":
                    array = np.asarray(value, dtype=float)
                    if array.ndim != 1:
                        raise config_error(name, f"must be a 1-D array; got {array.ndim}-D")
                    out[name] = array.tolist()
                elif kind == "choice":
                    if value not in CHOICES[name]:
                        raise config_error(
                            name, f"must be one of {', '.join(CHOICES[name])}; got {value!r}"
                        )
                    out[name] = value
                elif kind == "int":
                    if isinstance(value, bool) or int(value) != value or value < 0:
                        raise config_error(name, f"must be a whole number >= 0; got {value!r}")
                    out[name] = int(value)
                else:
                    out[name] = float(value)
            except (TypeError, ValueError) as e:
                if isinstance(e, ConfigError):
                    raise
                raise config_error(name, f"must be numeric; got {value!r}") from None
        return out

    def validate(self) -> ControllerConfig:
        """Check every rule now; raises ConfigError naming the first broken field."""
        _core.validate_config(self.to_dict())
        return self

    def copy(self) -> ControllerConfig:
        return ControllerConfig(**self.to_dict())

    def to_toml(self, path: str | Path) -> Path:
        """Write every field to a TOML file (floats written exactly: the round trip is exact)."""
        path = Path(path)
        return write_text(path, self.toml_text())

    def toml_text(self) -> str:
        """What ``to_toml`` writes (a recording keeps it in its metadata)."""
        lines = ["# softforce ControllerConfig", ""]
        for name, value in self.to_dict().items():
            lines.append(f"# {FIELDS[name][1]}")
            lines.append(toml_line(name, value))
        return "\n".join(lines) + "\n"

    @classmethod
    def from_toml(cls, path: str | Path) -> ControllerConfig:
        """Read a TOML file written by ``to_toml`` (missing fields take the SFA paper defaults)
        and check it (``validate``): a calibration that is out of its physical ranges is
        refused here, naming the field, before any controller is built from it."""
        with open(path, "rb") as f:
            data = tomllib.load(f)
        return cls(**data).validate()

    def __eq__(self, other: object) -> bool:
        return isinstance(other, ControllerConfig) and self.to_dict() == other.to_dict()

    def __repr__(self) -> str:
        d = self.to_dict()
        return f"ControllerConfig(n={self.n}, m={self.m}, rate_hz={d['rate_hz']}, k_v={d['k_v']})"
