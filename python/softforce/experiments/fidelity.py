"""How close the simulated robot comes to the paper's: every headline of the paper's
experiments, run with the paper's configuration and procedures, beside the paper's figure.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..config import ControllerConfig
from ..controller import Controller
from ..plant import SimPlant
from .paper import (
    PAPER_QUASI_STATIC_N,
    PAPER_SEE,
    PAPER_STATIC_N,
    PAPER_TABLE_I_MEAN,
    PAPER_TABLE_II,
    paper_mean,
)
from .protocols import (
    StepCell,
    cells_mean,
    flatten_steps,
    quasi_static_sensing,
    repeatability,
    see_tables,
    sfa_table,
    static_sensing,
    step_cells,
)

BAND = (0.67, 1.5)  # ours / paper, for every headline the paper gives a figure for
INFLATIONS_PCT = (50, 60, 70, 80)
# The paper's SEE K_V (its estimate: the configuration's matrix) and transmission.
TRANSMISSION_KPA_N = (48.5, 3.25)  # above 2.5 ml: mean +/- spread over the inflations
TRANSMISSION_LOW_VOLUME_ML = 1.0  # at least 20 % off the plateau here ("highly nonlinear")
TRANSMISSION_LOW_MIN_OFF = 0.20
K_V_TOLERANCE = 0.10  # each diagonal entry, and the matrix's relative norm


@dataclass(frozen=True)
class Target:
    """One headline: ``ours`` against ``paper`` (None where the target is a rule, not a figure),
    held to ``rule``; ``ok`` says whether it holds."""

    name: str
    unit: str
    ours: float
    paper: float | None
    rule: str
    ok: bool

    @property
    def ratio(self) -> float | None:
        if self.paper is None or self.paper == 0:
            return None
        return self.ours / self.paper


def within_band(name: str, unit: str, ours: float | None, paper: float) -> Target:
    """``ours`` within ``BAND`` of the paper's figure."""
    lo, hi = BAND
    value = math.nan if ours is None else float(ours)
    ok = math.isfinite(value) and lo * paper <= value <= hi * paper
    return Target(name, unit, value, paper, f"within {lo:g}x..{hi:g}x of the paper", ok)


def _controller(kind: str, seed: int, variation: float, overrides: dict[str, Any]) -> Controller:
    plant = SimPlant(kind, seed=seed, variation=variation, **overrides)
    return Controller(ControllerConfig.paper(kind), plant)


