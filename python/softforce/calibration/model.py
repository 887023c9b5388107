"""The ``Calibration``: a robot's fitted parameters, its TOML file and ``apply(cfg)``."""

from __future__ import annotations

import json
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..config import ControllerConfig, _config_error, _toml_value
from ._helpers import _fmt, _matrix, _vector

_DAMPING_KEYS = ("offset_in_kpa", "slope_in", "offset_out_kpa", "slope_out")


@dataclass
class Calibration:
    """A robot's calibration: what ``apply`` puts into a ControllerConfig (k_v, p0, d_v, a, h),
    the piecewise damping model, and metadata (date, plant, ranges, residuals).

    ``fits`` keeps the fit objects of the run that made it (not saved, not compared).
    """

    k_v: np.ndarray  # n x n (kPa/ml)
    p0: np.ndarray  # n (kPa)
    d_v: np.ndarray  # n x n (kPa/(ml/s))
    a: float  # N/kPa
    h: np.ndarray  # m x n
    offset_in_kpa: np.ndarray  # n
    slope_in: np.ndarray  # n
    offset_out_kpa: np.ndarray  # n
    slope_out: np.ndarray  # n
    deadband_ml_s: float
    metadata: dict[str, Any] = field(default_factory=dict)
    fits: dict[str, Any] = field(default_factory=dict, compare=False, repr=False)

    def __post_init__(self) -> None:
        self.k_v = _matrix(self.k_v, "k_v")
        n = self.k_v.shape[0]
        self.p0 = _vector(self.p0, "p0", n)
        self.d_v = _matrix(self.d_v, "d_v", n)
        self.h = _matrix(self.h, "h", cols=n)
        for key in _DAMPING_KEYS:
            setattr(self, key, _vector(getattr(self, key), key, n))
        self.a = float(self.a)
        self.deadband_ml_s = float(self.deadband_ml_s)
        self.metadata = {str(k): _plain(v) for k, v in self.metadata.items()}

    @property
    def n(self) -> int:
        return int(self.k_v.shape[0])

    @property
    def m(self) -> int:
        return int(self.h.shape[0])

    def apply(self, cfg: ControllerConfig) -> ControllerConfig:
        """A copy of ``cfg`` with this calibration's k_v, p0, d_v, a and h."""
        if cfg.n != self.n or cfg.m != self.m:
            raise _config_error(
                "calibration",
                f"is for n = {self.n} actuators and m = {self.m} axes; the config has "
                f"n = {cfg.n}, m = {cfg.m}",
            )
        out = cfg.copy()
        out.k_v, out.p0, out.d_v = self.k_v.tolist(), self.p0.tolist(), self.d_v.tolist()
        out.a, out.h = self.a, self.h.tolist()
        return out.validate()

    def to_dict(self) -> dict[str, Any]:
        """Plain Python values: the TOML file's content."""
        return {
            "k_v": self.k_v.tolist(),
            "p0": self.p0.tolist(),
            "d_v": self.d_v.tolist(),
            "a": self.a,
            "h": self.h.tolist(),
            "damping": {
                **{key: getattr(self, key).tolist() for key in _DAMPING_KEYS},
                "deadband_ml_s": self.deadband_ml_s,
            },
            "metadata": dict(self.metadata),
        }

    def to_toml(self, path: str | Path) -> Path:
        """Write the calibration to TOML (floats exactly: ``from_toml`` gives it back equal)."""
        path = Path(path)
        path.write_text(self.toml_text())
        return path

    def toml_text(self) -> str:
        """What ``to_toml`` writes (a recording keeps it in its metadata)."""
        d = self.to_dict()
        lines = [
            "# softforce calibration (kPa, ml, ml/s, N)",
            "# k_v: stiffness K_V (kPa/ml); p0: pressure offset P_0 (kPa)",
            "# d_v: linearised line damping D_V (kPa/(ml/s)); a: force transmission (N/kPa)",
            "# h: actuator-to-Cartesian force map H",
        ]
        for key in ("k_v", "p0", "d_v", "a", "h"):
            lines.append(f"{key} = {_toml_value(d[key])}")
        lines += ["", "# piecewise line damping per actuator (paper, eq. for D_V)", "[damping]"]
        lines += [f"{k} = {_toml_value(v)}" for k, v in d["damping"].items()]
        lines += ["", "[metadata]"]
        lines += [f"{_toml_key(k)} = {_toml_value(v)}" for k, v in d["metadata"].items()]
        return "\n".join(lines) + "\n"

    @classmethod
    def from_toml(cls, path: str | Path) -> Calibration:
        """Read a file written by ``to_toml``."""
        with open(path, "rb") as f:
            data = tomllib.load(f)
        try:
            damping = data["damping"]
            return cls(
                k_v=data["k_v"],
                p0=data["p0"],
                d_v=data["d_v"],
                a=data["a"],
                h=data["h"],
                **{key: damping[key] for key in _DAMPING_KEYS},
                deadband_ml_s=damping["deadband_ml_s"],
                metadata=data.get("metadata", {}),
            )
        except KeyError as e:
            raise _config_error(str(e.args[0]), f"missing from calibration file {path}") from None

    def __eq__(self, other: object) -> bool:
        return isinstance(other, Calibration) and self.to_dict() == other.to_dict()

    def summary(self) -> str:
        """A few lines for people: the estimate and the fit quality."""
        md = self.metadata
        rows = [
            f"calibration of {md.get('plant', '?')} ({md.get('date', '?')})",
            f"  K_V (kPa/ml) = {np.array2string(self.k_v, precision=2, suppress_small=True)}",
            f"  P_0 (kPa)    = {_fmt(self.p0)}",
            f"  D_V (kPa/(ml/s)) diagonal = {_fmt(np.diag(self.d_v))}",
            f"  piecewise: in {_fmt(self.offset_in_kpa)} kPa + {_fmt(self.slope_in)} q, "
            f"out -{_fmt(self.offset_out_kpa)} kPa + {_fmt(self.slope_out)} q",
            f"  a = {self.a:.5f} N/kPa ({1 / self.a:.2f} kPa/N)",
            f"  H = {np.array2string(self.h, precision=3, suppress_small=True)}",
        ]
        for key in ("stiffness", "damping", "transmission", "mapping"):
            if f"{key}_rms" in md:
                rows.append(f"  {key}: rms {md[f'{key}_rms']:.3g}, r2 {md[f'{key}_r2']:.4f}")
        if "transmission_volume_ml" in md:
            lo, hi = md["transmission_volume_ml"]
            rows.append(f"  transmission linear within 10 % from {lo:.2f} to {hi:.2f} ml")
        return "\n".join(rows)


def _plain(value: Any) -> Any:
    """numpy scalars and arrays, tuples -> plain Python (what TOML gives back)."""
    if isinstance(value, np.ndarray):
        return _plain(value.tolist())
    if isinstance(value, list | tuple):
        return [_plain(v) for v in value]
    if isinstance(value, bool | str):
        return value
    if isinstance(value, int | np.integer):
        return int(value)
    if isinstance(value, float | np.floating):
        return float(value)
    raise _config_error("metadata", f"values must be numbers, strings or lists; got {value!r}")


def _toml_key(key: str) -> str:
    return key if key.replace("_", "").replace("-", "").isalnum() else json.dumps(key)
