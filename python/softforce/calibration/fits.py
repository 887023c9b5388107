"""Calibration: fit K_V, P_0, D_V, a and H from what the robot itself measures (paper, Sec. II-III).

Two layers:

* **Fits**, pure functions of numpy arrays: ``fit_stiffness``, ``fit_damping``,
  ``fit_transmission``, ``fit_mapping`` and ``h_from_geometry``. Each returns a small dataclass
  with the estimate, its residuals and the fit quality (``rms_*``, ``r2``, ``samples``). Degenerate
  data (too few samples, all volumes equal, rank-deficient) raises ``ConfigError`` naming the
  argument and the rule it broke.
* **Procedures** that drive a running ``Controller`` to collect that data: ``volume_sweep``,
  ``flow_runs``, ``load_steps``, and ``calibrate``, which runs them all and returns a
  ``Calibration`` (TOML round trip, ``apply(cfg)`` -> ``ControllerConfig``).

Units: pressure kPa, volume ml, flow ml/s, force N, time s. n actuators, m Cartesian force axes.
"""

from __future__ import annotations

import datetime
import json
import math
import tomllib
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..config import ControllerConfig, _config_error, _toml_value
from ..controller import Controller
from ..errors import ControllerError

Progress = Callable[[str], None] | None


# =============================================================================================
# Fits
# =============================================================================================


@dataclass(frozen=True)
class StiffnessFit:
    """P = K_V V + P_0 by least squares with an intercept."""

    k_v: np.ndarray  # n x n (kPa/ml)
    p0: np.ndarray  # n (kPa)
    residuals_kpa: np.ndarray  # samples x n
    rms_kpa: float
    r2: float
    samples: int


@dataclass(frozen=True)
class DampingFit:
    """Line damping from constant-flow runs: linear D_V and the paper's piecewise model.

    Piecewise, per actuator (the paper's eq. for D_V, q in ml/s):
    ``q > deadband: offset_in + slope_in q``; ``0 < q <= deadband: offset_in``;
    ``-deadband <= q < 0: -offset_out``; ``q < -deadband: slope_out q - offset_out``; 0 at q = 0.
    """

    d_v: np.ndarray  # n x n, diagonal (kPa/(ml/s))
    offset_in_kpa: np.ndarray  # n
    slope_in: np.ndarray  # n (kPa/(ml/s))
    offset_out_kpa: np.ndarray  # n, a magnitude (the model gives -offset_out at small outflow)
    slope_out: np.ndarray  # n (kPa/(ml/s))
    deadband_ml_s: float
    flow_ml_s: np.ndarray  # runs x n: mean flow of each run's kept part
    damping_kpa: np.ndarray  # runs x n: mean damping pressure of each run's kept part
    residuals_kpa: np.ndarray  # runs x n: damping_kpa - D_V flow (linear model)
    rms_kpa: float  # of the linear model over the runs
    r2: float
    piecewise_rms_kpa: float
    samples: int  # telemetry samples kept (after the discarded start of each run)
    runs: int

    def piecewise_kpa(self, flow_ml_s: Any) -> np.ndarray:
        """The piecewise model's damping pressure (kPa) at flows (ml/s), samples x n."""
        q = _samples(flow_ml_s, "flow_ml_s", self.d_v.shape[0])
        out = np.zeros_like(q)
        band = self.deadband_ml_s
        inflow, outflow = q > 0, q < 0
        out = np.where(inflow, self.offset_in_kpa + np.where(q > band, self.slope_in * q, 0), out)
        out = np.where(
            outflow, -self.offset_out_kpa + np.where(q < -band, self.slope_out * q, 0), out
        )
        return out


@dataclass(frozen=True)
class TransmissionFit:
    """f_act = a P_ext through the origin, over the volume range where that line holds."""

    a: float  # N/kPa, the mean of a_per_actuator
    a_per_actuator: np.ndarray  # n (N/kPa)
    volume_range_ml: tuple[float, float]  # data range of the bins where the line holds
    bin_volume_ml: np.ndarray  # bin centres (bins)
    bin_a: np.ndarray  # bins x n: each actuator's slope in each bin (NaN: no data)
    bin_relative_error: np.ndarray  # bins x n: |bin_a - a_j| / a_j
    used: np.ndarray  # bool, samples x n: inside volume_range_ml
    residuals_n: np.ndarray  # samples x n: force_ref - a_j p_ext
    rms_n: float  # over the used samples
    r2: float
    samples: int  # used samples
    tolerance: float

    @property
    def kpa_per_n(self) -> float:
        """1 / a, the paper's way of quoting it (48.5 kPa/N)."""
        return 1.0 / self.a


@dataclass(frozen=True)
class MappingFit:
    """force_ref = H force_act by least squares (no intercept)."""

    h: np.ndarray  # m x n
    residuals_n: np.ndarray  # samples x m
    rms_n: float
    r2: float
    samples: int