def measure(
    seed: int = 1,
    variation: float = 0.0,
    *,
    sfa_overrides: dict[str, Any] | None = None,
    see_overrides: dict[str, Any] | None = None,
    visits: int = 500,
    poses: int = 100,
    progress: Callable[[str], None] | None = None,
) -> list[Target]:
    """Every fidelity target on the SFA and SEE drawn with ``seed`` and ``variation``.

    ``measure(seed, variation)`` runs them all on one pair of robots (an SFA and an SEE drawn
    with ``seed`` and ``variation``) and returns one ``Target`` per headline: ours, the paper's,
    and the property it is held to (within ``BAND`` of the paper's figure, or a stated rule). It
    is the fidelity check of the simulated robot: a sim much kinder than the paper's robot would
    make every accuracy figure measured on it unfalsifiable."""
    sfa_o, see_o = dict(sfa_overrides or {}), dict(see_overrides or {})
    say = progress or (lambda _line: None)
    out: list[Target] = []

    say("fidelity: the robots' own linear model")
    out += _linear_targets(SimPlant("sfa", seed, variation, **sfa_o), "SFA", np.array([[44.0]]))
    see_paper_kv = np.asarray(ControllerConfig.paper("see").k_v, dtype=float)
    out += _linear_targets(SimPlant("see", seed, variation, **see_o), "SEE", see_paper_kv)

    say("fidelity: Table I")
    with _controller("sfa", seed, variation, sfa_o) as ctl:
        rep = repeatability(ctl, visits=visits, seed=seed)
    sigma_x, sigma_p = PAPER_TABLE_I_MEAN
    out.append(within_band("Table I sigma(x) mean", "mm", np.nanmean(rep.sigma_x_mm), sigma_x))
    out.append(within_band("Table I sigma(P) mean", "kPa", np.nanmean(rep.sigma_p_kpa), sigma_p))

    say("fidelity: static and quasi-static sensing")
    for kind_name, fn, paper in (
        ("static", static_sensing, PAPER_STATIC_N),
        ("quasi-static", quasi_static_sensing, PAPER_QUASI_STATIC_N),
    ):
        with _controller("sfa", seed, variation, sfa_o) as ctl:
            kw: dict[str, Any] = (
                {"seed": seed, "poses": poses} if kind_name == "quasi-static" else {}
            )
            sensing = fn(ctl, **kw)
        by_load = sensing.by("load_n")
        err = sensing.error_n
        out.append(within_band(f"{kind_name} sensing overall", "N", err.mean(), paper["all"][0]))
        for load, (mean, _std) in ((k, v) for k, v in paper.items() if k != "all"):
            ours = by_load.get(float(load), (None,))[0]
            out.append(within_band(f"{kind_name} sensing at {load:g} N", "N", ours, mean))

    say("fidelity: Table II")
    with _controller("sfa", seed, variation, sfa_o) as ctl:
        sfa_cells = step_cells([flatten_steps(sfa_table(ctl))])
    say("fidelity: Tables III-V")
    with _controller("see", seed, variation, see_o) as ctl:
        see_cells = step_cells([flatten_steps(see_tables(ctl))])

    for pct in INFLATIONS_PCT:
        ours = cells_mean([c for c in sfa_cells if c.inflation_pct == pct])
        out.append(
            within_band(f"Table II mean at {pct} %", "N", ours, paper_mean([PAPER_TABLE_II[pct]]))
        )
    for axis, table in (("x", "III"), ("y", "IV"), ("z", "V")):
        for pct in INFLATIONS_PCT:
            cells = [c for c in see_cells if c.axis == axis and c.inflation_pct == pct]
            paper = paper_mean([PAPER_SEE[axis][pct]])
            out.append(
                within_band(f"Table {table} {axis} mean at {pct} %", "N", cells_mean(cells), paper)
            )
        out.append(_growth_target(axis, table, see_cells))

    faults = [
        f"{c.inflation_pct:g} % {c.axis} {c.demand_n:g} N: {f}"
        for c in sfa_cells + see_cells
        for f in c.faults
    ]
    out.append(
        Target(
            "Tables II-V steps without a fault",
            "",
            float(len(faults)),
            0.0,
            "no step latches a fault" + (f" (latched: {'; '.join(faults)})" if faults else ""),
            not faults,
        )
    )
    return out


def target_names() -> list[str]:
    """The names ``measure`` gives its targets, in its order, without measuring: they follow
    from the experiments and the paper's tables alone (``tests/test_sim_fidelity.py`` checks
    they are ``measure``'s), so a test run can list them at no cost."""
    names = []
    for robot in ("SFA", "SEE"):
        names += [
            f"{robot} transmission mean above 2.5 ml",
            f"{robot} transmission spread above 2.5 ml",
            f"{robot} transmission off its plateau at {TRANSMISSION_LOW_VOLUME_ML:g} ml",
            f"{robot} K_V at 60 % against the paper's",
        ]
    names += ["Table I sigma(x) mean", "Table I sigma(P) mean"]
    for kind_name, paper in (("static", PAPER_STATIC_N), ("quasi-static", PAPER_QUASI_STATIC_N)):
        names.append(f"{kind_name} sensing overall")
        names += [f"{kind_name} sensing at {load:g} N" for load in paper if load != "all"]
    names += [f"Table II mean at {pct} %" for pct in INFLATIONS_PCT]
    for axis, table in (("x", "III"), ("y", "IV"), ("z", "V")):
        names += [f"Table {table} {axis} mean at {pct} %" for pct in INFLATIONS_PCT]
        names.append(_growth_name(axis, table))
    names.append("Tables II-V steps without a fault")
    return names


def _growth_name(axis: str, table: str) -> str:
    big = max(abs(d) for d in PAPER_SEE[axis][60])
    return f"Table {table} {axis} error growth, |f_d| {big:g} N over 0 N"


