"""Robustness sweeps: one of the paper's experiments on many simulated robots, each drawn with
its own seed (``SimPlant(kind, seed=s, variation=V)``), optionally calibrated first.
"""

from __future__ import annotations

import multiprocessing
import os
import signal
import threading
import time
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import ProcessPoolExecutor, as_completed
from contextlib import contextmanager, nullcontext
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from . import __version__
from .calibration.procedures import calibrate as run_calibration
from .config import ControllerConfig
from .controller import Controller
from .errors import ConfigError, ControllerError, config_error
from .experiments.paper import (
    EXPERIMENTS,
    PAPER_QUASI_STATIC_N,
    PAPER_SEE,
    PAPER_STATIC_N,
    PAPER_TABLE_I_MEAN,
    PAPER_TABLE_II,
    PAPER_TABLE_II_MEAN,
    paper_mean,
)
from .experiments.protocols import (
    FaultStop,
    cells_mean,
    check_count,
    check_step_timing,
    flatten_steps,
    quasi_static_sensing,
    repeatability,
    see_tables,
    sfa_table,
    static_sensing,
    step_cells,
)
from .experiments.tables import with_unit
from .plant import SimPlant

STEP_EXPERIMENTS = ("sfa-steps", "see-steps")
INFLATIONS_PCT = (50, 60, 70, 80)  # the step tables' rows (the protocols' defaults)
TIMING_KEYS = ("wall_s",)  # the record fields that are not a function of the arguments


@dataclass(frozen=True)
class Headline:
    """One number a record carries for its robot: ``key`` in ``record["headlines"]``, a
    ``label``, its ``unit`` ("" for a count), the ``quantity`` it is (for a plot's axis), and
    the paper's figure for it where the paper has one. Larger is worse."""

    key: str
    label: str
    unit: str
    quantity: str
    paper: float | None = None


STEP_ERROR = "mean over its steps of |f_true - f_d|"
FAULTS = Headline("fault_count", "faults latched", "", "faults latched per robot", 0.0)


def headlines(experiment: str) -> list[Headline]:
    """The headlines of ``experiment``'s records, in the order they are printed."""
    if experiment in STEP_EXPERIMENTS:
        if experiment == "sfa-steps":
            overall = PAPER_TABLE_II_MEAN[0]
            groups = [(f"{p}pct", f"at {p} % inflation", PAPER_TABLE_II[p]) for p in INFLATIONS_PCT]
        else:
            overall = paper_mean(row for table in PAPER_SEE.values() for row in table.values())
            groups = [(axis, f"in {axis}", PAPER_SEE[axis]) for axis in "xyz"]
        return [
            Headline("mean_error_n", "step error, unfaulted steps", "N", STEP_ERROR, overall),
            *(
                Headline(
                    f"mean_error_{key}_n",
                    f"step error {where}",
                    "N",
                    f"{STEP_ERROR} {where}",
                    paper_mean(rows.values() if experiment == "see-steps" else [rows]),
                )
                for key, where, rows in groups
            ),
            FAULTS,
        ]
    if experiment == "repeatability":
        sigma_x, sigma_p = PAPER_TABLE_I_MEAN
        return [
            Headline(
                "mean_sigma_p_kpa", "sigma(P)", "kPa", "mean over levels of sigma(P)", sigma_p
            ),
            Headline("mean_sigma_x_mm", "sigma(x)", "mm", "mean over levels of sigma(x)", sigma_x),
            FAULTS,
        ]
    if experiment in ("static", "quasi-static"):
        mean, std = (PAPER_STATIC_N if experiment == "static" else PAPER_QUASI_STATIC_N)["all"]
        what = "loads" if experiment == "static" else "poses"
        return [
            Headline(
                "mean_error_n", "sensing error", "N", f"mean over {what} of |f_est - f_true|", mean
            ),
            Headline(
                "std_error_n",
                "sensing error spread",
                "N",
                f"std over {what} of |f_est - f_true|",
                std,
            ),
            FAULTS,
        ]
    raise _unknown(experiment)


