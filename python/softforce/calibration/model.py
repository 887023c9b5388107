"""The ``Calibration``: a robot's fitted parameters, its TOML file and ``apply(cfg)``."""

from __future__ import annotations

import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..config import ControllerConfig
from ..errors import config_error, unknown_key
from ..files import write_text
from ..tomlwrite import toml_line
from ._helpers import _fmt, _matrix, _samples, _vector

_DAMPING_KEYS = ("offset_in_kpa", "slope_in", "offset_out_kpa", "slope_out")

# Every key a calibration file may hold, by section ("": the top level); [metadata] is free.
# ``from_toml`` refuses any other, so a typo (``k_V``, ``[dampng]``) is not silently dropped.
FILE_KEYS: dict[str, tuple[str, ...]] = {
    "": ("k_v", "p0", "d_v", "a", "h", "damping", "compensation", "tare", "metadata"),
    "damping": (*_DAMPING_KEYS, "deadband_ml_s"),
    "compensation": (
        "knot0_ml",
        "knot_step_ml",
        "pv_residual_kpa",
        "a_scale",
        "ha_table",
        "hysteresis_kpa",
        "hysteresis_compliance_ml_kpa",
        "hysteresis_coupling_ml_kpa",
        "relaxation_kpa_per_ml",
        "relaxation_tau_s",
    ),
    "tare": ("pressure_offset_kpa",),
}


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
    # The compensated estimator's tables (``fit_compensation``): identity without them, so a
    # file without a [compensation] section still applies (and compensated then differs from
    # the paper's estimator only where damping_law = "piecewise").
    comp_knot0_ml: float = 0.5
    comp_knot_step_ml: float = 0.5
    pv_residual_kpa: Any = None  # n x knots (kPa)
    a_scale: Any = None  # n x knots
    ha_table: Any = None  # m n x knots (N/kPa), or 0 rows: not used
    hysteresis_kpa: Any = None  # n (kPa): half the gap between inflating and deflating
    hysteresis_compliance_ml_kpa: Any = 0.0  # n (or one) c_i: the play follows V_i - c_i P_i ...
    hysteresis_coupling_ml_kpa: float = 0.0  # ... - c_o (the others' P): c's off-diagonal
    relaxation_kpa_per_ml: float = 0.0  # the relaxation observer (0: off) ...
    relaxation_tau_s: float = 20.0  # ... and its time constant
    # The bring-up tare (softforce.bringup.tare): each transducer's zero offset (kPa), which
    # the loop subtracts from the raw pressure before its filter. None: no [tare] section.
    pressure_offset_kpa: Any = None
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
        self.comp_knot0_ml = float(self.comp_knot0_ml)
        self.comp_knot_step_ml = float(self.comp_knot_step_ml)
        # one value (a file from before per-actuator compliances) holds for every actuator
        c = np.atleast_1d(np.asarray(self.hysteresis_compliance_ml_kpa, dtype=float))
        self.hysteresis_compliance_ml_kpa = _vector(
            np.full(n, c[0]) if c.size == 1 else c, "hysteresis_compliance_ml_kpa", n
        )
        self.hysteresis_coupling_ml_kpa = float(self.hysteresis_coupling_ml_kpa)
        self.relaxation_kpa_per_ml = float(self.relaxation_kpa_per_ml)
        self.relaxation_tau_s = float(self.relaxation_tau_s)
        if self.pv_residual_kpa is None:
            self.pv_residual_kpa = np.zeros((n, 2))
        if self.a_scale is None:
            self.a_scale = np.ones((n, 2))
        self.hysteresis_kpa = _vector(
            np.zeros(n) if self.hysteresis_kpa is None else self.hysteresis_kpa,
            "hysteresis_kpa",
            n,
        )
        if self.ha_table is None or np.size(self.ha_table) == 0:
            self.ha_table = np.zeros((0, np.asarray(self.a_scale).shape[1]))
        else:
            self.ha_table = _samples(self.ha_table, "ha_table")
        self.pv_residual_kpa = _samples(self.pv_residual_kpa, "pv_residual_kpa")
        self.a_scale = _samples(self.a_scale, "a_scale")
        for key in ("pv_residual_kpa", "a_scale"):
            table = getattr(self, key)
            if table.shape[0] != n or table.shape[1] < 2:
                raise config_error(key, f"must be n = {n} rows of 2 or more knots")
        if self.pressure_offset_kpa is not None:
            self.pressure_offset_kpa = _vector(self.pressure_offset_kpa, "pressure_offset_kpa", n)
        self.metadata = {str(k): _plain(v) for k, v in self.metadata.items()}

    @property
    def n(self) -> int:
        return int(self.k_v.shape[0])

    @property
    def m(self) -> int:
        return int(self.h.shape[0])

    @property
    def has_compensation(self) -> bool:
        """Whether this holds the compensated estimator's tables: without them (a file with no
        [compensation] section, or identity tables) ``estimator = "compensated"`` would run
        the paper's estimator under another name."""
        return bool(
            np.any(self.pv_residual_kpa != 0.0)
            or np.any(self.a_scale != 1.0)
            or self.ha_table.size
            or np.any(self.hysteresis_kpa != 0.0)
            or np.any(self.hysteresis_compliance_ml_kpa != 0.0)
            or self.relaxation_kpa_per_ml != 0.0
        )

    def apply(self, cfg: ControllerConfig) -> ControllerConfig:
        """A copy of ``cfg`` with this calibration's k_v, p0, d_v, a and h, and what the
        compensated estimator uses (the piecewise damping, the P(V) and a(V) tables); which
        estimator runs stays ``cfg.estimator``'s choice."""
        if cfg.n != self.n or cfg.m != self.m:
            raise config_error(
                "calibration",
                f"is for n = {self.n} actuators and m = {self.m} axes; the config has "
                f"n = {cfg.n}, m = {cfg.m}",
            )
        out = cfg.copy()
        out.k_v, out.p0, out.d_v = self.k_v.tolist(), self.p0.tolist(), self.d_v.tolist()
        out.a, out.h = self.a, self.h.tolist()
        out.damping_offset_in_kpa = self.offset_in_kpa.tolist()
        out.damping_slope_in = self.slope_in.tolist()
        out.damping_offset_out_kpa = self.offset_out_kpa.tolist()
        out.damping_slope_out = self.slope_out.tolist()
        out.damping_deadband_ml_s = self.deadband_ml_s
        out.comp_knot0_ml, out.comp_knot_step_ml = self.comp_knot0_ml, self.comp_knot_step_ml
        out.pv_residual_kpa, out.a_scale = self.pv_residual_kpa.tolist(), self.a_scale.tolist()
        out.ha_table = self.ha_table.tolist()
        out.hysteresis_kpa = self.hysteresis_kpa.tolist()
        out.hysteresis_compliance_ml_kpa = self.hysteresis_compliance_ml_kpa.tolist()
        out.hysteresis_coupling_ml_kpa = self.hysteresis_coupling_ml_kpa
        out.relaxation_kpa_per_ml = [self.relaxation_kpa_per_ml]
        out.relaxation_tau_s = self.relaxation_tau_s
        if self.pressure_offset_kpa is not None:
            out.pressure_offset_kpa = self.pressure_offset_kpa.tolist()
        return out.validate()

    def to_dict(self) -> dict[str, Any]:
        """Plain Python values: the TOML file's content."""
        tare = (
            {}
            if self.pressure_offset_kpa is None
            else {"tare": {"pressure_offset_kpa": self.pressure_offset_kpa.tolist()}}
        )
        return {
            **tare,
            "k_v": self.k_v.tolist(),
            "p0": self.p0.tolist(),
            "d_v": self.d_v.tolist(),
            "a": self.a,
            "h": self.h.tolist(),
            "damping": {
                **{key: getattr(self, key).tolist() for key in _DAMPING_KEYS},
                "deadband_ml_s": self.deadband_ml_s,
            },
            "compensation": {
                "knot0_ml": self.comp_knot0_ml,
                "knot_step_ml": self.comp_knot_step_ml,
                "pv_residual_kpa": self.pv_residual_kpa.tolist(),
                "a_scale": self.a_scale.tolist(),
                "ha_table": self.ha_table.tolist(),
                "hysteresis_kpa": self.hysteresis_kpa.tolist(),
                "hysteresis_compliance_ml_kpa": self.hysteresis_compliance_ml_kpa.tolist(),
                "hysteresis_coupling_ml_kpa": self.hysteresis_coupling_ml_kpa,
                "relaxation_kpa_per_ml": self.relaxation_kpa_per_ml,
                "relaxation_tau_s": self.relaxation_tau_s,
            },
            "metadata": dict(self.metadata),
        }

    def to_toml(self, path: str | Path) -> Path:
        """Write the calibration to TOML (floats exactly: ``from_toml`` gives it back equal)."""
        path = Path(path)
        return write_text(path, self.toml_text())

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
            lines.append(toml_line(key, d[key]))
        lines += ["", "# piecewise line damping per actuator (paper, eq. for D_V)", "[damping]"]
        lines += [toml_line(k, v) for k, v in d["damping"].items()]
        lines += [
            "",
            "# the compensated estimator's tables: per actuator, at volume knots",
            "# knot0_ml + k knot_step_ml, P(V) beyond K_V V + P_0 (kPa) and a(V) relative to a",
            "[compensation]",
        ]
        lines += [toml_line(k, v) for k, v in d["compensation"].items()]
        if "tare" in d:
            lines += ["", "# the bring-up tare: each transducer's zero offset (kPa)", "[tare]"]
            lines += [toml_line(k, v) for k, v in d["tare"].items()]
        lines += ["", "[metadata]"]
        lines += [toml_line(k, v) for k, v in d["metadata"].items()]
        return "\n".join(lines) + "\n"

    @classmethod
    def from_toml(cls, path: str | Path) -> Calibration:
        """Read a file written by ``to_toml``."""
        with open(path, "rb") as f:
            data = tomllib.load(f)
        try:
            damping = data["damping"]  # first: a configuration's file lacks it
            check_keys(data, path)
            return cls(
                k_v=data["k_v"],
                p0=data["p0"],
                d_v=data["d_v"],
                a=data["a"],
                h=data["h"],
                **{key: damping[key] for key in _DAMPING_KEYS},
                deadband_ml_s=damping["deadband_ml_s"],
                **_compensation_from(data.get("compensation")),
                pressure_offset_kpa=data.get("tare", {}).get("pressure_offset_kpa"),
                metadata=data.get("metadata", {}),
            )
        except KeyError as e:
            raise config_error(str(e.args[0]), f"missing from calibration file {path}") from None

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


