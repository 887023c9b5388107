"""Bring-up: from "plugged in" to "ready to calibrate" on real pumps (docs/bringup.md).

Four procedures on an open ``SerialPlant``, before a ``Controller`` takes it: ``home`` (define
each pump's zero volume), ``prime`` (flush the entrapped air out, and estimate how much is
left), ``tare`` (each transducer's zero offset, stored in the calibration) and ``refill`` (top
the syringes up from the reservoir). The pumps move through ``SerialPlant.drive`` (Rust,
``sfa_core`` ``plant/serial/bringup.rs``): the device's own rate, off the control loop, since
homing must go below the counter's ``volume_min`` and the tare must see the raw reading.

Every procedure is safe in the same way: any fault (a device fault flag, the link lost, a
device that refuses a command, a timeout) ends it with the pumps stopped (zero flow, then STOP)
and a report saying what was done and why it stopped; none raises for a fault. Ctrl-C inside a
procedure stops the pumps the same way and raises ``BringupInterrupted`` (a
``KeyboardInterrupt``) carrying the partial report. Each takes ``progress`` (a callback given
one line per step, as calibration's) and, where a person must act, ``confirm`` (a callback
given the instruction, returning True to go on).
"""

from __future__ import annotations

import datetime
import math
import tomllib
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .errors import config_error
from .serial import SerialPlant
from .signals import Terminated

# Capability bits (docs/protocol.md section 6) and status flags (section 7), revision 2.
HOST_CLOCKED = 0x0001
RESERVOIR_VALVE = 0x0002
HOME_SWITCH = 0x0004
AT_HOME = 0x0020
VALVE_OPEN = 0x0040
#: Absolute pressure of the atmosphere (kPa): the air law's reference.
ATMOSPHERIC_KPA = 101.325

Progress = Callable[[str], None] | None
Confirm = Callable[[str], bool] | None

MANUAL_HOME = (
    "Move every syringe plunger to its home mark (the empty end stop) by hand, with the "
    "pumps' motors off or in manual mode; the counters will be zeroed there."
)
MANUAL_TARE = (
    "Open each pressure transducer to the atmosphere (its bleed screw, or the line "
    "disconnected at the transducer) so that it reads zero gauge pressure."
)
MANUAL_REFILL = (
    "The device has no reservoir valve: close each line's stopcock, fill the syringe from the "
    "reservoir by hand (plunger back to its mark, no air drawn in), reopen the stopcock, and "
    "home again (softforce bringup PORT home) since the plunger moved."
)


class BringupInterrupted(KeyboardInterrupt):
    """Ctrl-C (or, in the CLI, SIGTERM) during a procedure: the pumps were stopped; ``report``
    says what was done; ``exit_status`` is the signal's (130 SIGINT, 143 SIGTERM)."""

    def __init__(self, report: Any, cause: BaseException | None = None) -> None:
        self.why = _why(cause)
        super().__init__(f"{self.why}; the pumps were stopped")
        self.report = report
        self.exit_status = getattr(cause, "exit_status", 130)


def _why(cause: BaseException | None) -> str:
    """What interrupted a procedure, as its report says it."""
    if isinstance(cause, Terminated):
        return f"terminated ({cause.signame})"
    return "interrupted (Ctrl-C)"


def _interrupted(report: Any, cause: BaseException) -> BringupInterrupted:
    """Mark ``report`` aborted by ``cause`` (a KeyboardInterrupt); the exception to raise."""
    stop = BringupInterrupted(report, cause)
    report.ok, report.reason = False, stop.why
    if isinstance(report, PrimeReport):
        report.stopped = "interrupted"
    return stop


# ------------------------------------------------------------------ reports