def fit_stiffness(volume_ml: Any, pressure_kpa: Any) -> StiffnessFit:
    """K_V (kPa/ml) and P_0 (kPa) from static samples: minimise ||K_V V + P_0 - P||.

    ``volume_ml`` and ``pressure_kpa`` are samples x n (or 1-D for one actuator), each row a
    settled pose. The samples must span the actuator space: every actuator at several volumes,
    and (n > 1) not all actuators moved together, or the coupling terms are not identifiable.
    """
    v = _samples(volume_ml, "volume_ml")
    n = v.shape[1]
    p = _samples(pressure_kpa, "pressure_kpa", n)
    _same_rows(v, p, "pressure_kpa", "volume_ml")
    if v.shape[0] < n + 2:
        raise _config_error(
            "volume_ml", f"too few samples: needs at least n + 2 = {n + 2}; got {v.shape[0]}"
        )
    for j in range(n):
        if np.ptp(v[:, j]) == 0.0:
            raise _config_error(
                "volume_ml",
                f"all volumes of actuator {j} are equal ({v[0, j]} ml): sweep each actuator "
                "across its range",
            )
    x = np.column_stack([v, np.ones(len(v))])
    if np.linalg.matrix_rank(x) < n + 1:
        raise _config_error(
            "volume_ml",
            "rank-deficient: the samples do not span the actuator space (e.g. the actuators "
            "always moved together); sample random combinations of volumes",
        )
    coef, *_ = np.linalg.lstsq(x, p, rcond=None)
    residuals = p - x @ coef
    return StiffnessFit(
        k_v=coef[:n].T.copy(),
        p0=coef[n].copy(),
        residuals_kpa=residuals,
        rms_kpa=_rms(residuals),
        r2=_r2(p, residuals),
        samples=int(v.shape[0]),
    )


@dataclass(frozen=True)
class FlowRun:
    """One constant-flow run (telemetry arrays, samples x n) and, optionally, the pressure and
    volume at rest right after it (n each): what is left once the flow stops (hysteresis,
    unrelaxed stress) is not line damping, and is subtracted when given."""

    flow_ml_s: np.ndarray
    volume_ml: np.ndarray
    pressure_kpa: np.ndarray
    rest_pressure_kpa: np.ndarray | None = None
    rest_volume_ml: np.ndarray | None = None


def fit_damping(
    runs: Sequence[FlowRun | Mapping[str, Any]],
    k_v: Any,
    p0: Any,
    *,
    discard_fraction: float = 0.5,
    deadband_ml_s: float = 0.1,
) -> DampingFit:
    """Line damping from constant-flow inflate and deflate runs (paper, eq. for D_V).

    The first ``discard_fraction`` of each run is dropped (the pressure transient of the
    start); each run then gives one point, its mean flow and its damping pressure, so every
    flow counts once whatever its duration. The damping pressure of a run is:

    * without rest data (the paper's way): the mean of ``P - K_V V - P_0`` over the kept part.
      Hysteresis (about +/- 3 kPa, the sign of the flow) and stress that has not relaxed yet
      add to it, so the offsets come out too large;
    * with rest data (``flow_runs`` records it): the pressure drop when the flow stops, i.e.
      ``P - K_V V - P_0`` fitted with a line in V over the kept part and read at the volume
      where the pump stopped, minus the same at rest, ``P_rest - K_V V_rest - P_0``. What
      stays once the flow stops is not damping; reading the run at the stop volume keeps the
      difference between the stiffness under way (unrelaxed) and K_V out of it.

    * linear ``D_V`` (diagonal): least-squares slope through the origin over all runs, inflate
      and deflate pooled (the paper linearises over the flows investigated);
    * piecewise: a line (offset, slope) per flow direction over the runs with
      ``|q| > deadband_ml_s``; needs at least two distinct flows in each direction.
    """
    k = _matrix(k_v, "k_v")
    n = k.shape[0]
    offset = _vector(p0, "p0", n)
    if not 0.0 <= discard_fraction < 1.0:
        raise _config_error("discard_fraction", f"must be >= 0 and < 1; got {discard_fraction}")
    if not (math.isfinite(deadband_ml_s) and deadband_ml_s >= 0.0):
        raise _config_error("deadband_ml_s", f"must be >= 0 and finite; got {deadband_ml_s}")
    if isinstance(runs, FlowRun | Mapping) or len(runs) < 4:
        got = 1 if isinstance(runs, FlowRun | Mapping) else len(runs)
        raise _config_error(
            "runs",
            f"too few runs: needs at least 4 (two flows inflating and two deflating); got {got}",
        )
    flows, damping, kept_total = [], [], 0
    for r, run in enumerate(runs):
        name = f"runs[{r}]"
        if not isinstance(run, FlowRun):
            try:
                run = FlowRun(**run)
            except TypeError:
                raise _config_error(
                    name,
                    "needs flow_ml_s, volume_ml and pressure_kpa (and optionally "
                    f"rest_pressure_kpa, rest_volume_ml); got {sorted(run)}",
                ) from None
        q = _samples(run.flow_ml_s, f"{name}.flow_ml_s", n)
        v = _samples(run.volume_ml, f"{name}.volume_ml", n)
        p = _samples(run.pressure_kpa, f"{name}.pressure_kpa", n)
        _same_rows(q, v, f"{name}.volume_ml", f"{name}.flow_ml_s")
        _same_rows(q, p, f"{name}.pressure_kpa", f"{name}.flow_ml_s")
        start = int(math.ceil(discard_fraction * len(q)))
        if len(q) - start < 2:
            raise _config_error(
                name, f"too few samples: {len(q)}, {len(q) - start} left after the discard"
            )
        resid = p[start:] - v[start:] @ k.T - offset
        damping_kpa = resid.mean(axis=0)
        if run.rest_pressure_kpa is not None:
            if run.rest_volume_ml is None:
                raise _config_error(f"{name}.rest_volume_ml", "needed with rest_pressure_kpa")
            p_rest = _vector(run.rest_pressure_kpa, f"{name}.rest_pressure_kpa", n)
            v_rest = _vector(run.rest_volume_ml, f"{name}.rest_volume_ml", n)
            damping_kpa = _at_stop(resid, v[start:], v_rest) - (p_rest - k @ v_rest - offset)
        flows.append(q[start:].mean(axis=0))
        damping.append(damping_kpa)
        kept_total += len(q) - start
    flow, damp = np.array(flows), np.array(damping)

    d_v = np.zeros((n, n))
    pieces = {key: np.zeros(n) for key in ("offset_in", "slope_in", "offset_out", "slope_out")}
    piece_resid = np.zeros_like(damp)
    for i in range(n):
        qi, di = flow[:, i], damp[:, i]
        for sign, word in ((1, "inflating"), (-1, "deflating")):
            beyond = sign * qi > deadband_ml_s
            distinct = np.unique(np.round(qi[beyond], 3)).size
            if distinct < 2:
                raise _config_error(
                    "runs",
                    f"actuator {i} has runs at {distinct} distinct flow(s) {word} beyond the "
                    f"deadband of {deadband_ml_s} ml/s; the piecewise model needs at least 2 "
                    "in each direction",
                )
        d_v[i, i] = float(qi @ di / (qi @ qi))
        for sign, key in ((1, "in"), (-1, "out")):
            beyond = sign * qi > deadband_ml_s
            x = np.column_stack([qi[beyond], np.ones(beyond.sum())])
            (slope, intercept), *_ = np.linalg.lstsq(x, di[beyond], rcond=None)
            pieces[f"slope_{key}"][i] = slope
            pieces[f"offset_{key}"][i] = sign * intercept
            piece_resid[beyond, i] = di[beyond] - x @ np.array([slope, intercept])
    residuals = damp - flow * np.diag(d_v)
    return DampingFit(
        d_v=d_v,
        offset_in_kpa=pieces["offset_in"],
        slope_in=pieces["slope_in"],
        offset_out_kpa=pieces["offset_out"],
        slope_out=pieces["slope_out"],
        deadband_ml_s=float(deadband_ml_s),
        flow_ml_s=flow,
        damping_kpa=damp,
        residuals_kpa=residuals,
        rms_kpa=_rms(residuals),
        r2=_r2(damp, residuals),
        piecewise_rms_kpa=_rms(piece_resid),
        samples=kept_total,
        runs=len(flow),
    )


