"""Device identity (protocol v3): a reconnect after a lost link is judged by the board's serial
number and boot ID (docs/protocol.md section 10 step 8, docs/safety.md "identity on
reconnect").

- same serial, same boot: the link resumes as before;
- same serial, new boot (the board lost power while the cable was out): `device_reset`, and
  after it is cleared volume hold and force control are refused until the counters are zeroed;
- another serial (another board on the port, two boards swapped): refused naming both serials,
  the fault stays, the other board's pumps are never armed;
- a version-2 device (no identity): every reconnect counts as a reboot.

The emulated devices are the judge (`Emulator.pump_flow_ml_s()`, `Emulator.boot_id`), never the
host's own view; waits are on conditions with bounded deadlines.
"""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
from test_link_safety import CLOCKINGS, Cable, sfa_realtime
from waiting import stays, wait_for

import softforce as sf
from softforce.trajectory import Trajectory

pytestmark = pytest.mark.wallclock

SERIAL_A = "0A0B0C0D0E0F101112131415"
SERIAL_B = "B0B1B2B3B4B5B6B7B8B9BABB"


@pytest.fixture
def cable(tmp_path):
    c = Cable(tmp_path)
    yield c
    c.close()


def board(path: str, serial: str, **kw) -> sf.Emulator:
    """An emulated SFA pump board with `serial`, serving the socat end `path` in this process
    (a fresh one: a new power-up, so a new boot ID)."""
    emu = sf.Emulator(sf.SimPlant.sfa(seed=1), serial=serial, **kw)
    emu.start(path)
    return emu


def flow(emu: sf.Emulator) -> float:
    return float(emu.pump_flow_ml_s()[0])


def cut_and_replace(cable: Cable, ctl: sf.Controller, old: sf.Emulator, serial: str, **kw):
    """Cut the cable while the loop runs (link_lost), power the board off, re-plug and power
    up a board with `serial` on the same port names."""
    cable.cut()
    assert wait_for(lambda: ctl.fault == "link_lost", 1.0) is not None, ctl.fault
    old.stop()
    cable.plug()
    return board(cable.device, serial, **kw)


@CLOCKINGS
def test_a_board_rebooted_during_a_cable_cut_is_a_device_reset_and_its_volumes_untrusted(
    cable, clocking
):
    """The board loses power while the cable is out and comes back with the same serial and a
    new boot ID: clear_fault() raises naming the reboot and both boot IDs, device_reset is
    latched; once cleared, set_volume / set_force / play raise ControllerError and the pump
    does not move; after zero_volumes() set_volume works and the pump moves."""
    first = board(cable.device, SERIAL_A)
    second = None
    try:
        # tolerant link timing: the test is about identity, and a loaded machine must not add
        # a link_lost of its own between the clear and zero_volumes
        plant = sf.SerialPlant(
            cable.host, channels=1, clocking=clocking, link_timeout_periods=62, watchdog_ms=1000
        )
        assert plant.serial_number == SERIAL_A == first.serial_number
        assert plant.boot_id == first.boot_id is not None
        old_boot = first.boot_id
        with sf.Controller(sf.ControllerConfig.sfa_paper(), plant, clock="realtime") as ctl:
            ctl.set_volume([3.0])
            assert wait_for(lambda: flow(first) > 0.5, 2.0) is not None, ctl.fault
            second = cut_and_replace(cable, ctl, first, SERIAL_A)
            assert second.boot_id != old_boot
            with pytest.raises(sf.SerialError, match="rebooted") as info:
                ctl.clear_fault()
            message = str(info.value)
            print(f"\n{message}")
            assert f"{old_boot:#010x}" in message and f"{second.boot_id:#010x}" in message
            assert cable.host in message
            assert wait_for(lambda: ctl.fault == "device_reset", 1.0) is not None, ctl.fault
            assert stays(lambda: flow(second) == 0.0, 0.2)
            ctl.clear_fault()  # clearing device_reset itself resumes, in idle
            assert ctl.fault is None
            assert plant.boot_id == second.boot_id, "the session took the new boot"
            for command in (
                lambda: ctl.set_volume([1.0]),
                lambda: ctl.set_force([0.5]),
                lambda: ctl.play(Trajectory.steps([0.0, 1.0], [0.0, 0.5])),
            ):
                with pytest.raises(sf.ControllerError, match="untrusted.*rebooted"):
                    command()
            assert stays(lambda: flow(second) == 0.0, 0.3), "the pump moved"
            plunger_before = second.bringup_truth()["plunger_ml"][0]
            ctl.zero_volumes()
            ctl.set_volume([1.0])
            assert wait_for(lambda: flow(second) > 0.5, 2.0) is not None, ctl.fault
            assert wait_for(
                lambda: second.bringup_truth()["plunger_ml"][0] > plunger_before + 0.3, 2.0
            ), "the pump filled from its new zero"
            assert ctl.fault is None
    finally:
        for emu in (first, second):
            if emu is not None:
                emu.stop()