@dataclass
class HomeReport:
    """``method``: "switch" (driven to the home switches) or "manual" (confirmed by a person).
    ``travel_ml``: how far each counter moved to reach home (switch only). ``volume_ml``: the
    counters after ZERO (0 when it worked)."""

    ok: bool
    method: str
    reason: str = ""
    travel_ml: np.ndarray | None = None
    volume_ml: np.ndarray | None = None

    def lines(self) -> list[str]:
        head = "home: " + ("done" if self.ok else f"ABORTED: {self.reason}")
        out = [head, f"  method: {self.method}"]
        if self.travel_ml is not None:
            out.append(f"  travel to the switches (ml): {_fmt(self.travel_ml)}")
        if self.volume_ml is not None:
            out.append(f"  counters after ZERO (ml): {_fmt(self.volume_ml)}")
        return out


@dataclass
class PrimeCycle:
    """One priming cycle: each channel's line compliance at low pressure (ml/kPa, from the
    inflation stroke's P-V slope), the mean pressure there (kPa) and the air estimate (ml)."""

    compliance_ml_kpa: np.ndarray
    pressure_kpa: np.ndarray
    air_ml: np.ndarray | None = None


@dataclass
class PrimeReport:
    """``cycles``: one entry per cycle done; ``air_ml``: the final estimate per channel (NaN
    before three cycles: the estimate needs them); ``stopped``: "converged", "max_cycles" or
    the reason it aborted."""

    ok: bool
    reason: str = ""
    cycles: list[PrimeCycle] = field(default_factory=list)
    air_ml: np.ndarray | None = None
    dry_compliance_ml_kpa: np.ndarray | None = None
    stopped: str = ""

    def lines(self) -> list[str]:
        head = "prime: " + ("done" if self.ok else f"ABORTED: {self.reason}")
        out = [head, f"  cycles: {len(self.cycles)} ({self.stopped})"]
        for k, c in enumerate(self.cycles):
            air = "" if c.air_ml is None else f"  air {_fmt(c.air_ml, 3)} ml"
            out.append(
                f"  cycle {k + 1}: stiffness {_fmt(1 / c.compliance_ml_kpa, 1)} kPa/ml at "
                f"{_fmt(c.pressure_kpa, 1)} kPa{air}"
            )
        if self.air_ml is not None:
            out.append(f"  entrapped air left (ml): {_fmt(self.air_ml, 3)}")
            if np.any(np.isnan(self.air_ml)):
                out.append(
                    "  (nan: the line did not get stiffer over the cycles, so no air was "
                    "resolved: below the estimate's resolution, or hidden by the actuator's "
                    "own drift)"
                )
        return out


@dataclass
class TareReport:
    """``offset_kpa``: each transducer's reading at zero gauge pressure (what the loop then
    subtracts); ``noise_kpa``: the standard deviation of the readings averaged."""

    ok: bool
    method: str
    reason: str = ""
    offset_kpa: np.ndarray | None = None
    noise_kpa: np.ndarray | None = None
    samples: int = 0

    def lines(self) -> list[str]:
        head = "tare: " + ("done" if self.ok else f"ABORTED: {self.reason}")
        out = [head, f"  method: {self.method}"]
        if self.offset_kpa is not None:
            out.append(
                f"  offset (kPa): {_fmt(self.offset_kpa, 2)} (noise {_fmt(self.noise_kpa, 2)} "
                f"kPa over {self.samples} samples)"
            )
        return out


@dataclass
class RefillReport:
    """``method``: "valve" (drawn through the reservoir valves) or "manual"; ``drawn_ml``: how
    far each counter moved with its valve open."""

    ok: bool
    method: str
    reason: str = ""
    drawn_ml: np.ndarray | None = None
    volume_ml: np.ndarray | None = None

    def lines(self) -> list[str]:
        head = "refill: " + ("done" if self.ok else f"ABORTED: {self.reason}")
        out = [head, f"  method: {self.method}"]
        if self.drawn_ml is not None:
            out.append(f"  drawn from the reservoir (ml): {_fmt(self.drawn_ml)}")
            out.append(f"  counters now (ml): {_fmt(self.volume_ml)}")
        return out


# ------------------------------------------------------------------ helpers


def _fmt(values: Any, digits: int = 3) -> str:
    return " ".join(f"{v:.{digits}f}" for v in np.atleast_1d(np.asarray(values, dtype=float)))


