"""The four procedures (``home``, ``prime``, ``tare``, ``refill``) and ``run_procedures``,
which runs them in order; each ends with the pumps stopped and a report, whatever happened."""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import numpy as np

from ..errors import config_error
from ..serial import SerialPlant
from ._helpers import Progress, _fmt, _positive, _say
from .device import (
    AT_HOME,
    HOME_SWITCH,
    RESERVOIR_VALVE,
    DriveRun,
    device_step,
    drive,
    enabled,
    latest_volume,
)
from .fits import air_from_compliance, fit_washout, line_compliance
from .reports import (
    BringupInterrupted,
    HomeReport,
    PrimeCycle,
    PrimeReport,
    RefillReport,
    TareReport,
    interrupts,
)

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
    "reservoir by hand (plunger back to its mark, no air drawn in), and reopen the stopcock. "
    "The counters stay as they are: they count the liquid in each line, which the closed "
    "stopcock kept."
)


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
    with interrupts(report):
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
        if enabled(plant, RESERVOIR_VALVE):
            runs = _to_switches_line_then_reservoir(plant, flow, timeout_s, report, progress)
        else:
            runs = [drive(plant, -flow, "home", timeout_s, report=report)]
        if not runs[-1].ok:
            report.ok, report.reason = False, runs[-1].reason
            return report
        volumes = np.concatenate([r.volume_ml for r in runs])
        report.travel_ml = volumes[0] - volumes[-1]
    else:
        assert confirm is not None
        if not confirm(MANUAL_HOME):
            report.ok, report.reason = False, "the manual homing was not confirmed"
            return report
    if not device_step(report, "ZERO", plant.zero):
        return report
    report.volume_ml = latest_volume(plant)
    _say(progress, f"  home: counters zeroed ({_fmt(report.volume_ml)} ml)")
    return report


#: Homing through the line goes in slices this long (s), each judged on how far it moved.
HOME_SLICE_S = 0.25
#: A slice in which no counter moved more than this (ml) was blocked: the line gave no more.
HOME_BLOCKED_ML = 2e-3


def _to_switches_line_then_reservoir(
    plant: SerialPlant, flow: float, timeout_s: float, report: HomeReport, progress: Progress
) -> list[Any]:
    """The pumps to their switches on a device with reservoir valves: the drives, in order.

    First through the line, valves closed, as without valves: homing withdraws the line to
    define the counters' origin. But a plunger can be further from its switch than its line
    holds (pushed out through the valve, or by hand): the way back through the line would suck
    the line empty and then pull on it. So once the line gives no more (a slice of
    ``HOME_SLICE_S`` in which no counter moved, not on its switch), the rest of the way draws
    from the reservoir through the open valves, which the counters do not count
    (docs/protocol.md section 6, SET_VALVE), and the valves close again (also after a
    fault). A line that is sucked on
    instead of blocking ends the step at the drive's under_pressure limit, as any fault does."""
    deadline = time.monotonic() + timeout_s
    runs: list[Any] = []
    while True:
        left = deadline - time.monotonic()
        if left <= 0:
            return [*runs, DriveRun.failed("timeout", f"not done within {timeout_s:g} s")]
        run = drive(plant, -flow, "home", min(HOME_SLICE_S, left), report=report)
        runs.append(run)
        if run.end != "timeout":  # done, or a fault, an e-stop, Ctrl-C: it ends here
            return runs
        moved = len(run.volume_ml) > 1 and np.ptp(run.volume_ml, axis=0).max() > HOME_BLOCKED_ML
        if not moved:
            break
    _say(progress, "  home: the line gave all it held; the rest through the reservoir valves")
    all_valves = lambda: plant.set_valve((1 << plant.channels) - 1)  # noqa: E731
    if not device_step(report, "SET_VALVE (open)", all_valves):
        return [*runs, DriveRun.failed("fault", report.reason)]
    try:
        left = deadline - time.monotonic()
        run = drive(plant, -flow, "home", left, report=report) if left > 0 else None
    finally:
        closed = device_step(report, "SET_VALVE (close)", lambda: plant.set_valve(0))
    if run is None or run.end == "timeout":
        return [*runs, DriveRun.failed("timeout", f"not done within {timeout_s:g} s")]
    if run.ok and not closed:
        return [*runs, run, DriveRun.failed("fault", report.reason)]
    return [*runs, run]