def _at_stop(resid_kpa: np.ndarray, volume_ml: np.ndarray, stop_ml: np.ndarray) -> np.ndarray:
    """Each column of the residual, fitted with a line in its volume over the kept part of a
    run and read at the volume where the pump stopped (n)."""
    out = np.empty(resid_kpa.shape[1])
    for i in range(resid_kpa.shape[1]):
        v, r = volume_ml[:, i], resid_kpa[:, i]
        spread = v - v.mean()
        slope = (spread @ (r - r.mean())) / (spread @ spread) if spread @ spread > 0 else 0.0
        out[i] = r.mean() + slope * (stop_ml[i] - v.mean())
    return out


def fit_transmission(
    p_ext_kpa: Any,
    force_ref_n: Any,
    volume_ml: Any,
    *,
    bin_ml: float = 0.5,
    tolerance: float = 0.10,
) -> TransmissionFit:
    """The force transmission a (N/kPa): force_ref = a p_ext, and the volumes where it holds.

    Arrays of one shape: samples (1-D, one actuator) or samples x n (actuator-space reference
    force and pressure change of each actuator, at its volume). Each actuator gets its own
    slope through the origin (``a_per_actuator``) and ``a`` is their mean. The samples are
    binned by volume (``bin_ml``); a bin belongs to the linear range when every actuator's slope
    in it is within ``tolerance`` (relative) of that actuator's slope over the range. Starting
    from the median bin slopes, the slopes are refitted over the longest contiguous run of such
    bins until the run stops changing; ``volume_range_ml`` is the data range of that run (the
    paper finds the transmission constant above 2.5 ml).
    """
    p = _samples(p_ext_kpa, "p_ext_kpa")
    n = p.shape[1]
    f = _samples(force_ref_n, "force_ref_n", n)
    v = _samples(volume_ml, "volume_ml", n)
    _same_rows(p, f, "force_ref_n", "p_ext_kpa")
    _same_rows(p, v, "volume_ml", "p_ext_kpa")
    if not (math.isfinite(bin_ml) and bin_ml > 0):
        raise _config_error("bin_ml", f"must be > 0 and finite; got {bin_ml}")
    if not (math.isfinite(tolerance) and tolerance > 0):
        raise _config_error("tolerance", f"must be > 0 and finite; got {tolerance}")
    if p.shape[0] < 3:
        raise _config_error("p_ext_kpa", f"too few samples: needs at least 3; got {p.shape[0]}")
    for j in range(n):
        if not np.any(p[:, j] != 0):
            raise _config_error("p_ext_kpa", f"actuator {j}: all zero, no load changed it")
        if not np.any(f[:, j] != 0):
            raise _config_error("force_ref_n", f"actuator {j}: all zero, apply known loads")
    index = np.floor(v / bin_ml).astype(int)
    bins = np.arange(index.min(), index.max() + 1)
    bin_a = np.full((len(bins), n), np.nan)
    for b, ib in enumerate(bins):
        for j in range(n):
            sel = index[:, j] == ib
            if sel.sum() >= 2 and p[sel, j] @ p[sel, j] > 0:
                bin_a[b, j] = (f[sel, j] @ p[sel, j]) / (p[sel, j] @ p[sel, j])
    if np.all(np.isnan(bin_a)):
        raise _config_error("p_ext_kpa", "no volume bin holds 2 loaded samples of an actuator")
    a_each = np.nanmedian(bin_a, axis=0)
    chosen: np.ndarray | None = None
    for _ in range(20):
        rel = np.abs(bin_a - a_each) / np.abs(a_each)
        ok = np.all(np.isnan(bin_a) | (rel <= tolerance), axis=1) & ~np.all(np.isnan(bin_a), 1)
        run = _longest_run(ok)
        if run is None:
            raise _config_error(
                "force_ref_n",
                f"the transmission is not linear within {tolerance:.0%} in any volume bin",
            )
        used_bins = bins[run[0] : run[1] + 1]
        used = np.isin(index, used_bins)
        for j in range(n):
            sel = used[:, j]
            if not sel.any() or p[sel, j] @ p[sel, j] == 0:
                raise _config_error(
                    "volume_ml", f"actuator {j} has no loaded sample in the linear range"
                )
            a_each[j] = (f[sel, j] @ p[sel, j]) / (p[sel, j] @ p[sel, j])
        if chosen is not None and np.array_equal(chosen, used_bins):
            break
        chosen = used_bins
    used = np.isin(index, chosen)
    residuals = f - a_each * p
    return TransmissionFit(
        a=float(a_each.mean()),
        a_per_actuator=a_each,
        volume_range_ml=(float(v[used].min()), float(v[used].max())),
        bin_volume_ml=(bins + 0.5) * bin_ml,
        bin_a=bin_a,
        bin_relative_error=np.abs(bin_a - a_each) / np.abs(a_each),
        used=used,
        residuals_n=residuals,
        rms_n=_rms(residuals[used]),
        r2=_r2(f[used], residuals[used], about_zero=True),
        samples=int(used.sum()),
        tolerance=float(tolerance),
    )


