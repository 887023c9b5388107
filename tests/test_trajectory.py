"""Trajectories played by the loop: the setpoint of every tick is the profile's value at that
tick, exactly, on the virtual clock; each knot's tick is flagged; a busy Python thread does not
move a knot on the real-time clock; bad trajectories are refused naming the knot, before
anything changes."""

from __future__ import annotations

import threading

import numpy as np
import pytest

import softforce as sf
from softforce import telemetry as T
from softforce.trajectory import Trajectory


def clamped(ctl, volume_ml):
    ctl.set_volume(volume_ml)
    ctl.run_for(2.0)
    ctl.sim.clamp()
    ctl.telemetry()


def played(tel, traj, rate_hz):
    """The records from the start of play, and the times since it (slot clock)."""
    knots = np.flatnonzero(tel["flags"] & T.KNOT)
    start = knots[0]
    since = tel["t_s"][start:] - tel["t_s"][start]
    return tel[start:], since, knots - start


def test_steps_land_on_their_ticks_exactly(sfa_cfg):
    traj = Trajectory.steps([0.0, 1.0, 2.5], [1.0, 4.0, 2.0])
    with sf.Controller(sfa_cfg, sf.SimPlant.sfa(seed=1)) as ctl:
        clamped(ctl, [2.5])
        ctl.play(traj)
        assert ctl.playing
        ctl.run_for(3.0)
        assert not ctl.playing  # the last knot was reached: its value holds
        tel = ctl.telemetry()
    rec, since, knots = played(tel, traj, 250.0)
    assert tel["tick"][0] + len(tel) - len(rec) == rec["tick"][0]
    np.testing.assert_array_equal(knots, [0, 250, 625])  # 0, 1.0 and 2.5 s at 250 Hz
    setpoint = rec["force_setpoint_n"][:, 0]
    np.testing.assert_array_equal(setpoint[:250], 1.0)
    np.testing.assert_array_equal(setpoint[250:625], 4.0)
    np.testing.assert_array_equal(setpoint[625:], 2.0)
    assert np.all(rec["mode"] == 2)
    # the loop followed it: the true force settles near each demand
    assert abs(rec["force_true_n"][620, 0] - 4.0) < 0.5


@pytest.mark.parametrize(
    "make",
    [
        lambda rate: Trajectory.ramp([0.0, 0.0, 1.0], [0.0, 0.0, 6.0], duration_s=2.0),
        lambda rate: Trajectory.sine([0.0, 0.0, 4.0], [1.0, 0.0, 2.0], 0.7, 3.0, rate),
        lambda rate: Trajectory.knots([0.0, 0.5, 1.3], [[0, 0, 1], [2, -1, 5], [0, 0, 3]]),
    ],
    ids=["ramp", "sine", "knots"],
)
def test_every_tick_plays_the_profile_bit_for_bit(see_cfg, make):
    traj = make(see_cfg.rate_hz)
    with sf.Controller(see_cfg, sf.SimPlant.see(seed=1)) as ctl:
        clamped(ctl, [3.0, 3.0, 3.0])
        ctl.play(traj)
        ctl.run_for(traj.duration_s + 0.5)
        tel = ctl.telemetry()
    rec, since, knots = played(tel, traj, see_cfg.rate_hz)
    expected = traj.demand_at(since, see_cfg.rate_hz)
    np.testing.assert_array_equal(rec["force_setpoint_n"], expected)
    slots = np.maximum(np.ceil(traj.times_s * see_cfg.rate_hz - 1e-6), 0).astype(int)
    np.testing.assert_array_equal(knots, slots)


def test_a_setpoint_or_a_fault_ends_the_play(sfa_cfg):
    traj = Trajectory.ramp([0.0], [5.0], duration_s=4.0)
    with sf.Controller(sfa_cfg, sf.SimPlant.sfa(seed=1)) as ctl:
        clamped(ctl, [2.5])
        ctl.play(traj)
        ctl.run_for(1.0)
        assert ctl.playing
        ctl.set_force([3.0])
        ctl.run_for(1.0)
        assert not ctl.playing
        tel = ctl.telemetry()
        np.testing.assert_array_equal(tel["force_setpoint_n"][-200:, 0], 3.0)
        ctl.play(traj)
        ctl.run_for(0.5)
        ctl.estop()
        ctl.run_for(0.1)
        assert not ctl.playing and ctl.fault == "estop"
        ctl.clear_fault()
        ctl.run_for(0.1)
        tel = ctl.telemetry()
    assert tel["mode"][-1] == 0 and np.isnan(tel["force_setpoint_n"][-1, 0])