def check_options(experiment: str, *, hold_s: float | None, points: int | None) -> None:
    """The knobs of ``run_one``, checked before any robot is built: ``hold_s`` (seconds each
    force step is held) for the step experiments, ``points`` (visits of repeatability, poses of
    quasi-static) for those two. ``ConfigError`` names the knob."""
    if experiment not in EXPERIMENTS:
        raise _unknown(experiment)
    if hold_s is not None:
        if experiment not in STEP_EXPERIMENTS:
            raise config_error("hold_s", "applies to the step experiments (sfa-steps, see-steps)")
        check_step_timing(hold_s=hold_s)
    if points is not None:
        if experiment == "repeatability":
            check_count("points", points, 16, "two visits per volume level, 8 levels")
        elif experiment == "quasi-static":
            check_count("points", points, 1, "poses to visit")
        else:
            raise config_error(
                "points", "applies to repeatability (visits) and quasi-static (poses)"
            )


# ------------------------------------------------------------------------ one robot


def run_one(
    experiment: str,
    seed: int,
    *,
    variation: float = 0.0,
    calibrate: bool = False,
    estimator: str = "paper",
    hold_s: float | None = None,
    points: int | None = None,
    allow_faults: bool = False,
    model: str | None = None,
) -> dict[str, Any]:
    """Run ``experiment`` (a name of ``EXPERIMENTS``) on the simulated robot
    ``SimPlant(kind, seed=seed, variation=variation)`` of the paper's kind for it, with the
    paper's configuration or, with ``calibrate``, the configuration
    ``calibrate(ctl).apply(cfg)`` fitted on that robot first (the experiment then runs on the
    same robot rebuilt at rest, as a lab would calibrate and later measure).

    Returns the record: ``experiment``, ``robot`` ("sfa" / "see"), ``seed``, ``variation``,
    ``calibrated``, ``options`` (the knobs given), ``headlines`` (``{key: value}`` for each of
    ``headlines(experiment)``; None where nothing unfaulted was measured), ``faults`` (each
    latched fault named: step and fault, or the stage), ``pressure_limited`` (the steps, named
    the same way, whose steady state the controller's pressure guard held: the demand needs a
    pressure in the guard's band below ``pressure_max_kpa`` or beyond it, reached slowly or
    not at all, so the step's error is partly a limit of the robot, not of the estimate; empty
    outside the step experiments), ``error`` (None: kept for the records of
    robots whose run raised, see ``failed``), ``calibration`` (K_V, P_0, D_V, a, H fitted; None
    without ``calibrate``), ``ticks`` and ``simulated_s`` (the virtual time of calibration and
    experiment), ``wall_s`` and ``version``. Every value is a plain int, float, str, list, dict
    or None.

    ``model``: ``python:PATH.py:ClassName`` (``softforce.models``), each robot built from
    that model with its seed instead of the simulator (``variation`` must then be 0: the model
    draws its own); the record's ``model`` names it (None: the simulator).

    A fault does not raise: it is recorded, its step left out (or, in repeatability, static and
    quasi-static, whose later measurements it voids, the headlines left None). A step table
    steps past a fault only where ``softforce.faults.may_step_past`` allows (the limit faults
    only with ``allow_faults``); any other fault ends this robot's table at that step, the
    headlines then from the steps before it. In the main
    thread (a process-pool worker) SIGINT and SIGTERM e-stop the robot and raise
    ``KeyboardInterrupt``; no record is returned for an interrupted robot.

    ``run_one(experiment, seed, ...)`` is the unit of work: plain Python, top-level and
    picklable, it builds the robot, calibrates it when asked, runs the experiment and returns a
    plain record (a dict of numbers and strings: the headlines, the seed, the faults). Any
    engine can map it over seeds; two are here, both existing engines: ``run_local`` (a
    ``ProcessPoolExecutor``) and ``run_dask`` (a ``dask.distributed.Client``, an optional extra:
    ``pip install ".[sweep]"``). Both return ``Runs``, which gives each record as its robot
    finishes; ``Sweep`` gathers them and ``summarise`` gives the distribution of each headline
    (mean, median, p95, worst and its seed).
    """
    check_options(experiment, hold_s=hold_s, points=points)
    spec = _model(model, variation)
    seed = int(seed)
    start = time.perf_counter()
    kind = EXPERIMENTS[experiment][0]
    cfg = ControllerConfig.paper(kind)
    options = {k: v for k, v in (("hold_s", hold_s), ("points", points)) if v is not None}
    record: dict[str, Any] = {
        "experiment": experiment,
        "robot": kind,
        "seed": seed,
        "variation": float(variation),
        "calibrated": bool(calibrate),
        "estimator": estimator,
        "options": options,
        "headlines": {h.key: None for h in headlines(experiment)},
        "faults": [],
        "pressure_limited": [],
        "error": None,
        "calibration": None,
        "ticks": 0,
        "simulated_s": 0.0,
        "model": model,
    }
    if calibrate:
        cfg = _calibrate(record, cfg, kind, seed, variation, spec)
    cfg.estimator = estimator  # checked with the rest when the controller starts
    if not record["faults"]:
        with _robot(record, cfg, kind, seed, variation, spec) as ctl:
            _measure(record, experiment, ctl, seed, hold_s, points, allow_faults)
    record["headlines"][FAULTS.key] = len(record["faults"])
    record["wall_s"] = time.perf_counter() - start
    record["version"] = __version__
    return record