def fit_mapping(force_act_n: Any, force_ref_n: Any) -> MappingFit:
    """H (m x n) from actuator-space force estimates and reference Cartesian forces:
    minimise ||force_act H^T - force_ref||. Loads must push the actuators in at least n
    independent directions (samples x n and samples x m)."""
    fa = _samples(force_act_n, "force_act_n")
    n = fa.shape[1]
    fr = _samples(force_ref_n, "force_ref_n")
    _same_rows(fa, fr, "force_ref_n", "force_act_n")
    if fa.shape[0] < n + 1:
        raise _config_error(
            "force_act_n", f"too few samples: needs at least n + 1 = {n + 1}; got {fa.shape[0]}"
        )
    if np.linalg.matrix_rank(fa) < n:
        raise _config_error(
            "force_act_n",
            "rank-deficient: the loads did not push the actuators independently; apply loads "
            f"in at least {n} independent directions",
        )
    coef, *_ = np.linalg.lstsq(fa, fr, rcond=None)
    residuals = fr - fa @ coef
    return MappingFit(
        h=coef.T.copy(),
        residuals_n=residuals,
        rms_n=_rms(residuals),
        r2=_r2(fr, residuals, about_zero=True),
        samples=int(fa.shape[0]),
    )


def h_from_geometry(azimuth_deg: Any, incline_deg: Any, axes: str = "xyz") -> np.ndarray:
    """H from the actuator axes: column i is the unit axis of actuator i, at ``azimuth_deg``
    about z and inclined ``incline_deg`` from z (one value broadcasts), restricted to the
    reported ``axes`` ("xyz" for the SEE, "z" for the single SFA)."""
    az = np.atleast_1d(np.asarray(azimuth_deg, dtype=float))
    inc = np.atleast_1d(np.asarray(incline_deg, dtype=float))
    if az.ndim != 1 or az.size == 0 or not np.all(np.isfinite(az)):
        raise _config_error("azimuth_deg", "must be one finite angle per actuator (degrees)")
    if inc.size == 1:
        inc = np.full(az.size, inc[0])
    if inc.shape != az.shape:
        raise _config_error(
            "incline_deg", f"needs 1 value or one per actuator ({az.size}); got {inc.size}"
        )
    if not np.all(np.isfinite(inc) & (inc >= 0) & (inc < 90)):
        raise _config_error("incline_deg", "must be >= 0 and < 90 (degrees)")
    if not axes or any(c not in "xyz" for c in axes) or len(set(axes)) != len(axes):
        raise _config_error("axes", f"must be distinct letters of 'xyz'; got {axes!r}")
    a, i = np.radians(az), np.radians(inc)
    u = np.vstack([np.sin(i) * np.cos(a), np.sin(i) * np.sin(a), np.cos(i)])
    return u[["xyz".index(c) for c in axes]]


# =============================================================================================
# Procedures on a running Controller
# =============================================================================================


@dataclass(frozen=True)
class VolumeSweep:
    """Settled poses of a volume sweep: mean volume and filtered pressure of each (k x n)."""

    volume_ml: np.ndarray
    pressure_kpa: np.ndarray


