"""Faults latch, stop the pumps within one period, and keep the telemetry recorded up to them."""

import numpy as np
import pytest

import softforce as sf
from softforce import telemetry as T


def test_over_pressure_stops_the_pumps_and_keeps_telemetry(sfa_cfg):
    sfa_cfg.pressure_max_kpa = 100.0  # 3 ml needs ~130 kPa
    with sf.Controller(sfa_cfg, sf.SimPlant.sfa(seed=1)) as ctl:
        ctl.set_volume([3.0])
        ctl.run_for(3.0)
        tel = ctl.telemetry()
        assert ctl.fault == "over_pressure"
        assert ctl.stats()["fault"] == "over_pressure"
        # Commands are refused while latched: the pumps stay stopped.
        ctl.set_volume([3.0])
        ctl.run_for(0.5)
        after = ctl.telemetry()
    faulted = np.flatnonzero(tel["flags"] & T.FAULT)
    assert len(faulted) > 0
    first = faulted[0]
    # Everything up to the fault was recorded, tick by tick.
    np.testing.assert_array_equal(tel["tick"][: first + 1], np.arange(first + 1))
    assert tel["pressure_kpa"][first, 0] > 100.0
    # Zero flow from the fault's own tick on (within one period).
    assert np.all(tel["flow_cmd_ml_s"][first:] == 0.0)
    assert np.all(after["flow_cmd_ml_s"] == 0.0)
    assert np.all(after["fault"] == 2)
    # The simulated pump really stopped: the volume no longer rises.
    assert np.ptp(after["volume_ml"][-100:, 0]) < 1e-3


def test_clear_fault_resumes_in_idle(sfa_cfg):
    sfa_cfg.pressure_max_kpa = 100.0
    with sf.Controller(sfa_cfg, sf.SimPlant.sfa(seed=1)) as ctl:
        ctl.set_volume([3.0])
        ctl.run_for(3.0)
        assert ctl.fault == "over_pressure"
        ctl.set_volume([1.0])  # refused while latched
        ctl.clear_fault()
        ctl.set_volume([1.0])
        ctl.run_for(3.0)
        tel = ctl.telemetry()
        assert ctl.fault is None
    assert tel["volume_ml"][-1, 0] == pytest.approx(1.0, abs=0.01)
    assert T.MODES[int(tel["mode"][-1])] == "volume"


def test_stop_keeps_the_telemetry(sfa_cfg):
    ctl = sf.Controller(sfa_cfg, sf.SimPlant.sfa(seed=1)).start()
    ctl.run_for(1.0)
    ctl.stop()
    assert len(ctl.telemetry()) == 250
    with pytest.raises(sf.ControllerError):
        ctl.run_for(1.0)


def test_commands_before_start_are_refused(sfa_cfg):
    ctl = sf.Controller(sfa_cfg, sf.SimPlant.sfa(seed=1))
    with pytest.raises(sf.ControllerError, match="start"):
        ctl.set_force([1.0])


def test_suction_below_pressure_min_latches_under_pressure(see_cfg):
    """Pulling hard on a clamped actuator drives its line towards vacuum: the loop stops there
    instead of trusting an estimate of a line that cavitates."""
    plant = sf.SimPlant.see(seed=1)
    with sf.Controller(see_cfg, plant) as ctl:
        ctl.set_volume([2.5] * 3)
        ctl.run_for(2.0)
        ctl.sim.clamp()
        ctl.set_force([-5.0, 0.0, 5.0])  # actuator 1 must pull ~6 N
        ctl.run_for(6.0)
        tel = ctl.telemetry()
        assert ctl.fault == "under_pressure"
    first = np.flatnonzero(tel["fault"] == 7)[0]
    assert tel["pressure_kpa"][first].min() < see_cfg.pressure_min_kpa
    assert np.all(tel["flow_cmd_ml_s"][first:] == 0.0)