def test_another_board_on_the_port_is_refused_naming_both_serials(cable):
    """A board with another serial answers on the port after a re-plug: clear_fault() raises
    SerialError naming both serials, every time it is tried, the fault stays link_lost, and the
    other board's pump is never armed (it stays at zero flow)."""
    first = board(cable.device, SERIAL_A)
    other = None
    try:
        with sfa_realtime(cable.host) as ctl:
            ctl.set_volume([3.0])
            assert wait_for(lambda: flow(first) > 0.5, 2.0) is not None, ctl.fault
            other = cut_and_replace(cable, ctl, first, SERIAL_B)
            for _ in range(2):
                with pytest.raises(sf.SerialError) as info:
                    ctl.clear_fault()
                message = str(info.value)
                assert SERIAL_A in message and SERIAL_B in message, message
                assert ctl.fault == "link_lost"
            print(f"\n{message}")
            assert stays(lambda: ctl.fault == "link_lost" and flow(other) == 0.0, 0.5)
            with pytest.raises(sf.ControllerError):
                ctl.zero_volumes()  # not while the fault is latched
        assert other.stats()["watchdog_trips"] == 0, "never armed, so it never tripped"
    finally:
        first.stop()
        if other is not None:
            other.stop()


def test_the_same_boot_of_the_same_board_resumes(cable):
    """A cable cut the board survives (the emulator's own cut: same process, same boot): the
    reconnect resumes with the same boot ID, and volume hold works at once."""
    emu = board(cable.device, SERIAL_A)
    try:
        plant = sf.SerialPlant(cable.host, channels=1)
        with sf.Controller(sf.ControllerConfig.sfa_paper(), plant, clock="realtime") as ctl:
            boot = emu.boot_id
            ctl.set_volume([2.0])
            assert wait_for(lambda: flow(emu) > 0.5, 2.0) is not None
            emu.cut(0.3)
            assert wait_for(lambda: ctl.fault is not None, 1.0) is not None
            assert wait_for(lambda: flow(emu) == 0.0, 1.0) is not None, "device watchdog"
            assert wait_for(lambda: emu.stats()["watchdog_trips"] >= 1, 1.0) is not None
            assert clear_once_answered(ctl, 5.0) is None, "resumed"
            assert ctl.fault is None
            assert emu.boot_id == boot == plant.boot_id
            ctl.set_volume([4.0])  # above the 2 ml it was filling toward before the cut
            assert wait_for(lambda: flow(emu) > 0.5, 2.0) is not None, ctl.fault
    finally:
        emu.stop()


def clear_once_answered(ctl: sf.Controller, timeout_s: float) -> sf.SerialError | None:
    """clear_fault() until the device answers the reconnect (while the emulator's cut lasts
    nothing answers and each try times out): None once it succeeded, or the SerialError it
    raised for a device that did answer."""
    outcome: list[sf.SerialError | None] = []

    def attempt() -> bool:
        try:
            ctl.clear_fault()
        except sf.SerialError as e:
            if "HELLO reply" in str(e):
                return False  # silence: the cut is not over
            outcome.append(e)
            return True
        outcome.append(None)
        return True

    assert wait_for(attempt, timeout_s) is not None, f"no answer within {timeout_s} s"
    return outcome[0]


def test_a_version_2_device_opens_and_every_reconnect_is_a_device_reset():
    """An emulator speaking protocol version 2 (no identity): the host opens it (serial and boot
    ID None); a reconnect after a cut cannot rule out a reboot, so it is a device_reset and the
    volumes are untrusted until zeroed."""
    emu = sf.Emulator(sf.SimPlant.sfa(seed=1), protocol_version=2)
    path = emu.start_pty()
    try:
        plant = sf.SerialPlant(path, channels=1)
        hello = plant.hello()
        assert hello["protocol_version"] == 2 and hello["serial_number"] is None
        assert plant.serial_number is None and plant.boot_id is None
        assert emu.serial_number is None and emu.boot_id is None
        with sf.Controller(sf.ControllerConfig.sfa_paper(), plant, clock="realtime") as ctl:
            ctl.set_volume([2.0])
            assert wait_for(lambda: flow(emu) > 0.5, 2.0) is not None, ctl.fault
            emu.cut(0.2)
            assert wait_for(lambda: ctl.fault == "link_lost", 1.0) is not None, ctl.fault
            refused = clear_once_answered(ctl, 5.0)
            assert refused is not None and "version-2" in str(refused), refused
            print(f"\n{refused}")
            assert wait_for(lambda: ctl.fault == "device_reset", 1.0) is not None, ctl.fault
            ctl.clear_fault()
            with pytest.raises(sf.ControllerError, match="untrusted"):
                ctl.set_volume([1.0])
            assert stays(lambda: flow(emu) == 0.0, 0.2)
            ctl.set_flow([0.0])  # flow mode stays allowed (homing needs it)...
            with pytest.raises(sf.ControllerError, match="zero only in idle"):
                ctl.zero_volumes()  # ...but a ZERO waits for idle
            ctl.idle()
            ctl.zero_volumes()
            ctl.set_volume([1.0])
            assert wait_for(lambda: flow(emu) > 0.5, 2.0) is not None, ctl.fault
    finally:
        emu.stop()