@dataclass(frozen=True)
class LoadSteps:
    """Load steps at held volumes: per step, the pose, the pressure before and under the load,
    and the reference force (Cartesian, m)."""

    volume_ml: np.ndarray  # steps x n
    pressure_unloaded_kpa: np.ndarray  # steps x n
    pressure_loaded_kpa: np.ndarray  # steps x n
    force_ref_n: np.ndarray  # steps x m
    skipped: int  # loads left out because they would exceed the pressure limit

    @property
    def p_ext_kpa(self) -> np.ndarray:
        """Pressure change the load caused at constant volume (static sensing), steps x n."""
        return self.pressure_loaded_kpa - self.pressure_unloaded_kpa


def volume_sweep(
    ctl: Controller,
    *,
    points: int = 30,
    volume_range_ml: tuple[float, float] = (2.5, 4.0),
    settle_s: float = 30.0,
    average_s: float = 2.0,
    approach_ml: float = 0.1,
    approach_s: float = 1.0,
    seed: int = 0,
    progress: Progress = None,
) -> VolumeSweep:
    """Visit ``points`` random poses across the actuator space with the tip free.

    Each actuator's volumes are stratified over ``volume_range_ml`` and shuffled independently,
    so the poses are random combinations (not only the diagonal) in random order. Each pose is
    measured twice, approached once from below and once from above (``approach_ml`` beyond it
    for ``approach_s``, each actuator's order at random), and the two averaged: hysteresis
    shifts the pressure by the same amount either way, so it cancels instead of leaving a
    +/- 3 kPa scatter, or a bias if the approach direction correlated with the volume. Each
    approach is held ``settle_s`` (stress relaxation takes tens of seconds) and its last
    ``average_s`` of volume and filtered pressure averaged.
    """
    n = ctl.config.n
    lo, hi = _volume_range(ctl, volume_range_ml, "volume_range_ml")
    if points < n + 2:
        raise _config_error("points", f"must be >= n + 2 = {n + 2}; got {points}")
    _positive(settle_s, "settle_s")
    _positive(average_s, "average_s")
    if average_s > settle_s:
        raise _config_error("average_s", f"must be <= settle_s = {settle_s}; got {average_s}")
    rng = np.random.default_rng(seed)
    strata = np.array([rng.permutation(points) for _ in range(n)]).T + rng.random((points, n))
    targets = lo + (hi - lo) * strata / points
    _free(ctl)
    vol, pres = np.zeros((points, n)), np.zeros((points, n))
    cfg = ctl.config
    for k, target in enumerate(targets):
        first_side = rng.choice([-1.0, 1.0], size=n)
        for side in (first_side, -first_side):
            beyond = np.clip(target + side * approach_ml, cfg.volume_min_ml, cfg.volume_max_ml)
            ctl.set_volume(beyond)
            _run(ctl, approach_s)
            ctl.set_volume(target)
            _run(ctl, settle_s)
            tail = _tail(ctl.telemetry(), average_s)
            vol[k] += tail["volume_ml"].mean(axis=0) / 2
            pres[k] += tail["pressure_kpa"].mean(axis=0) / 2
        _say(progress, f"  sweep {k + 1:3d}/{points}: V {_fmt(vol[k])} ml  P {_fmt(pres[k])} kPa")
    ctl.hold()
    return VolumeSweep(vol, pres)


