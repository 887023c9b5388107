"""The paper's experiments run (with few points) and print their tables beside the paper's."""

import sys

import numpy as np
import pytest

import softforce as sf
from softforce import experiments as ex
from softforce.cli import main

SMALL = {
    "repeatability": {"visits": 24, "settle_s": 3.0},
    "static": {"inflations_pct": (50, 80), "loads_n": (2.0, 6.0), "settle_s": 1.5},
    "quasi-static": {"poses": 8, "settle_s": 1.5},
    "sfa-steps": {"inflations_pct": (60,), "demands_n": (2.0, 4.0), "hold_s": 3.0},
    "see-steps": {"inflations_pct": (60,), "hold_s": 3.0},
}
# A figure of the paper that each table must show beside ours.
PAPER_FIGURE = {
    "repeatability": "(2.95)",
    "static": "(0.15 +/- 0.18)",
    "quasi-static": "(0.56 +/- 0.66)",
    "sfa-steps": "(0.36)",
    "see-steps": "(1.02)",
}


def controller(name):
    robot = ex.EXPERIMENTS[name][0]
    cfg = getattr(sf.ControllerConfig, f"{robot}_paper")()
    return sf.Controller(cfg, getattr(sf.SimPlant, robot)(seed=1))


@pytest.mark.parametrize("name", list(ex.EXPERIMENTS))
def test_each_experiment_runs_and_prints_its_table(name):
    with controller(name) as ctl:
        result = ex.run_experiment(name, ctl, **SMALL[name])
        assert ctl.fault is None
    assert PAPER_FIGURE[name] in result.table, result.table
    assert "nan" not in result.table, result.table


def test_repeatability_sigma_p_is_what_the_history_leaves():
    """Table I's protocol, 120 visits (15 per level): sigma(P) within the paper's band
    (0.67x..1.5x of its 2.95 kPa; the 500-visit run is in tests/test_sim_fidelity.py), sigma(x)
    within 0.5x..1.5x of its 0.20 mm (a standard deviation from 15 visits scatters by ~20 %)."""
    with controller("repeatability") as ctl:
        rep = ex.repeatability(ctl, visits=120, seed=2)
    assert rep.visits.sum() == 120 and len(rep.order) == 120
    sigma = np.nanmean(rep.sigma_p_kpa)
    assert 0.67 * 2.95 < sigma < 1.5 * 2.95, f"sigma(P) {sigma:.2f} kPa (paper 2.95)"
    # sigma(x) from the simulated rail potentiometer: the same history, seen in position.
    sigma_x = np.nanmean(rep.sigma_x_mm)
    assert 0.5 * 0.20 < sigma_x < 1.5 * 0.20, f"sigma(x) {sigma_x:.3f} mm (paper 0.20)"
    # Settled extensions grow with volume (about 50 mm per ml at 20 mm^2): a real position.
    by_level = [rep.extension_mm[rep.order == i, 0].mean() for i in range(len(rep.levels_pct))]
    assert np.all(np.diff([x for x in by_level if np.isfinite(x)]) > 0)
    assert "position sensor" in ex.format_table_i(rep)


def test_sensing_errors_are_against_the_true_load():
    with controller("static") as ctl:
        sens = ex.static_sensing(ctl, inflations_pct=(60,), loads_n=(4.0,), settle_s=1.5)
    assert sens.true_n[0] == pytest.approx(4.0)
    assert sens.error_n[0] == pytest.approx(abs(sens.estimate_n[0] - 4.0))
    assert abs(sens.estimate_n[0] - 4.0) < 0.5


def test_see_tables_cover_every_inflation_asked():
    with controller("see-steps") as ctl:
        tables = ex.see_tables(ctl, (50, 80), hold_s=2.5)
    text = ex.format_tables_iii_v(tables)
    for number in ("Table III", "Table IV", "Table V"):
        assert number in text
    rows = [line.split()[0] for line in text.splitlines() if line.endswith(")") and "%" in line]
    assert "50" in rows and "80" in rows
    assert len(tables[50]) == len(ex.see_steps(50)) == 15


def test_plot_is_saved_or_the_message_is_clear(tmp_path, monkeypatch):
    with controller("sfa-steps") as ctl:
        result = ex.run_experiment("sfa-steps", ctl, **SMALL["sfa-steps"])
    try:
        import matplotlib  # noqa: F401
    except ImportError:
        pass
    else:
        path = result.save_plot(tmp_path / "steps.png")
        assert path.read_bytes()[:4] == b"\x89PNG"
    monkeypatch.setitem(sys.modules, "matplotlib", None)  # as if it were not installed
    with pytest.raises(RuntimeError, match=r"pip install \"\.\[plot\]\""):
        result.save_plot(tmp_path / "none.png")


def test_cli_experiment_prints_the_table(capsys):
    assert main(["experiment", "quasi-static", "--points", "6", "--quiet"]) == 0
    out = capsys.readouterr().out
    assert "Quasi-static force sensing" in out and "(0.56 +/- 0.66)" in out


def test_unknown_experiment_is_refused():
    with controller("static") as ctl, pytest.raises(ValueError, match="known: repeatability"):
        ex.run_experiment("dynamic", ctl)