def check_keys(data: dict[str, Any], path: str | Path) -> None:
    """Refuse a key ``FILE_KEYS`` does not list, naming it and the closest known one; a
    configuration's field (``g_p``) is said to be one, since it belongs in the other file."""
    from ..config import FIELDS

    for section, known in FILE_KEYS.items():
        table = data if not section else data.get(section, {})
        where = f"calibration file {path}" + (f", section [{section}]" if section else "")
        if not isinstance(table, dict):
            raise config_error(section, f"must be a [{section}] section in {path}")
        for key in table:
            if key in known:
                continue
            if not section and key in FIELDS:
                raise config_error(
                    key,
                    f"is a ControllerConfig field, not a key of calibration file {path} (a "
                    "calibration holds what was measured: see docs/calibration.md)",
                )
            raise unknown_key(key, known, where)


def _compensation_from(section: dict[str, Any] | None) -> dict[str, Any]:
    """Calibration keywords from a file's [compensation] section (none: identity tables)."""
    if section is None:
        return {}
    return {
        "comp_knot0_ml": section["knot0_ml"],
        "comp_knot_step_ml": section["knot_step_ml"],
        "pv_residual_kpa": section["pv_residual_kpa"],
        "a_scale": section["a_scale"],
        "ha_table": section.get("ha_table"),
        "hysteresis_kpa": section.get("hysteresis_kpa"),
        "hysteresis_compliance_ml_kpa": section.get("hysteresis_compliance_ml_kpa", 0.0),
        "hysteresis_coupling_ml_kpa": section.get("hysteresis_coupling_ml_kpa", 0.0),
        "relaxation_kpa_per_ml": section.get("relaxation_kpa_per_ml", 0.0),
        "relaxation_tau_s": section.get("relaxation_tau_s", 20.0),
    }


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
    raise config_error("metadata", f"values must be numbers, strings or lists; got {value!r}")