def _say(progress: Progress, line: str) -> None:
    if progress is not None:
        progress(line)


def enabled(plant: SerialPlant, capability: int) -> bool:
    """True when the device enabled ``capability`` for this session."""
    return bool(plant.capabilities()[1] & capability)


def _positive(value: float, name: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not value > 0:
        raise config_error(name, f"must be a number > 0; got {value!r}")
    return float(value)


@dataclass
class _Run:
    """A drive's samples as arrays (k samples x n channels) and how it ended."""

    time_s: np.ndarray
    pressure_kpa: np.ndarray
    volume_ml: np.ndarray
    flags: np.ndarray
    end: str
    reason: str

    @property
    def ok(self) -> bool:
        return self.end == "done"


def _drive(
    plant: SerialPlant,
    flow_ml_s: Any,
    until: str,
    timeout_s: float,
    volume_ml: Any = None,
    report: Any = None,
) -> _Run:
    n = plant.channels
    flows = np.broadcast_to(np.asarray(flow_ml_s, dtype=float), (n,))
    vol = None if volume_ml is None else np.broadcast_to(np.asarray(volume_ml, float), (n,))
    try:
        r = plant.drive(flows.tolist(), until, timeout_s, None if vol is None else vol.tolist())
    except KeyboardInterrupt as stop:  # the drive stopped the pumps before it raised
        if report is None:
            raise
        raise _interrupted(report, stop) from stop
    run = _Run(
        np.asarray(r["time_s"]),
        np.asarray(r["pressure_kpa"]).reshape(-1, n),
        np.asarray(r["volume_ml"]).reshape(-1, n),
        np.asarray(r["device_flags"], dtype=np.int64),
        r["end"],
        r["reason"],
    )
    return run


def _latest_volume(plant: SerialPlant) -> np.ndarray:
    """The counters now: a 0.1 s rest, its last sample."""
    run = _drive(plant, 0.0, "elapsed", 0.1)
    return run.volume_ml[-1] if len(run.volume_ml) else np.full(plant.channels, np.nan)


@contextmanager
def _interrupts(report: Any) -> Iterator[None]:
    """Ctrl-C anywhere in a procedure's body becomes ``BringupInterrupted(report)``: inside a
    drive the pumps were stopped by it; between drives they already were (each ends stopped)."""
    try:
        yield
    except BringupInterrupted:
        raise
    except KeyboardInterrupt as stop:
        raise _interrupted(report, stop) from stop


def _device_step(report: Any, what: str, call: Callable[[], None]) -> bool:
    """A device command (ZERO, SET_VALVE): False with the reason in the report if refused."""
    try:
        call()
    except Exception as e:  # SerialError / ConfigError: the device or the link said no
        report.ok, report.reason = False, f"{what} failed: {e}"
        return False
    return True


# ------------------------------------------------------------------ home


def home(
    plant: SerialPlant,
    *,
    flow_ml_s: float = 0.5,
    timeout_s: float = 30.0,
    confirm: Confirm = None,
    progress: Progress = None,
) -> HomeReport:
    """Define each pump's zero volume. With home switches (HOME_SWITCH): drive every pump
    toward its empty end at ``flow_ml_s`` until all are on their switch (AT_HOME), at most
    ``timeout_s``, then ZERO. Without: ``confirm`` the manual step (``MANUAL_HOME``), then ZERO.
    """
    flow = _positive(flow_ml_s, "flow_ml_s")
    _positive(timeout_s, "timeout_s")
    switch = enabled(plant, HOME_SWITCH)
    if not switch and confirm is None:
        raise config_error(
            "confirm", "is needed: the device has no home switch (a person homes it)"
        )
    report = HomeReport(ok=True, method="switch" if switch else "manual")
    with _interrupts(report):
        return _home(plant, report, flow, timeout_s, confirm, progress)


def _home(
    plant: SerialPlant,
    report: HomeReport,
    flow: float,
    timeout_s: float,
    confirm: Confirm,
    progress: Progress,
) -> HomeReport:
    if report.method == "switch":
        _say(progress, f"  home: emptying at {flow:g} ml/s to the home switches")
        run = _drive(plant, -flow, "home", timeout_s, report=report)
        if not run.ok:
            report.ok, report.reason = False, run.reason
            return report
        report.travel_ml = run.volume_ml[0] - run.volume_ml[-1]
    else:
        assert confirm is not None
        if not confirm(MANUAL_HOME):
            report.ok, report.reason = False, "the manual homing was not confirmed"
            return report
    if not _device_step(report, "ZERO", plant.zero):
        return report
    report.volume_ml = _latest_volume(plant)
    _say(progress, f"  home: counters zeroed ({_fmt(report.volume_ml)} ml)")
    return report


# ------------------------------------------------------------------ prime


def line_compliance(volume_ml: np.ndarray, pressure_kpa: np.ndarray) -> tuple[float, float]:
    """Compliance dV/dP (ml/kPa) of one stroke's samples by a straight-line fit of P on V, and
    their mean pressure (kPa)."""
    slope = np.polyfit(volume_ml, pressure_kpa, 1)[0]
    return 1.0 / slope, float(np.mean(pressure_kpa))


def fit_washout(compliance: np.ndarray) -> tuple[float, float, float]:
    """Fit ``c_k = c_dry + b r^k`` to one channel's compliance per cycle (at least three):
    least squares in (c_dry, b) for each r of a grid over (0, 1); returns (c_dry, b, r).

    The model: each cycle moves the same volume through the line, and a washout removes the
    same fraction of the removable air per volume moved, so the air, and with it the air's
    compliance, falls geometrically; what is left as k grows is the line's and the actuator's
    own (dry) compliance, with the residual air no flushing removes."""
    k = np.arange(len(compliance))
    best: tuple[float, float, float, float] | None = None
    for r in np.linspace(0.02, 0.98, 97):
        x = np.column_stack([np.ones(len(k)), r**k])
        coef, *_ = np.linalg.lstsq(x, compliance, rcond=None)
        err = float(np.sum((x @ coef - compliance) ** 2))
        if best is None or err < best[0]:
            best = (err, float(coef[0]), float(coef[1]), float(r))
    assert best is not None
    return best[1], best[2], best[3]


def air_from_compliance(
    compliance: np.ndarray, dry: np.ndarray, pressure_kpa: np.ndarray
) -> np.ndarray:
    """The air (ml at atmospheric pressure) that explains the compliance above the dry one.

    Isothermal gas in series with the line: ``V_air(P) = V_air0 Patm / (Patm + P)``, whose
    compliance is ``-dV_air/dP = V_air0 Patm / (Patm + P)^2``, so
    ``V_air0 = (c - c_dry) (Patm + P)^2 / Patm`` (P gauge, kPa)."""
    absolute = ATMOSPHERIC_KPA + pressure_kpa
    return (compliance - dry) * absolute**2 / ATMOSPHERIC_KPA


def prime(
    plant: SerialPlant,
    *,
    volume_range_ml: tuple[float, float] = (0.2, 1.0),
    fit_range_ml: tuple[float, float] = (0.3, 0.8),
    flow_ml_s: float = 0.5,
    rel_tol: float = 0.01,
    min_cycles: int = 4,
    max_cycles: int = 10,
    stroke_timeout_s: float = 30.0,
    pressure_offset_kpa: Any = 0.0,
    progress: Progress = None,
) -> PrimeReport:
    """Flush the entrapped air and estimate how much is left, with the tip in free space.

    Each cycle fills every pump from ``volume_range_ml[0]`` to ``[1]`` and back at
    ``flow_ml_s``; the filling stroke's samples within ``fit_range_ml`` give each line's
    compliance at low pressure (``line_compliance``), where air counts most. Air makes the
    line softer; flushing it out makes each cycle stiffer than the last. The air estimate
    (``air_from_compliance``) is the compliance above the dry one, which ``fit_washout`` finds
    from the cycles so far (three or more). Stops when two cycles in a row lowered every
    channel's compliance by less than ``rel_tol`` of it (the estimate stopped falling) after at
    least ``min_cycles``, or after ``max_cycles``. Home first: the volumes are the counter's;
    tare first too and pass its ``pressure_offset_kpa``: the air law needs gauge pressure."""
    lo, hi = (float(v) for v in volume_range_ml)
    fit_lo, fit_hi = (float(v) for v in fit_range_ml)
    if not lo < fit_lo < fit_hi < hi:
        raise config_error(
            "fit_range_ml", f"must lie inside volume_range_ml {volume_range_ml}; got {fit_range_ml}"
        )
    flow = _positive(flow_ml_s, "flow_ml_s")
    _positive(rel_tol, "rel_tol")
    if not (isinstance(min_cycles, int) and isinstance(max_cycles, int)) or not (
        3 <= min_cycles <= max_cycles
    ):
        raise config_error(
            "min_cycles", f"needs 3 <= min_cycles <= max_cycles; got {min_cycles}, {max_cycles}"
        )
    report = PrimeReport(ok=True)
    with _interrupts(report):
        _prime(
            plant,
            report,
            lo,
            hi,
            fit_lo,
            fit_hi,
            flow,
            rel_tol,
            min_cycles,
            max_cycles,
            stroke_timeout_s,
            pressure_offset_kpa,
            progress,
        )
    return report


def _prime(
    plant: SerialPlant,
    report: PrimeReport,
    lo: float,
    hi: float,
    fit_lo: float,
    fit_hi: float,
    flow: float,
    rel_tol: float,
    min_cycles: int,
    max_cycles: int,
    stroke_timeout_s: float,
    pressure_offset_kpa: Any,
    progress: Progress,
) -> None:
    _say(progress, f"  prime: to {lo:g} ml")
    run = _drive(plant, flow, "volume", stroke_timeout_s, lo, report=report)
    if not run.ok:
        report.ok, report.reason, report.stopped = False, run.reason, "aborted"
        return
    calm = 0
    while len(report.cycles) < max_cycles:
        up = _drive(plant, flow, "volume", stroke_timeout_s, hi, report=report)
        if not up.ok:
            report.ok, report.reason, report.stopped = False, up.reason, "aborted"
            break
        comp, pres = [], []
        for i in range(plant.channels):
            v, p = up.volume_ml[:, i], up.pressure_kpa[:, i]
            inside = (v > fit_lo) & (v < fit_hi)
            if inside.sum() < 10:
                report.ok, report.stopped = False, "aborted"
                report.reason = f"channel {i}: too few samples in the fit range ({inside.sum()})"
                break
            offset = float(
                np.broadcast_to(np.asarray(pressure_offset_kpa, float), (plant.channels,))[i]
            )
            c, pm = line_compliance(v[inside], p[inside] - offset)
            comp.append(c)
            pres.append(pm)
        if not report.ok:
            break
        cycle = PrimeCycle(np.array(comp), np.array(pres))
        report.cycles.append(cycle)
        _estimate(report)
        down = _drive(plant, flow, "volume", stroke_timeout_s, lo, report=report)
        if not down.ok:
            report.ok, report.reason, report.stopped = False, down.reason, "aborted"
            break
        air = "" if cycle.air_ml is None else f", air {_fmt(cycle.air_ml)} ml"
        _say(
            progress,
            f"  prime cycle {len(report.cycles)}: stiffness {_fmt(1 / cycle.compliance_ml_kpa, 1)} "
            f"kPa/ml{air}",
        )
        if len(report.cycles) >= 2:
            before = report.cycles[-2].compliance_ml_kpa
            fall = (before - cycle.compliance_ml_kpa) / cycle.compliance_ml_kpa
            calm = calm + 1 if np.all(fall < rel_tol) else 0
        if calm >= 2 and len(report.cycles) >= min_cycles:
            report.stopped = "converged"
            break
    else:
        report.stopped = "max_cycles"
    return report


def _estimate(report: PrimeReport) -> None:
    """Refit the washout over every cycle so far and re-estimate each cycle's air."""
    if len(report.cycles) < 3:
        return
    comp = np.array([c.compliance_ml_kpa for c in report.cycles])  # cycles x channels
    fits = [fit_washout(comp[:, i]) for i in range(comp.shape[1])]
    dry = np.array([f[0] for f in fits])
    # A line that did not get stiffer (b <= 0) shows no air to wash out: either less than the
    # estimate resolves, or the actuator's own compliance drifting (stress relaxation) hides
    # it. Either way no number is honest: NaN, reported as not resolved.
    resolved = np.array([f[1] > 0 for f in fits])
    report.dry_compliance_ml_kpa = dry
    for c in report.cycles:
        air = np.maximum(air_from_compliance(c.compliance_ml_kpa, dry, c.pressure_kpa), 0.0)
        c.air_ml = np.where(resolved, air, np.nan)
    report.air_ml = report.cycles[-1].air_ml


# ------------------------------------------------------------------ tare


def tare(
    plant: SerialPlant,
    *,
    seconds: float = 2.0,
    settle_s: float = 0.5,
    max_noise_kpa: float = 2.0,
    confirm: Confirm = None,
    progress: Progress = None,
) -> TareReport:
    """Each transducer's zero offset, at rest (no flow) and at zero gauge pressure: with
    reservoir valves (RESERVOIR_VALVE) every valve opens so each transducer reads the
    reservoir, open to the atmosphere, and closes after; without, ``confirm`` the manual step
    (``MANUAL_TARE``). The readings of ``seconds`` after ``settle_s`` are averaged; a noise
    above ``max_noise_kpa`` means the line was not at rest, and aborts."""
    total = _positive(seconds, "seconds") + _positive(settle_s, "settle_s")
    _positive(max_noise_kpa, "max_noise_kpa")
    valve = enabled(plant, RESERVOIR_VALVE)
    if not valve and confirm is None:
        raise config_error(
            "confirm", "is needed: the device has no reservoir valve to vent the transducers"
        )
    report = TareReport(ok=True, method="valve" if valve else "manual")
    with _interrupts(report):
        return _tare(plant, report, seconds, total, max_noise_kpa, confirm, progress)


def _tare(
    plant: SerialPlant,
    report: TareReport,
    seconds: float,
    total: float,
    max_noise_kpa: float,
    confirm: Confirm,
    progress: Progress,
) -> TareReport:
    valve = report.method == "valve"
    closed = True
    if valve:
        if not _device_step(
            report, "SET_VALVE (open)", lambda: plant.set_valve((1 << plant.channels) - 1)
        ):
            return report
    else:
        assert confirm is not None
        if not confirm(MANUAL_TARE):
            report.ok, report.reason = False, "the manual venting was not confirmed"
            return report
    try:
        _say(progress, f"  tare: averaging {seconds:g} s at rest")
        run = _drive(plant, 0.0, "elapsed", total, report=report)
    finally:
        if valve:
            closed = _device_step(report, "SET_VALVE (close)", lambda: plant.set_valve(0))
    if valve and not closed:
        return report
    if not run.ok:
        report.ok, report.reason = False, run.reason
        return report
    readings = run.pressure_kpa[run.time_s >= run.time_s[-1] - seconds] if len(run.time_s) else []
    if len(readings) < 10:
        report.ok, report.reason = False, f"only {len(readings)} samples to average"
        return report
    report.offset_kpa = readings.mean(axis=0)
    report.noise_kpa = readings.std(axis=0)
    report.samples = int(len(readings))
    if np.any(report.noise_kpa > max_noise_kpa):
        report.ok = False
        report.reason = (
            f"the readings vary by {_fmt(report.noise_kpa, 2)} kPa (more than "
            f"{max_noise_kpa:g}): the line is not at rest"
        )
    return report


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
        "pressure_offset_kpa = [" + ", ".join(repr(v) for v in values) + "]",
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
    path.write_text(text)
    return path


def read_tare(path: str | Path) -> np.ndarray | None:
    """The ``[tare]`` offsets of a calibration TOML file (None without that section)."""
    with open(path, "rb") as f:
        data = tomllib.load(f)
    tare_section = data.get("tare")
    if tare_section is None:
        return None
    return np.asarray(tare_section["pressure_offset_kpa"], dtype=float)


# ------------------------------------------------------------------ refill


def refill(
    plant: SerialPlant,
    *,
    target_ml: float | None = None,
    flow_ml_s: float = 1.0,
    timeout_s: float = 60.0,
    confirm: Confirm = None,
    progress: Progress = None,
) -> RefillReport:
    """Top the syringes up. With reservoir valves (RESERVOIR_VALVE): open every valve, move
    every pump to ``target_ml`` (the device's volume_max by default) at ``flow_ml_s``, liquid
    going between syringe and reservoir while the line and the actuator keep theirs, then close
    the valves (also after a fault). Without: ``confirm`` the manual step (``MANUAL_REFILL``)."""
    flow = _positive(flow_ml_s, "flow_ml_s")
    _positive(timeout_s, "timeout_s")
    if not enabled(plant, RESERVOIR_VALVE):
        report = RefillReport(ok=True, method="manual")
        if confirm is None:
            raise config_error("confirm", "is needed: the device has no reservoir valve")
        if not confirm(MANUAL_REFILL):
            report.ok, report.reason = False, "the manual refill was not confirmed"
        return report
    hello = plant.hello() or {}
    vmax = hello.get("volume_max_nl", 5_000_000) * 1e-6
    target = vmax if target_ml is None else float(target_ml)
    report = RefillReport(ok=True, method="valve")
    with _interrupts(report):
        if not _device_step(
            report, "SET_VALVE (open)", lambda: plant.set_valve((1 << plant.channels) - 1)
        ):
            return report
        closed = False
        try:
            _say(progress, f"  refill: drawing to {target:g} ml through the reservoir valves")
            run = _drive(plant, flow, "volume", timeout_s, target, report=report)
        finally:
            closed = _device_step(report, "SET_VALVE (close)", lambda: plant.set_valve(0))
    if len(run.volume_ml):
        report.drawn_ml = run.volume_ml[-1] - run.volume_ml[0]
        report.volume_ml = run.volume_ml[-1]
    if not run.ok:
        report.ok, report.reason = False, run.reason
    elif not closed:
        report.ok = False
    return report


# ------------------------------------------------------------------ the whole sequence

#: The order of ``softforce bringup PORT all``: the tare before priming, whose air law needs
#: gauge pressure (the tare's offset is passed on), and the refill last.
STEPS = ("home", "tare", "prime", "refill")


def run_steps(
    plant: SerialPlant,
    steps: list[str],
    *,
    confirm: Confirm = None,
    progress: Progress = None,
    on_report: Callable[[str, Any], None] | None = None,
) -> dict[str, Any]:
    """Run ``steps`` in order; stop at the first that did not succeed. Returns each finished
    step's report by name (``on_report`` hears of each as it finishes)."""
    reports: dict[str, Any] = {}

    def tared() -> Any:
        t = reports.get("tare")
        return 0.0 if t is None or t.offset_kpa is None else t.offset_kpa

    procedures: dict[str, Callable[..., Any]] = {
        "home": lambda: home(plant, confirm=confirm, progress=progress),
        "prime": lambda: prime(plant, pressure_offset_kpa=tared(), progress=progress),
        "tare": lambda: tare(plant, confirm=confirm, progress=progress),
        "refill": lambda: refill(plant, confirm=confirm, progress=progress),
    }
    for name in steps:
        if name not in procedures:
            raise config_error("steps", f"unknown step {name!r}; known: {', '.join(STEPS)}")
        try:
            report = procedures[name]()
        except BringupInterrupted as stop:
            reports[name] = stop.report
            if on_report is not None:
                on_report(name, stop.report)
            stop.reports = reports  # type: ignore[attr-defined]
            raise
        reports[name] = report
        if on_report is not None:
            on_report(name, report)
        if not report.ok:
            break
    return reports