def _linear_targets(plant: SimPlant, robot: str, paper_kv: np.ndarray) -> list[Target]:
    """The transmission over inflation and K_V at 60 % from the plant's own physics."""
    out = []
    n = plant.channels
    volumes = np.linspace(2.5, 5.0, 6)
    inv_a = np.array(
        [1.0 / np.asarray(plant.linearised([v] * n)["a_per_actuator"]) for v in volumes]
    )
    mean, spread = TRANSMISSION_KPA_N
    ours_mean = float(inv_a.mean())
    out.append(within_band(f"{robot} transmission mean above 2.5 ml", "kPa/N", ours_mean, mean))
    ours_spread = float(np.max(np.abs(inv_a - mean)))
    out.append(
        Target(
            f"{robot} transmission spread above 2.5 ml",
            "kPa/N",
            ours_spread,
            spread,
            f"every inflation >= 2.5 ml within {mean:g} +/- {1.5 * spread:g} kPa/N, some beyond "
            f"+/- {0.5 * spread:g} (the paper's +/- {spread:g} is a real spread)",
            0.5 * spread <= ours_spread <= 1.5 * spread,
        )
    )
    low = 1.0 / np.asarray(plant.linearised([TRANSMISSION_LOW_VOLUME_ML] * n)["a_per_actuator"])
    plateau = inv_a[-1]
    off = float(np.min(np.abs(low - plateau) / plateau))
    out.append(
        Target(
            f"{robot} transmission off its plateau at {TRANSMISSION_LOW_VOLUME_ML:g} ml",
            "fraction",
            off,
            None,
            f">= {TRANSMISSION_LOW_MIN_OFF:g} off the value at 5 ml (highly nonlinear below 2.5)",
            off >= TRANSMISSION_LOW_MIN_OFF,
        )
    )
    k_v = np.asarray(plant.linearised()["k_v"], dtype=float)
    diag = np.abs(np.diag(k_v) / np.diag(paper_kv) - 1.0)
    rel = float(np.linalg.norm(k_v - paper_kv) / np.linalg.norm(paper_kv))
    worst = float(max(diag.max(), rel))
    out.append(
        Target(
            f"{robot} K_V at 60 % against the paper's",
            "relative",
            worst,
            None,
            f"every diagonal entry and the matrix (relative norm) within {K_V_TOLERANCE:.0%}",
            worst <= K_V_TOLERANCE,
        )
    )
    return out


def _growth_target(axis: str, table: str, cells: list[StepCell]) -> Target:
    """The error at the largest |demand| against the error at zero demand, averaged over the
    inflations, as a ratio beside the paper's ratio for the same axis."""

    def mean_at(demands: set[float]) -> float | None:
        return cells_mean([c for c in cells if c.axis == axis and abs(c.demand_n) in demands])

    paper_rows = PAPER_SEE[axis]
    big = max(abs(d) for d in paper_rows[60])
    paper_ratio = float(
        np.mean([np.mean([r[d] for d in r if abs(d) == big]) for r in paper_rows.values()])
        / np.mean([r[0.0] for r in paper_rows.values()])
    )
    zero, largest = mean_at({0.0}), mean_at({big})
    ours = math.nan if not zero or largest is None else largest / zero
    return Target(
        _growth_name(axis, table),
        "ratio",
        ours,
        paper_ratio,
        f"> 1.5 (the error grows with |demand|; the paper's ratio is {paper_ratio:.1f})",
        math.isfinite(ours) and ours > 1.5,
    )


def format_targets(targets: list[Target]) -> str:
    """The targets as a table: ours, the paper's, ours/paper and whether the rule holds."""
    lines = [f"{'target':52s} {'ours':>8s} {'paper':>8s} {'ratio':>6s}  ok"]
    for t in targets:
        paper = "" if t.paper is None else f"{t.paper:8.3g}"
        ratio = "" if t.ratio is None else f"{t.ratio:6.2f}"
        lines.append(
            f"{t.name:52s} {t.ours:8.3g} {paper:>8s} {ratio:>6s}  {'yes' if t.ok else 'NO'}"
        )
    held = sum(t.ok for t in targets)
    lines.append(f"{held} of {len(targets)} targets hold")
    return "\n".join(lines)


# ``python -m softforce.experiments.fidelity`` prints the table.
if __name__ == "__main__":
    import argparse

    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--variation", type=float, default=0.0)
    args = parser.parse_args()
    print(format_targets(measure(args.seed, args.variation, progress=print)))