def flow_runs(
    ctl: Controller,
    *,
    flows_ml_s: Sequence[float] = tuple(np.arange(1, 11) * 0.5),
    volume_range_ml: tuple[float, float] = (2.5, 4.5),
    settle_s: float = 5.0,
    rest_s: float = 0.5,
    progress: Progress = None,
) -> list[FlowRun]:
    """Constant-flow runs, every pump at once: for each flow, inflate from the low to the high
    end of ``volume_range_ml``, stop and rest ``rest_s`` (the pressure at rest is recorded from
    its second half), then deflate back at the same flow and rest again. Returns the runs,
    inflating and deflating, for ``fit_damping``."""
    cfg = ctl.config
    n = cfg.n
    lo, hi = _volume_range(ctl, volume_range_ml, "volume_range_ml")
    flows = np.asarray(flows_ml_s, dtype=float)
    if flows.ndim != 1 or flows.size == 0 or not np.all((flows > 0) & np.isfinite(flows)):
        raise _config_error("flows_ml_s", "must be positive flows (ml/s)")
    if np.any(flows > cfg.flow_limit_ml_s):
        raise _config_error("flows_ml_s", f"must be <= flow_limit_ml_s = {cfg.flow_limit_ml_s}")
    _positive(rest_s, "rest_s")
    _free(ctl)
    runs = []
    for q in flows:
        ctl.set_volume([lo] * n)
        _run(ctl, settle_s)
        ctl.telemetry()
        for sign in (1.0, -1.0):
            ctl.set_flow([sign * q] * n)
            _run(ctl, (hi - lo) / q)
            tel = ctl.telemetry()
            ctl.idle()
            _run(ctl, rest_s)
            rest = _tail(ctl.telemetry(), rest_s / 2)
            runs.append(
                FlowRun(
                    flow_ml_s=tel["flow_ml_s"].copy(),
                    volume_ml=tel["volume_ml"].copy(),
                    pressure_kpa=tel["pressure_kpa"].copy(),
                    rest_pressure_kpa=rest["pressure_kpa"].mean(axis=0),
                    rest_volume_ml=rest["volume_ml"].mean(axis=0),
                )
            )
            half = tel[len(tel) // 2 :]
            _say(
                progress,
                f"  flow {sign * q:+5.2f} ml/s: P - P_rest over the second half "
                f"{_fmt((half['pressure_kpa'] - runs[-1].rest_pressure_kpa).mean(axis=0))} kPa",
            )
    ctl.set_volume([lo] * n)
    _run(ctl, settle_s)
    return runs


def load_steps(
    ctl: Controller,
    volumes_ml: Any,
    loads_n: Any,
    *,
    settle_s: float = 3.0,
    average_s: float = 1.0,
    approach_ml: float = 0.1,
    approach_s: float = 1.0,
    pressure_margin: float = 0.85,
    prompt: Callable[[str], Any] | None = None,
    progress: Progress = None,
) -> LoadSteps:
    """Load steps at held volumes: for each pose (``volumes_ml``, poses x n) and each load
    (``loads_n``, loads x m, Cartesian N; one column for the SFA), record the pressure
    unloaded and then under the load.

    Before each step the pose is approached from the side the load will push each actuator
    to (from above where the load compresses it, from below where it extends it, by
    ``approach_ml``), so the hysteresis is in the same state unloaded and loaded and the
    pressure change is the load's alone. On the simulator the load is applied with
    ``ctl.sim.set_load`` and the reference force is the simulated force sensor
    (``force_true_n``). On hardware ``prompt`` (default ``input``) asks the user to hang and
    remove each load, and the reference is the load as given. A load whose predicted pressure
    (unloaded pressure + H^+ f / a) would pass ``pressure_margin`` of ``pressure_max_kpa`` or
    go below zero is skipped and counted.
    """
    cfg = ctl.config
    n, m = cfg.n, cfg.m
    poses = _samples(volumes_ml, "volumes_ml", n)
    loads = _samples(loads_n, "loads_n", m)
    _positive(settle_s, "settle_s")
    _positive(average_s, "average_s")
    sim = ctl.sim
    ask = prompt or input
    to_act = np.linalg.pinv(np.asarray(cfg.h, dtype=float)) / float(cfg.a)  # kPa per N
    limit = pressure_margin * float(cfg.pressure_max_kpa)
    rows: dict[str, list[np.ndarray]] = {"v": [], "p0": [], "p1": [], "f": []}
    skipped = 0
    _free(ctl)
    for k, pose in enumerate(poses):
        for load in loads:
            push_kpa = to_act @ load
            beyond = np.clip(
                pose + np.sign(push_kpa) * approach_ml, cfg.volume_min_ml, cfg.volume_max_ml
            )
            ctl.set_volume(beyond)
            _run(ctl, approach_s)
            ctl.set_volume(pose)
            _run(ctl, settle_s)
            p_unloaded = _tail(ctl.telemetry(), average_s)["pressure_kpa"].mean(axis=0)
            peak = p_unloaded + push_kpa
            if np.max(peak) > limit or np.min(peak) < 0.0:
                skipped += 1
                _say(progress, f"  pose {k + 1}: load {_fmt(load)} N skipped (pressure limit)")
                continue
            if sim is not None:
                sim.set_load(load if m == 3 else float(load[0]))
            else:
                ask(f"hang {_fmt(load)} N on the tip, then press Enter")
            _run(ctl, settle_s)
            tail = _tail(ctl.telemetry(), average_s)
            ref = tail["force_true_n"].mean(axis=0) if sim is not None else load
            rows["v"].append(tail["volume_ml"].mean(axis=0))
            rows["p0"].append(p_unloaded)
            rows["p1"].append(tail["pressure_kpa"].mean(axis=0))
            rows["f"].append(np.asarray(ref, dtype=float))
            _unload(ctl, sim, ask)
            _say(
                progress,
                f"  pose {k + 1}/{len(poses)} V {_fmt(pose)} ml, load {_fmt(ref)} N: "
                f"dP {_fmt(rows['p1'][-1] - p_unloaded)} kPa",
            )
    if not rows["v"]:
        raise _config_error("loads_n", "every load was skipped: they would pass the pressure limit")
    return LoadSteps(
        volume_ml=np.array(rows["v"]),
        pressure_unloaded_kpa=np.array(rows["p0"]),
        pressure_loaded_kpa=np.array(rows["p1"]),
        force_ref_n=np.array(rows["f"]),
        skipped=skipped,
    )


def default_load_poses(n: int, seed: int = 0) -> np.ndarray:
    """Poses for the transmission steps: 1.0 to 4.0 ml in 0.5 ml steps (below 2.5 ml the
    transmission is not linear, which is what the volume range is found from); for n > 1 each
    actuator is moved by up to +/- 0.2 ml at random, so the loads see several configurations."""
    levels = np.arange(2, 9) * 0.5
    poses = np.repeat(levels[:, None], n, axis=1)
    if n > 1:
        rng = np.random.default_rng(seed)
        poses = poses + rng.uniform(-0.2, 0.2, size=poses.shape)
    return poses


def default_loads(m: int) -> np.ndarray:
    """Loads for the transmission steps (N): along z for the SFA; for the SEE along z and
    tilted in +/- x and +/- y, so that every actuator is pushed independently."""
    if m == 1:
        return np.array([[1.0], [2.0], [3.0]])
    return np.array(
        [
            [0.0, 0.0, 3.0],
            [0.0, 0.0, 6.0],
            [1.5, 0.0, 3.0],
            [-1.5, 0.0, 3.0],
            [0.0, 1.5, 3.0],
            [0.0, -1.5, 3.0],
        ]
    )


@dataclass(frozen=True)
class ForceFit:
    """The transmission and the map, fitted together from load steps (see ``fit_force``)."""

    a: float
    h: np.ndarray
    transmission: TransmissionFit
    mapping: MappingFit


def fit_force(steps: LoadSteps, a_guess: float) -> ForceFit:
    """a and H from load steps. Only their product H a is observable from Cartesian loads;
    H's columns are the actuators' axes, so each column norm of the fitted H a is that
    actuator's transmission. First pass over every step finds the axes and, through
    ``fit_transmission``, the volume range where the transmission is linear; the second pass
    refits over the steps in that range. H is returned as (H a) / a, so per-actuator
    differences in transmission stay in it."""
    p_ext, f_ref, vol = steps.p_ext_kpa, steps.force_ref_n, steps.volume_ml
    keep = np.ones(len(p_ext), dtype=bool)
    for _ in range(2):
        mapping = fit_mapping(a_guess * p_ext[keep], f_ref[keep])
        ha = mapping.h * a_guess  # N/kPa
        axes = ha / np.linalg.norm(ha, axis=0)
        f_act = f_ref @ np.linalg.pinv(axes).T
        tr = fit_transmission(p_ext[keep], f_act[keep], vol[keep])
        lo, hi = tr.volume_range_ml
        keep = np.all((vol >= lo) & (vol <= hi), axis=1)
    a = tr.a
    return ForceFit(a=a, h=ha / a, transmission=tr, mapping=mapping)


# =============================================================================================
# The calibration
# =============================================================================================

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
        path.write_text("\n".join(lines) + "\n")
        return path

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


def calibrate(
    ctl: Controller,
    *,
    plant: str = "",
    sweep_points: int = 30,
    sweep_volume_ml: tuple[float, float] = (2.5, 4.0),
    settle_s: float = 30.0,
    flows_ml_s: Sequence[float] = tuple(np.arange(1, 11) * 0.5),
    flow_volume_ml: tuple[float, float] = (2.5, 4.5),
    load_volumes_ml: Any = None,
    loads_n: Any = None,
    seed: int = 0,
    prompt: Callable[[str], Any] | None = None,
    progress: Progress = None,
) -> Calibration:
    """Run the whole calibration on a running controller and return it.

    1. volume sweep (tip free) -> ``fit_stiffness``: K_V, P_0;
    2. constant-flow runs at ``flows_ml_s``, inflating then deflating -> ``fit_damping``;
    3. load steps at ``load_volumes_ml`` with ``loads_n`` -> ``fit_force``: a, H, and the
       volume range where the transmission is linear.

    ``plant`` describes the robot for the metadata (e.g. "SimPlant.see(seed=1)").
    """
    cfg = ctl.config
    n, m = cfg.n, cfg.m
    _say(progress, f"calibration: volume sweep, {sweep_points} poses, {settle_s:g} s each")
    sweep = volume_sweep(
        ctl,
        points=sweep_points,
        volume_range_ml=sweep_volume_ml,
        settle_s=settle_s,
        seed=seed,
        progress=progress,
    )
    stiffness = fit_stiffness(sweep.volume_ml, sweep.pressure_kpa)
    _say(progress, f"  K_V rms {stiffness.rms_kpa:.2f} kPa, r2 {stiffness.r2:.5f}")
    _say(progress, f"calibration: constant-flow runs at {_fmt(flows_ml_s)} ml/s")
    runs = flow_runs(ctl, flows_ml_s=flows_ml_s, volume_range_ml=flow_volume_ml, progress=progress)
    damping = fit_damping(runs, stiffness.k_v, stiffness.p0)
    _say(progress, f"  D_V {_fmt(np.diag(damping.d_v))} kPa/(ml/s), rms {damping.rms_kpa:.2f}")
    poses = default_load_poses(n, seed) if load_volumes_ml is None else load_volumes_ml
    loads = default_loads(m) if loads_n is None else loads_n
    _say(progress, "calibration: load steps")
    steps = load_steps(ctl, poses, loads, prompt=prompt, progress=progress)
    force = fit_force(steps, float(cfg.a))
    tr, mp = force.transmission, force.mapping
    _say(progress, f"  a {force.a:.5f} N/kPa ({1 / force.a:.2f} kPa/N), H rms {mp.rms_n:.3f} N")
    metadata = {
        "date": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        "plant": plant or ("simulated" if ctl.sim is not None else "hardware"),
        "n": n,
        "m": m,
        "seed": seed,
        "sweep_volume_ml": list(sweep_volume_ml),
        "sweep_points": sweep_points,
        "settle_s": settle_s,
        "flow_ml_s": [float(min(flows_ml_s)), float(max(flows_ml_s))],
        "flow_volume_ml": list(flow_volume_ml),
        "transmission_volume_ml": list(tr.volume_range_ml),
        "kpa_per_n": tr.kpa_per_n,
        "a_per_actuator": tr.a_per_actuator.tolist(),
        "load_steps": len(steps.force_ref_n),
        "load_steps_skipped": steps.skipped,
        "stiffness_rms": stiffness.rms_kpa,
        "stiffness_r2": stiffness.r2,
        "damping_rms": damping.rms_kpa,
        "damping_r2": damping.r2,
        "damping_piecewise_rms": damping.piecewise_rms_kpa,
        "transmission_rms": tr.rms_n,
        "transmission_r2": tr.r2,
        "mapping_rms": mp.rms_n,
        "mapping_r2": mp.r2,
    }
    return Calibration(
        k_v=stiffness.k_v,
        p0=stiffness.p0,
        d_v=damping.d_v,
        a=force.a,
        h=force.h,
        offset_in_kpa=damping.offset_in_kpa,
        slope_in=damping.slope_in,
        offset_out_kpa=damping.offset_out_kpa,
        slope_out=damping.slope_out,
        deadband_ml_s=damping.deadband_ml_s,
        metadata=metadata,
        fits={
            "sweep": sweep,
            "stiffness": stiffness,
            "runs": runs,
            "damping": damping,
            "steps": steps,
            "force": force,
        },
    )


# =============================================================================================
# Helpers
# =============================================================================================


def _samples(values: Any, name: str, n: int | None = None) -> np.ndarray:
    """A finite 2-D float array, samples x columns (a 1-D array is one column)."""
    try:
        arr = np.asarray(values, dtype=float)
    except (TypeError, ValueError):
        raise _config_error(name, "must be a numeric array") from None
    if arr.ndim == 1:
        arr = arr[:, None]
    if arr.ndim != 2 or arr.shape[0] == 0 or arr.shape[1] == 0:
        raise _config_error(name, f"must be samples x n (or 1-D); got shape {arr.shape}")
    if n is not None and arr.shape[1] != n:
        raise _config_error(name, f"must have {n} column(s); got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise _config_error(name, "must be finite (no NaN or inf)")
    return arr


def _same_rows(a: np.ndarray, b: np.ndarray, name_b: str, name_a: str) -> None:
    if a.shape[0] != b.shape[0]:
        raise _config_error(
            name_b, f"needs one row per sample of {name_a} ({a.shape[0]}); got {b.shape[0]}"
        )


def _matrix(values: Any, name: str, n: int | None = None, cols: int | None = None) -> np.ndarray:
    arr = _samples(values, name)
    if cols is None and arr.shape[0] != arr.shape[1]:
        raise _config_error(name, f"must be square (n x n); got shape {arr.shape}")
    if n is not None and arr.shape != (n, n):
        raise _config_error(name, f"must be {n} x {n}; got shape {arr.shape}")
    if cols is not None and arr.shape[1] != cols:
        raise _config_error(name, f"must have {cols} columns; got shape {arr.shape}")
    return arr


def _vector(values: Any, name: str, n: int) -> np.ndarray:
    arr = np.atleast_1d(np.asarray(values, dtype=float))
    if arr.shape != (n,) or not np.all(np.isfinite(arr)):
        raise _config_error(name, f"must be {n} finite value(s); got {values!r}")
    return arr


def _rms(residuals: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.square(residuals)))) if residuals.size else float("nan")