# ------------------------------------------------------------------ prime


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
    with interrupts(report):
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
    run = drive(plant, flow, "volume", stroke_timeout_s, lo, report=report)
    if not run.ok:
        report.ok, report.reason, report.stopped = False, run.reason, "aborted"
        return
    calm = 0
    while len(report.cycles) < max_cycles:
        up = drive(plant, flow, "volume", stroke_timeout_s, hi, report=report)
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
        down = drive(plant, flow, "volume", stroke_timeout_s, lo, report=report)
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
    with interrupts(report):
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
        if not device_step(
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
        run = drive(plant, 0.0, "elapsed", total, report=report)
    finally:
        if valve:
            closed = device_step(report, "SET_VALVE (close)", lambda: plant.set_valve(0))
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
    """Top the syringes up. With reservoir valves (RESERVOIR_VALVE): open every valve, draw
    every plunger back at ``flow_ml_s`` (liquid coming from the reservoir while the line and the
    actuator keep theirs), then close the valves (also after a fault). The draw ends on the home
    switches (HOME_SWITCH), which sit where a plunger is drawn fully back, or after
    ``target_ml``, whichever comes first; without switches ``target_ml`` is needed, since
    nothing else tells the host how far the plungers are from full. The volume counters do not
    move: they count the liquid in each line, the host's V (docs/protocol.md, SET_VALVE), so
    the loop runs on after a refill with no homing. Without valves: ``confirm`` the manual step
    (``MANUAL_REFILL``)."""
    flow = _positive(flow_ml_s, "flow_ml_s")
    _positive(timeout_s, "timeout_s")
    if target_ml is not None:
        _positive(target_ml, "target_ml")
        if target_ml / flow > timeout_s:
            # refused before anything moves: cut short by the timeout, the refill would draw
            # less than asked and still say it was done
            raise config_error(
                "target_ml",
                f"{target_ml:g} ml at {flow:g} ml/s takes {target_ml / flow:g} s, more than "
                f"timeout_s ({timeout_s:g} s): raise timeout_s or lower target_ml",
            )
    if not enabled(plant, RESERVOIR_VALVE):
        report = RefillReport(ok=True, method="manual")
        if confirm is None:
            raise config_error("confirm", "is needed: the device has no reservoir valve")
        if not confirm(MANUAL_REFILL):
            report.ok, report.reason = False, "the manual refill was not confirmed"
        return report
    switch = enabled(plant, HOME_SWITCH)
    if target_ml is None and not switch:
        raise config_error(
            "target_ml",
            "is needed without home switches: nothing tells the host how far the plungers are "
            "from full",
        )
    report = RefillReport(ok=True, method="valve")
    with interrupts(report):
        before = latest_volume(plant)
        if not device_step(
            report, "SET_VALVE (open)", lambda: plant.set_valve((1 << plant.channels) - 1)
        ):
            return report
        closed = False
        try:
            if target_ml is None:
                _say(progress, "  refill: drawing the plungers home through the reservoir valves")
                run = drive(plant, -flow, "home", timeout_s, report=report)
            else:
                _say(progress, f"  refill: drawing {target_ml:g} ml through the reservoir valves")
                run = drive(plant, -flow, "elapsed", target_ml / flow, report=report)
        finally:
            closed = device_step(report, "SET_VALVE (close)", lambda: plant.set_valve(0))
    report.drawn_ml = np.full(plant.channels, flow * _drawing_time_s(run))
    report.volume_ml = run.volume_ml[-1] if len(run.volume_ml) else before
    if not run.ok:
        report.ok, report.reason = False, run.reason
    elif not closed:
        report.ok = False
    return report


def _drawing_time_s(run: DriveRun) -> float:
    """How long the pumps drew (s): the drive's span, up to the first sample on the switches.
    The counters cannot say how far a plunger went through its valve, so the refill reports the
    commanded flow times this; the device's own rate makes it exact to a sample period."""
    if len(run.time_s) < 2:
        return 0.0
    home = np.flatnonzero(run.flags & AT_HOME)
    end = run.time_s[home[0]] if len(home) else run.time_s[-1]
    return float(end - run.time_s[0])


# ------------------------------------------------------------------ the whole sequence

#: The order of ``softforce bringup PORT all``: the tare before priming, whose air law needs
#: gauge pressure (the tare's offset is passed on), and the refill last.
STEPS = ("home", "tare", "prime", "refill")


def run_procedures(
    plant: SerialPlant,
    steps: list[str],
    *,
    confirm: Confirm = None,
    progress: Progress = None,
    on_report: Callable[[str, Any], None] | None = None,
) -> dict[str, Any]:
    """Run ``steps`` in order; stop at the first that did not succeed. Returns each finished
    step's report by name (``on_report`` hears of each as it finishes).

    Four procedures on an open ``SerialPlant``, before a ``Controller`` takes it: ``home``
    (define each pump's zero volume), ``prime`` (flush the entrapped air out, and estimate how
    much is left), ``tare`` (each transducer's zero offset, stored in the calibration) and
    ``refill`` (top the syringes up from the reservoir); ``run_procedures`` runs them in order.

    Every procedure is safe in the same way: any fault (a device fault flag, the link lost, a
    device that refuses a command, a timeout) ends it with the pumps stopped (zero flow, then
    STOP) and a report saying what was done and why it stopped; none raises for a fault. Ctrl-C
    inside a procedure stops the pumps the same way and raises ``BringupInterrupted`` (a
    ``KeyboardInterrupt``) carrying the partial report. Each takes ``progress`` (a callback
    given one line per step, as calibration's) and, where a person must act, ``confirm`` (a
    callback given the instruction, returning True to go on)."""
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