@pytest.mark.wallclock
def test_a_busy_python_thread_does_not_move_a_knot(see_cfg):
    """Real-time: the knots are on the loop's slot grid, not on Python's time; a thread holding
    the GIL throughout leaves every setpoint where the profile puts it."""
    traj = Trajectory.steps([0.0, 0.4, 0.8, 1.2], [[0, 0, 2], [0, 0, 5], [0, 0, 3], [0, 0, 6]])
    stop = threading.Event()

    def busy() -> None:
        while not stop.is_set():
            sum(i * i for i in range(200_000))

    worker = threading.Thread(target=busy)
    with sf.Controller(see_cfg, sf.SimPlant.see(seed=1), clock="realtime") as ctl:
        clamped(ctl, [3.0, 3.0, 3.0])
        worker.start()
        try:
            ctl.play(traj)
            ctl.run_for(2.0)
        finally:
            stop.set()
            worker.join()
        tel = ctl.telemetry()
    rec, since, knots = played(tel, traj, see_cfg.rate_hz)
    np.testing.assert_array_equal(rec["force_setpoint_n"], traj.demand_at(since, see_cfg.rate_hz))
    assert len(knots) == 4
    # each knot's flag is on the first tick at or after its slot (later only after a skip)
    for k, knot_t in enumerate(traj.times_s):
        first = np.flatnonzero(since >= knot_t - 1e-9)[0]
        assert knots[k] == first


BAD = [
    (Trajectory.knots([0.0, 1.0, 1.0], [1.0, 2.0, 3.0]), "knot 2 (t = 1.0 s)"),
    (Trajectory.knots([0.0, 1.0, 0.5], [1.0, 2.0, 3.0]), "knot 2 (t = 0.5 s)"),
    (Trajectory.steps([0.0, 1.0], [1.0, 60.0]), "knot 1 (t = 1.0 s): force_n[0] = 60.0 N"),
    (Trajectory.steps([0.0, 1.0], [1.0, float("nan")]), "knot 1 (t = 1.0 s): force_n[0]"),
    (Trajectory.steps([-1.0, 1.0], [1.0, 2.0]), "knot 0: time must be finite and >= 0"),
    (Trajectory.steps([0.0, 0.002], [1.0, 2.0]), "at least one period"),
    (Trajectory.steps([0.0], [[1.0, 2.0]]), "needs m = 1 forces per knot"),
    (Trajectory.steps([], np.zeros((0, 1))), "at least one knot"),
]


@pytest.mark.parametrize(("traj", "words"), BAD)
def test_bad_trajectories_are_refused_naming_the_knot(sfa_cfg, traj, words):
    with sf.Controller(sfa_cfg, sf.SimPlant.sfa(seed=1)) as ctl:
        ctl.set_force([1.0])
        ctl.run_for(0.1)
        with pytest.raises(sf.ConfigError) as e:
            ctl.play(traj)
        assert e.value.field == "trajectory" and words in e.value.rule, e.value.rule
        ctl.run_for(0.1)
        tel = ctl.telemetry()
    # refused before anything changed: the setpoint stays
    np.testing.assert_array_equal(tel["force_setpoint_n"][:, 0], 1.0)
    assert not np.any(tel["flags"] & T.KNOT)


def test_a_setpoint_beyond_force_max_is_refused(sfa_cfg):
    sfa_cfg.force_max_n = 5.0
    with sf.Controller(sfa_cfg, sf.SimPlant.sfa(seed=1)) as ctl:
        with pytest.raises(sf.ConfigError) as e:
            ctl.set_force([6.0])
    assert e.value.field == "force_n" and "force_max_n = 5" in e.value.rule
    with pytest.raises(sf.ConfigError) as e:
        Trajectory.steps([0.0], [[[1.0]]])
    assert e.value.field == "trajectory"