def two_sfa_config() -> sf.ControllerConfig:
    from test_boards import two_sfa_config as config

    return config()


def test_two_boards_swapped_on_a_replug_are_caught_not_remapped(tmp_path):
    """Two boards, one plant: after a cut and re-plug their ports swap. The reconnect refuses
    (naming both serials), the fault stays, and neither pump moves. Two boards that answer
    with one serial number are refused at open (a swap could not be told apart)."""
    for name in ("a", "b"):
        (tmp_path / name).mkdir()
    cables = [Cable(tmp_path / "a"), Cable(tmp_path / "b")]
    emus = [board(cables[0].device, SERIAL_A), board(cables[1].device, SERIAL_B)]
    try:
        plant = sf.SerialPlant([c.host for c in cables], channels=[1, 1])
        assert plant.serial_numbers == [SERIAL_A, SERIAL_B]
        with sf.Controller(two_sfa_config(), plant, clock="realtime") as ctl:
            ctl.set_volume([3.0, 3.0])
            moving = wait_for(lambda: min(flow(e) for e in emus) > 0.5, 2.0)
            assert moving is not None, ctl.fault
            for c in cables:
                c.cut()
            assert wait_for(lambda: ctl.fault == "link_lost", 1.0) is not None, ctl.fault
            for e in emus:
                e.stop()
            for c in cables:
                c.plug()
            # re-plugged the other way round: board B now answers on the first port
            emus = [board(cables[0].device, SERIAL_B), board(cables[1].device, SERIAL_A)]
            with pytest.raises(sf.SerialError) as info:
                ctl.clear_fault()
            message = str(info.value)
            print(f"\n{message}")
            assert cables[0].host in message and SERIAL_A in message and SERIAL_B in message
            assert ctl.fault == "link_lost"
            assert stays(lambda: [flow(e) for e in emus] == [0.0, 0.0], 0.5)
        for e in emus:
            e.stop()
        # the same serial twice: refused at open
        emus = [board(cables[0].device, SERIAL_A), board(cables[1].device, SERIAL_A)]
        with pytest.raises(sf.ConfigError, match="same serial number") as refused:
            sf.SerialPlant([c.host for c in cables], channels=[1, 1])
        assert refused.value.field == "ports"
    finally:
        for e in emus:
            e.stop()
        for c in cables:
            c.close()


def test_ports_probe_prints_serial_boot_id_and_protocol_version():
    """`softforce ports --probe PATH`: a plain HELLO, which arms and moves nothing, shows the
    board's serial number, boot ID and protocol version; a version-2 board shows none."""
    v3 = sf.Emulator(sf.SimPlant.sfa(seed=1), serial=SERIAL_B)
    v2 = sf.Emulator(sf.SimPlant.sfa(seed=1), protocol_version=2)
    paths = [v3.start_pty(), v2.start_pty()]
    try:
        out = subprocess.run(
            [sys.executable, "-m", "softforce", "ports", "--probe", *paths],
            capture_output=True,
            text=True,
            timeout=30,
        )
        assert out.returncode == 0, out.stderr
        print(f"\n{out.stdout}")
        lines = {p: next(ln for ln in out.stdout.splitlines() if ln.startswith(p)) for p in paths}
        assert SERIAL_B in lines[paths[0]] and " v3 " in lines[paths[0]]
        assert f"{v3.boot_id:#010x}" in lines[paths[0]]
        assert "v2" in lines[paths[1]] and "none: protocol v2" in lines[paths[1]]
        assert np.all(v3.pump_flow_ml_s() == 0.0) and v3.stats()["watchdog_trips"] == 0
        # and from Python
        hello = sf.serial.probe_port(paths[0])
        assert (hello["serial_number"], hello["boot_id"]) == (SERIAL_B, v3.boot_id)
        assert hello["protocol_version"] == 3
    finally:
        v3.stop()
        v2.stop()
