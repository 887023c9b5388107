"""The device emulator's own surface (softforce.Emulator): the lab readings, its fault
injection (reset, cut, stall) and how it checks its arguments. What the device does on the wire
is tested from the protocol document in test_protocol_doc.py.

Timing bounds are wall-clock and generous for a loaded 2-core machine; each is stated as the
property it checks.
"""

import math

import pytest
from waiting import wait_for

import softforce as sf

pytestmark = pytest.mark.wallclock


@pytest.fixture
def sfa_emulator():
    emu = sf.Emulator(sf.SimPlant.sfa(seed=1))
    path = emu.start_pty()
    yield emu, path
    emu.stop()


@pytest.mark.parametrize(("plant", "channels"), [(sf.SimPlant.sfa, 1), (sf.SimPlant.see, 3)])
def test_pump_flow_has_one_value_per_pump(plant, channels):
    emu = sf.Emulator(plant(seed=1))
    emu.start_pty()
    try:
        assert emu.pump_flow_ml_s().shape == (channels,)
    finally:
        emu.stop()


def test_fault_injection_needs_a_serving_emulator():
    emu = sf.Emulator(sf.SimPlant.sfa(seed=1))
    for inject in (emu.reset, lambda: emu.cut(0.1), lambda: emu.stall(0)):
        with pytest.raises(sf.ControllerError, match="not serving"):
            inject()
    emu.start_pty()
    emu.stop()
    with pytest.raises(sf.ControllerError, match="not serving"):
        emu.reset()


@pytest.mark.parametrize("seconds", [0.0, -1.0, math.nan, math.inf, 1e300])
def test_cut_refuses_a_duration_that_is_not_finite_and_positive(sfa_emulator, seconds):
    emu, _ = sfa_emulator
    with pytest.raises(sf.ConfigError) as info:
        emu.cut(seconds)
    assert info.value.field == "seconds"


@pytest.mark.parametrize("channel", [1, 12, -1])
def test_stall_refuses_a_channel_the_robot_does_not_have(sfa_emulator, channel):
    emu, _ = sfa_emulator
    with pytest.raises(sf.ConfigError) as info:
        emu.stall(channel)
    assert info.value.field == "channel"
    assert "0..1" in info.value.rule


def test_reset_returns_once_the_device_rebooted(sfa_emulator):
    emu, _ = sfa_emulator
    emu.reset()
    assert emu.stats()["resets"] == 1
    emu.reset()
    assert emu.stats()["resets"] == 2
    assert emu.running


def test_a_stalled_pump_is_a_device_fault_for_the_host(sfa_emulator):
    """stall() makes the device report STALL, a fault flag: the host latches device_fault and
    commands zero flow; the stalled pump itself stands still."""
    emu, path = sfa_emulator
    plant = sf.SerialPlant(path, channels=1, link_timeout_periods=62)
    with sf.Controller(sf.ControllerConfig.sfa_paper(), plant, clock="realtime") as ctl:
        ctl.set_volume([3.0])
        # the pump is moving (well within 2 s of the command)
        moving = wait_for(lambda: emu.pump_flow_ml_s()[0] > 0.5, 2.0)
        assert moving is not None and ctl.fault is None, f"pump not moving, fault {ctl.fault}"
        emu.stall(0)
        # the stall reaches the host in the next SAMPLE: latched well within 2 s
        took_s = wait_for(lambda: ctl.fault is not None, 2.0)
        assert took_s is not None and ctl.fault == "device_fault", f"fault {ctl.fault}"
        assert emu.pump_flow_ml_s()[0] == 0.0
        emu.stall(0, on=False)