def _r2(y: np.ndarray, residuals: np.ndarray, about_zero: bool = False) -> float:
    """Coefficient of determination, pooled over columns (about each column's mean, or about
    zero for fits through the origin)."""
    centre = 0.0 if about_zero else y.mean(axis=0)
    total = float(np.sum(np.square(y - centre)))
    return 1.0 - float(np.sum(np.square(residuals))) / total if total > 0 else float("nan")


def _longest_run(ok: np.ndarray) -> tuple[int, int] | None:
    """(first, last) index of the longest run of True (the later one on a tie)."""
    best, start = None, None
    for i, good in enumerate(list(ok) + [False]):
        if good and start is None:
            start = i
        elif not good and start is not None:
            if best is None or i - start >= best[1] - best[0] + 1:
                best = (start, i - 1)
            start = None
    return best


def _positive(value: float, name: str) -> None:
    if not (math.isfinite(value) and value > 0):
        raise _config_error(name, f"must be > 0 and finite; got {value}")


def _volume_range(ctl: Controller, rng: tuple[float, float], name: str) -> tuple[float, float]:
    cfg = ctl.config
    lo, hi = (float(v) for v in rng)
    if not (cfg.volume_min_ml <= lo < hi <= cfg.volume_max_ml):
        raise _config_error(
            name,
            f"must be (low, high) with {cfg.volume_min_ml} <= low < high <= "
            f"{cfg.volume_max_ml} ml; got {rng}",
        )
    return lo, hi


