"""The SFA's force loop on the simulated robot has realistic dynamics: the paper's gains are
stable and settle, and a gain high enough makes the loop oscillate. Judged by the simulated
force sensor (the true force) on the virtual clock, tick by tick: no wall-clock timing."""

from __future__ import annotations

import numpy as np

import softforce as sf
from softforce.telemetry import last_seconds

PAPER_G_P = 1.97  # ml/(s N), the paper's SFA controller


def clamped_step(gain: float, **overrides: float) -> np.ndarray:
    """A 4 N step against the clamp at 60 %, held 6 s, with G_P = gain x the paper's."""
    cfg = sf.ControllerConfig.sfa_paper()
    cfg.g_p = [PAPER_G_P * gain]
    with sf.Controller(cfg, sf.SimPlant.sfa(seed=1, **overrides)) as ctl:
        ctl.set_volume([3.0])
        ctl.run_for(2.0)
        ctl.sim.clamp()
        ctl.set_force([4.0])
        ctl.run_for(6.0)
        return ctl.telemetry()


def ripple_n(tel: np.ndarray) -> float:
    """Peak-to-peak true force over the last 2 s."""
    return float(np.ptp(last_seconds(tel, 2.0)["force_true_n"][:, 0]))


def test_the_papers_gains_are_stable_and_settle_within_a_second():
    tel = clamped_step(1.0)
    force = tel["force_true_n"][:, 0]
    final = last_seconds(tel, 2.0)["force_true_n"][:, 0].mean()
    start = tel["t_s"][np.flatnonzero(tel["mode"] == 2)[0]]
    late = tel["t_s"] >= start + 1.0
    assert np.all(np.abs(force[late] - final) < 0.2), "not settled 1 s after the step"
    assert ripple_n(tel) < 0.05
    assert np.abs(last_seconds(tel, 2.0)["flow_cmd_ml_s"]).max() < 0.5


def test_ten_times_the_papers_gain_oscillates():
    """The gain at which the loop starts to oscillate is finite (about 4-5x the paper's G_P):
    at 10x the flow command swings to the pump's limit and the contact force rings."""
    tel = clamped_step(10.0)
    assert ripple_n(tel) > 0.1
    assert np.abs(last_seconds(tel, 2.0)["flow_cmd_ml_s"]).max() >= 4.9


def test_the_lines_compliance_is_what_makes_the_loop_ring():
    """The counter-test: with the line between pump and chamber made rigid (the damping
    algebraic again; its compliance given back to the chamber, so the statics are the same)
    the same gain leaves the force still: the pump's lag filters the command's tick-to-tick
    chatter."""
    rigid = {"line_compliance_ml_kpa": 0.0, "compliance_ml_kpa": 7.076e-4}
    assert ripple_n(clamped_step(10.0, **rigid)) < 0.05