def failed(experiment: str, seed: int, error: BaseException, **options: Any) -> dict[str, Any]:
    """The record of a robot whose ``run_one`` raised (a bug, a lost worker): every headline
    None, ``error`` the exception's type and message."""
    return {
        "experiment": experiment,
        "robot": EXPERIMENTS[experiment][0] if experiment in EXPERIMENTS else None,
        "seed": int(seed),
        "variation": float(options.get("variation", 0.0)),
        "calibrated": bool(options.get("calibrate", False)),
        "estimator": str(options.get("estimator", "paper")),
        "options": {k: options[k] for k in ("hold_s", "points") if options.get(k) is not None},
        "headlines": {h.key: None for h in headlines(experiment)},
        "faults": [],
        "pressure_limited": [],
        "error": f"{type(error).__name__}: {error}",
        "calibration": None,
        "ticks": 0,
        "simulated_s": 0.0,
        "model": options.get("model"),
        "wall_s": 0.0,
        "version": __version__,
    }


def comparable(record: dict[str, Any]) -> dict[str, Any]:
    """``record`` without its timing (``TIMING_KEYS``): what two engines must agree on.

    Every field of a record except ``wall_s`` is a function of ``run_one``'s arguments (the
    virtual clock is deterministic for a seed), so records from different engines compare equal
    once ``comparable`` has dropped it."""
    return {k: v for k, v in record.items() if k not in TIMING_KEYS}


def _model(model: str | None, variation: float) -> Any:
    """The ``ModelSpec`` of ``model`` (None: the simulator), its class loaded once per
    process; a ``ConfigError`` for a variation, which only the simulator draws."""
    if model is None:
        return None
    from .models import parse

    if variation != 0.0:
        raise config_error(
            "variation", "draws the built-in simulator; a Python model draws its own: give 0"
        )
    return parse(model)


@contextmanager
def _robot(
    record: dict[str, Any],
    cfg: ControllerConfig,
    kind: str,
    seed: int,
    variation: float,
    spec: Any = None,
) -> Iterator[Controller]:
    """A controller on a fresh robot; its ticks and virtual time are added to ``record``.
    In the main thread, SIGINT and SIGTERM e-stop it (``estop_on_signals``); elsewhere (a Dask
    worker's thread) signals are the worker's own business."""
    from .signals import estop_on_signals

    plant = spec.build(seed) if spec is not None else SimPlant(kind, seed=seed, variation=variation)
    with Controller(cfg, plant) as ctl:
        main = threading.current_thread() is threading.main_thread()
        with estop_on_signals(ctl, sigterm_as_interrupt=True) if main else nullcontext():
            yield ctl
        stats = ctl.stats()
    record["ticks"] += int(stats["ticks"])
    record["simulated_s"] += float(stats["elapsed_s"])