def _run(ctl: Controller, seconds: float) -> None:
    """run_for, then raise if the loop latched a fault (nothing after it would mean anything)."""
    ctl.run_for(seconds)
    fault = ctl.fault
    if fault is not None:
        raise ControllerError(
            f"the loop latched the fault {fault!r} during calibration; the data so far is in "
            "ctl.telemetry(); clear_fault() and check the volume range and loads"
        )


def _tail(tel: np.ndarray, seconds: float) -> np.ndarray:
    """The records of the last ``seconds`` of ``tel``."""
    if len(tel) == 0:
        raise ControllerError("no telemetry recorded")
    return tel[tel["t_s"] >= tel["t_s"][-1] - seconds + 1e-9]


def _free(ctl: Controller) -> None:
    sim = ctl.sim
    if sim is not None:
        sim.release()


def _unload(ctl: Controller, sim: Any, ask: Callable[[str], Any]) -> None:
    if sim is not None:
        sim.release()
    else:
        ask("remove every load from the tip, then press Enter")


def _say(progress: Progress, text: str) -> None:
    if progress is not None:
        progress(text)


def _fmt(values: Any) -> str:
    arr = np.atleast_1d(np.asarray(values, dtype=float))
    return "[" + ", ".join(f"{v:.2f}" for v in arr) + "]"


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
