"""The serial path for real: the Rust SerialPlant on one end of a pseudo-terminal pair, the device
emulator (the simulated robot behind docs/protocol.md) on the other, the loop on the real-time
clock. Judged by the emulated lab's force sensor and pumps, never by the estimator.

Timing bounds are wall-clock and generous where the 2-core CI machine may be loaded; each is
stated as the property it checks. Tests that are not about losing the link give it a patient
timeout (LINK_PATIENT periods): the emulator is an ordinary thread, and a VM stall of a few tens
of ms is not what they test.
"""

import time

import numpy as np
import pytest
from waiting import wait_for

import softforce as sf

pytestmark = pytest.mark.wallclock

# periods before link_lost (248 ms at 250 Hz, the longest link timeout), for tests not about it
LINK_PATIENT = 62


def sfa_controller(path, link_timeout_periods=LINK_PATIENT):
    """The paper's SFA config on the real-time clock, over the serial plant at `path`."""
    plant = sf.SerialPlant(path, channels=1, link_timeout_periods=link_timeout_periods)
    return sf.Controller(sf.ControllerConfig.sfa_paper(), plant, clock="realtime")


@pytest.fixture
def sfa_link():
    emu = sf.Emulator(sf.SimPlant.sfa(seed=1))
    path = emu.start_pty()
    yield emu, path
    emu.stop()


def test_handshake_reports_the_device(sfa_link):
    emu, path = sfa_link
    plant = sf.SerialPlant(path, channels=1)
    hello = plant.hello()
    assert hello["protocol_version"] == 3 and hello["channels"] == 1
    assert (hello["serial_number"], hello["boot_id"]) == (emu.serial_number, emu.boot_id)
    assert hello["volume_max_ml"] == pytest.approx(5.0)


def test_channel_mismatch_and_missing_device_are_clear_errors(sfa_link):
    _, path = sfa_link
    with pytest.raises(sf.SerialError, match="channel"):
        sf.SerialPlant(path, channels=3)
    with pytest.raises(sf.SerialError, match="/dev/does-not-exist"):
        sf.SerialPlant("/dev/does-not-exist", channels=1)


def test_virtual_clock_is_refused_for_serial(sfa_link):
    _, path = sfa_link
    with pytest.raises(sf.ConfigError) as info:
        sf.Controller(sf.ControllerConfig.sfa_paper(), sf.SerialPlant(path, channels=1))
    assert info.value.field == "clock"


def test_volume_hold_and_force_control_over_the_link(sfa_link):
    emu, path = sfa_link
    with sfa_controller(path) as ctl:
        assert ctl.sim is None  # real hardware as far as the controller knows
        ctl.set_volume([3.0])
        ctl.run_for(2.0)
        tel = ctl.telemetry()
        assert tel["volume_ml"][-1, 0] == pytest.approx(3.0, abs=0.01)
        # No reference sensors on a serial plant: the host cannot see the true force or position.
        assert np.all(np.isnan(tel["force_true_n"]))
        assert np.all(np.isnan(tel["extension_true_mm"]))
        emu.sim.clamp()
        ctl.set_force([4.0])
        ctl.run_for(5.0)
        force_true = emu.force_true_n()[0]
        stats = ctl.stats()
        assert ctl.fault is None
    assert abs(force_true - 4.0) <= 0.3, f"true force {force_true:.2f} N for 4 N"
    assert stats["frames_ok"] > 0.9 * 7.0 * 250 and stats["frames_bad"] == 0
    assert 0 < stats["rtt_median_us"] < 20_000


def test_corrupted_frames_are_counted_and_survived():
    emu = sf.Emulator(sf.SimPlant.sfa(seed=1), corrupt_every_n_frames=7)
    path = emu.start_pty()
    try:
        with sfa_controller(path) as ctl:
            ctl.set_volume([2.0])
            ctl.run_for(1.5)
            tel = ctl.telemetry()
            stats = ctl.stats()
            assert ctl.fault is None
    finally:
        emu.stop()
    assert emu.stats()["frames_corrupted"] > 0
    assert stats["frames_bad"] > 0.5 * emu.stats()["frames_corrupted"]
    assert tel["volume_ml"][-1, 0] == pytest.approx(2.0, abs=0.01)


def test_cutting_the_link_latches_link_lost_and_stops_the_pumps(sfa_link):
    emu, path = sfa_link
    with sfa_controller(path, link_timeout_periods=10) as ctl:  # the default timeout
        ctl.set_volume([4.0])  # still inflating when the link goes
        ctl.run_for(0.2)
        emu.stop()
        took_s = wait_for(lambda: ctl.fault is not None, 1.0)
        assert ctl.fault == "link_lost"
        assert took_s is not None and took_s < 0.1, f"link_lost after {took_s} s"
        ctl.run_for(0.1)
        tel = ctl.telemetry()
        start = time.monotonic()
        ctl.stop()
        assert time.monotonic() - start < 1.0, "stop() with a dead link took over 1 s"
    faulted = np.flatnonzero(tel["fault"] == 4)
    assert len(faulted) > 0
    assert np.all(tel["flow_cmd_ml_s"][faulted[0] :] == 0.0)
    # Telemetry up to the fault is all there.
    np.testing.assert_array_equal(np.diff(tel["tick"][: faulted[0] + 1]), 1)


def test_stopping_the_controller_stops_the_device_pumps(sfa_link):
    """stop() sends STOP: the emulated pumps stop within a device period or two, without
    waiting for the device watchdog (that one is tested with a raw client that goes silent, in
    test_protocol_doc.py)."""
    emu, path = sfa_link
    plant = sf.SerialPlant(path, channels=1, watchdog_ms=1000, link_timeout_periods=LINK_PATIENT)
    with sf.Controller(sf.ControllerConfig.sfa_paper(), plant, clock="realtime") as ctl:
        ctl.set_volume([4.0])
        assert wait_for(lambda: emu.pump_flow_ml_s()[0] > 1.0, 1.0) is not None
    took_s = wait_for(lambda: emu.pump_flow_ml_s()[0] == 0.0, 0.5)
    assert took_s is not None and took_s < 0.1, f"pumps still running {took_s} s after stop()"
    assert emu.stats()["watchdog_trips"] == 0


def test_a_device_fault_flag_latches_device_fault():
    """A pump stalls on the bench (a jammed syringe): the device sets its STALL flag, the host
    latches device_fault and commands zero flow from that record on."""
    emu = sf.Emulator(sf.SimPlant.sfa(seed=1))
    path = emu.start_pty()
    try:
        with sfa_controller(path) as ctl:
            ctl.set_volume([3.0])
            ctl.run_for(0.5)
            emu.stall(0)
            took_s = wait_for(lambda: ctl.fault is not None, 3.0)
            ctl.run_for(0.05)
            tel = ctl.telemetry()
            fault = ctl.fault
    finally:
        emu.stop()
    assert took_s is not None and took_s < 0.1 and fault == "device_fault", (took_s, fault)
    first = np.flatnonzero(tel["fault"] == 5)[0]
    assert tel["flow_cmd_ml_s"][first - 1, 0] > 0.0, "it was filling"
    assert np.all(tel["flow_cmd_ml_s"][first:] == 0.0)