def _calibrate(
    record: dict[str, Any],
    cfg: ControllerConfig,
    kind: str,
    seed: int,
    variation: float,
    spec: Any = None,
) -> ControllerConfig:
    """The paper's ``cfg`` with the calibration fitted on this robot; a fault or a fit that is
    not a valid configuration is recorded as a calibration fault (and ``cfg`` returned)."""
    name = (
        f"PythonPlant({spec.text}, seed={seed})"
        if spec is not None
        else f"SimPlant.{kind}(seed={seed}, variation={variation:g})"
    )
    with _robot(record, cfg, kind, seed, variation, spec) as ctl:
        try:
            cal = run_calibration(ctl, plant=name, seed=seed)
        except ControllerError as e:
            record["faults"].append(f"calibration: {ctl.fault or e}")
            return cfg
        except ConfigError as e:  # stage 5 applies the tables fitted so far, and checks them
            record["faults"].append(f"calibration: the fit is not a valid configuration: {e}")
            return cfg
    try:
        calibrated = cal.apply(cfg)
    except ConfigError as e:
        record["faults"].append(f"calibration: the fit is not a valid configuration: {e}")
        return cfg
    fitted = cal.to_dict()
    record["calibration"] = {k: fitted[k] for k in ("k_v", "p0", "d_v", "a", "h")}
    return calibrated


def _measure(
    record: dict[str, Any],
    experiment: str,
    ctl: Controller,
    seed: int,
    hold_s: float | None,
    points: int | None,
    allow_faults: bool = False,
) -> None:
    """Run the experiment and fill in ``record``'s headlines and faults."""
    out = record["headlines"]
    if experiment in STEP_EXPERIMENTS:
        table = sfa_table if experiment == "sfa-steps" else see_tables
        try:
            steps = table(ctl, allow_faults=allow_faults, **_given(hold_s=hold_s))
        except FaultStop as stop:  # the faulted step is in the partial table, and counted
            steps = stop.partial
        cells = step_cells([flatten_steps(steps)])
        record["faults"] += [
            f"{c.inflation_pct:g} % {c.axis} {c.demand_n:g} N: {fault}"
            for c in cells
            for fault in c.faults
        ]
        record["pressure_limited"] = [
            f"{c.inflation_pct:g} % {c.axis} {c.demand_n:g} N"
            for c in cells
            if any(t.held_by_pressure_guard() for t in c.ok)
        ]
        out["mean_error_n"] = cells_mean(cells)
        if experiment == "sfa-steps":
            for p in INFLATIONS_PCT:
                out[f"mean_error_{p}pct_n"] = cells_mean(c for c in cells if c.inflation_pct == p)
        else:
            for axis in "xyz":
                out[f"mean_error_{axis}_n"] = cells_mean(c for c in cells if c.axis == axis)
        return
    if experiment == "repeatability":
        rep = repeatability(ctl, seed=seed, **_given(visits=points))
        values = {
            "mean_sigma_p_kpa": rep.sigma_p_kpa[np.isfinite(rep.sigma_p_kpa)],
            "mean_sigma_x_mm": rep.sigma_x_mm[np.isfinite(rep.sigma_x_mm)],
        }
        measured = {k: float(v.mean()) if v.size else None for k, v in values.items()}
    else:
        if experiment == "static":
            sensing = static_sensing(ctl)
        else:
            sensing = quasi_static_sensing(ctl, seed=seed, **_given(poses=points))
        err = sensing.error_n
        measured = {
            "mean_error_n": float(err.mean()) if err.size else None,
            "std_error_n": float(err.std()) if err.size else None,
        }
    if ctl.fault is not None:  # the measurements after it are not valid: none is kept
        record["faults"].append(f"{experiment}: {ctl.fault}")
    else:
        out.update(measured)


def _given(**kw: Any) -> dict[str, Any]:
    return {k: v for k, v in kw.items() if v is not None}


# --------------------------------------------------------------------------- engines


def default_workers() -> int:
    """The cores this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


class Runs:
    """Robots submitted to an engine (``run_local``, ``run_dask``). Iterate for each record
    as its robot finishes (a robot whose run raised gives ``failed``'s record); ``stop()``
    cancels the robots not started and returns the records of those that finished meanwhile
    and were not yet given. A context manager: leaving it stops."""

    def __init__(
        self,
        experiment: str,
        futures: dict[Any, int],
        options: dict[str, Any],
        completed: Callable[[list[Any]], Iterable[Any]],
        shutdown: Callable[[], None],
    ) -> None:
        self.experiment, self.options = experiment, options
        self._seed_of, self._completed, self._shutdown = futures, completed, shutdown
        self._given: set[Any] = set()
        self._stopped = False

    def __iter__(self) -> Iterator[dict[str, Any]]:
        for future in self._completed(list(self._seed_of)):
            self._given.add(future)
            yield self._record(future)

    def stop(self) -> list[dict[str, Any]]:
        if self._stopped:
            return []
        self._stopped = True
        self._shutdown()
        late = []
        for future in self._seed_of:
            if future in self._given or not future.done() or future.cancelled():
                continue
            try:
                future.result()
            except KeyboardInterrupt:  # the robot was e-stopped by the same Ctrl-C: not done
                continue
            except Exception:
                pass
            self._given.add(future)
            late.append(self._record(future))
        return late

    def __enter__(self) -> Runs:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def _record(self, future: Any) -> dict[str, Any]:
        try:
            return future.result()
        except (Exception, KeyboardInterrupt) as e:  # KeyboardInterrupt: a worker's own
            return failed(self.experiment, self._seed_of[future], e, **self.options)


def run_local(
    experiment: str, seeds: Iterable[int], *, workers: int | None = None, **options: Any
) -> Runs:
    """``run_one(experiment, seed, **options)`` for every seed on a local
    ``ProcessPoolExecutor`` of ``workers`` processes (default: the cores).

    The workers are forked from a fork server (``_start_method``), not from this process.
    Idle workers ignore SIGINT, so Ctrl-C in a terminal (sent to every process of the group)
    reaches only the robots that are running, which e-stop; ``stop()`` cancels the robots not
    started and waits for the running ones (at most one robot's run each)."""
    options = _for_workers(options)
    pool = ProcessPoolExecutor(
        max_workers=workers or default_workers(),
        mp_context=_start_method(),
        initializer=_worker_init,
    )
    futures = {pool.submit(run_one, experiment, int(s), **options): int(s) for s in seeds}
    return Runs(
        experiment,
        futures,
        options,
        as_completed,
        lambda: pool.shutdown(wait=True, cancel_futures=True),
    )


def run_dask(client: Any, experiment: str, seeds: Iterable[int], **options: Any) -> Runs:
    """``run_one(experiment, seed, **options)`` for every seed as tasks on the Dask cluster
    of ``client`` (a ``dask.distributed.Client``; its workers need softforce installed, and
    a ``model``'s file at the absolute path it has here: a relative one is resolved here).
    ``stop()`` cancels the tasks not finished (a robot already running finishes on its worker,
    and its result is dropped: a worker thread takes no signal)."""
    from distributed import as_completed as dask_completed

    seeds = [int(s) for s in seeds]
    options = _for_workers(options)
    futures = client.map(run_one, [experiment] * len(seeds), seeds, pure=False, **options)
    return Runs(
        experiment,
        dict(zip(futures, seeds, strict=True)),
        options,
        dask_completed,
        lambda: client.cancel([f for f in futures if not f.done()]),
    )


def _for_workers(options: dict[str, Any]) -> dict[str, Any]:
    """``options`` with the ``model``'s path made absolute in this process: a worker may run
    in another directory (a Dask cluster's always may), where a relative path names no file
    or another one. The records then name the file by its absolute path."""
    if options.get("model") is None:
        return options
    from .models import absolute

    return {**options, "model": absolute(options["model"])}


def _start_method() -> multiprocessing.context.BaseContext:
    """Workers that inherit nothing of this process: a forked copy of a process that holds a
    Controller holds its loop thread's handle without the thread, and stopping it there fails.
    A fork server (started once per process, with softforce imported) forks clean workers
    fast; spawn where there is none."""
    if "forkserver" not in multiprocessing.get_all_start_methods():
        return multiprocessing.get_context("spawn")
    ctx = multiprocessing.get_context("forkserver")
    ctx.set_forkserver_preload(["softforce.sweep"])
    return ctx


def _worker_init() -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # run_one's e-stop handler replaces it


# --------------------------------------------------------------------------- results


@dataclass
class Sweep:
    """The records of a sweep (sorted by seed) and how it ran: the ``seeds`` asked for, the
    robots' ``variation``, whether each was ``calibrated``, ``engine`` (a description),
    ``wall_s``, and the interrupt that ended it early (None when it finished)."""

    experiment: str
    seeds: list[int]
    records: list[dict[str, Any]]
    variation: float = 0.0
    calibrated: bool = False
    engine: str = ""
    wall_s: float = 0.0
    interrupted: KeyboardInterrupt | None = None
    headlines: list[Headline] = field(init=False)

    def __post_init__(self) -> None:
        self.records = sorted(self.records, key=lambda r: r["seed"])
        self.headlines = headlines(self.experiment)

    @property
    def missing(self) -> list[int]:
        """Seeds with no record (cancelled by an interrupt)."""
        done = {r["seed"] for r in self.records}
        return [s for s in self.seeds if s not in done]

    @property
    def faults(self) -> list[str]:
        """Every latched fault, named with its robot's seed."""
        return [f"seed {r['seed']}: {f}" for r in self.records for f in r["faults"]]

    @property
    def pressure_limited(self) -> list[str]:
        """Every step the pressure guard held (``run_one``'s ``pressure_limited``), named with
        its robot's seed."""
        return [
            f"seed {r['seed']}: {s}" for r in self.records for s in r.get("pressure_limited", [])
        ]

    @property
    def errors(self) -> list[str]:
        """The robots whose run raised, with the error."""
        return [f"seed {r['seed']}: {r['error']}" for r in self.records if r["error"]]

    def summary(self) -> dict[str, dict[str, Any]]:
        return summarise(self.records, self.headlines)


def summarise(records: list[dict[str, Any]], heads: list[Headline]) -> dict[str, dict[str, Any]]:
    """For each headline: over the robots that have a value, ``robots`` (how many), ``mean``,
    ``median``, ``p95`` (linear interpolation), ``worst`` (the largest) and ``worst_seed`` (the
    lowest seed of those), and ``paper``; the statistics are None when no robot has one."""
    out = {}
    for h in heads:
        pairs = [(r["seed"], r["headlines"][h.key]) for r in records]
        pairs = sorted((s, float(v)) for s, v in pairs if v is not None)
        stats: dict[str, Any] = {"robots": len(pairs), "unit": h.unit, "paper": h.paper}
        if pairs:
            values = np.array([v for _, v in pairs])
            worst = int(np.argmax(values))
            stats.update(
                mean=float(values.mean()),
                median=float(np.median(values)),
                p95=float(np.percentile(values, 95)),
                worst=float(values[worst]),
                worst_seed=pairs[worst][0],
            )
        else:
            stats.update(mean=None, median=None, p95=None, worst=None, worst_seed=None)
        out[h.key] = stats
    return out


def format_summary(sweep: Sweep) -> str:
    """The distribution of each headline over the robots, the paper's figure beside it."""
    summary = sweep.summary()
    width = max(len(with_unit(h.label, h.unit)) for h in sweep.headlines)
    lines = [
        f"{'headline':<{width}}  robots    mean  median     p95   worst  worst seed   paper",
    ]
    for h in sweep.headlines:
        s = summary[h.key]
        name = with_unit(h.label, h.unit)
        paper = "" if h.paper is None else f"{h.paper:7.2f}"
        if s["mean"] is None:
            lines.append(f"{name:<{width}}  {s['robots']:6d}  {'(no value)':>38}  {paper}")
            continue
        lines.append(
            f"{name:<{width}}  {s['robots']:6d}  {s['mean']:6.2f}  {s['median']:6.2f}  "
            f"{s['p95']:6.2f}  {s['worst']:6.2f}  {s['worst_seed']:>10}  {paper}"
        )
    lines.append(
        "over the robots with a value (a robot's step means leave out its faulted steps); "
        "worst: the largest; paper: its figure (for a step table, its mean over every cell)"
    )
    return "\n".join(lines)


def _unknown(experiment: str) -> ConfigError:
    return config_error(
        "experiment", f"must be one of {', '.join(EXPERIMENTS)}; got {experiment!r}"
    )
