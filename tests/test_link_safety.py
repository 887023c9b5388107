"""The serial link's safety, tested from outside: the device in another process over a socat
pty pair, a host process frozen (SIGSTOP) or killed (SIGKILL) while the emulated pumps move, a
cable cut and re-plug, a device that reboots, device limits that do not fit the config.

The emulated pumps are the judge (`Emulator.pump_flow_ml_s()`, the flow the device drives its
pumps at), never the host's own view. Bounds are upper bounds with slack for a loaded 2-core
machine, each stated as the property it checks; waits are on conditions with deadlines.
"""

from __future__ import annotations

import os
import re
import shutil
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
from firmware_fixtures import EMULATOR, FIRMWARE, fresh_firmware, qemu_firmware  # noqa: F401
from waiting import stays, wait_for

import softforce as sf

pytestmark = pytest.mark.wallclock

WATCHDOG_S = 0.1  # the host's default SET_WATCHDOG
PERIOD_S = 1 / 250


class Cable:
    """A socat pty pair with stable link names: `device` for the emulator, `host` for the
    SerialPlant. `cut()` kills socat (both ends hang up); `plug()` starts it again on the same
    names, as re-plugging a USB cable brings the same port back."""

    def __init__(self, tmp: Path) -> None:
        assert shutil.which("socat"), "these tests need socat: apt-get install socat"
        self.device = str(tmp / "device")
        self.host = str(tmp / "host")
        self.proc: subprocess.Popen | None = None
        self.plug()

    def plug(self) -> None:
        self.proc = subprocess.Popen(
            [
                "socat",
                f"pty,raw,echo=0,link={self.device}",
                f"pty,raw,echo=0,link={self.host}",
            ],
            stderr=subprocess.DEVNULL,
        )
        ready = wait_for(lambda: os.path.exists(self.device) and os.path.exists(self.host), 5)
        assert ready is not None, "socat made no pty pair in 5 s"

    def cut(self) -> None:
        self.proc.kill()
        self.proc.wait(5)
        for link in (self.device, self.host):  # SIGKILL leaves socat's links behind
            if os.path.lexists(link):
                os.unlink(link)

    def close(self) -> None:
        if self.proc and self.proc.poll() is None:
            self.cut()


class EmulatorProcess:
    """`softforce emulate --port DEVICE --plant sim-sfa` in its own process: a pump controller
    (with `extra` arguments, e.g. `--free-running-only`)."""

    def __init__(self, port: str, *extra: str) -> None:
        self.proc = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "softforce",
                "emulate",
                "--port",
                port,
                "--plant",
                "sim-sfa",
                *extra,
            ],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        banner = self.proc.stdout.readline()
        assert "softforce emulate" in banner, banner + self.proc.stderr.read()
        self.banner = banner

    @property
    def boot_id(self) -> str | None:
        """The boot ID the banner announces (`0x...`), None for a version-2 device."""
        found = re.search(r"boot ID (0x[0-9a-f]{8})", self.banner)
        return found and found[1]

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(5)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)


@pytest.fixture
def cable(tmp_path):
    c = Cable(tmp_path)
    yield c
    c.close()


def sfa_realtime(port: str, clocking: str = "auto") -> sf.Controller:
    """The paper's SFA config over the serial plant at `port`, with the default link settings
    and real-time options (SCHED_FIFO and mlockall where granted, as a user gets them)."""
    plant = sf.SerialPlant(port, channels=1, clocking=clocking)
    assert clocking == "auto" or plant.clocking == clocking
    return sf.Controller(sf.ControllerConfig.sfa_paper(), plant, clock="realtime")


CLOCKINGS = pytest.mark.parametrize("clocking", ["host", "free"])


# ------------------------------------------------------------------ a device in another process


def test_a_device_in_another_process_comes_up_cleanly_20_times(cable):
    """`softforce emulate` over socat, 20 sessions in a row: each opens, moves the pump 0.3 ml
    within 2 s without a fault. (Half of such sessions used to latch link_lost at tick 0.)"""
    for session in range(20):
        emulator = EmulatorProcess(cable.device)
        try:
            with sfa_realtime(cable.host) as ctl:
                start_ml = None

                def moved():
                    nonlocal start_ml
                    tel = ctl.telemetry()
                    if len(tel) == 0:
                        return False
                    start_ml = tel["volume_ml"][0, 0] if start_ml is None else start_ml
                    return abs(tel["volume_ml"][-1, 0] - start_ml) > 0.3

                ctl.set_volume([2.5 if session % 2 == 0 else 0.5])
                took = wait_for(lambda: moved() or ctl.fault is not None, 2.0)
                fault, stats = ctl.fault, ctl.stats()
            assert fault is None, f"session {session}: fault {fault}, {stats}"
            assert took is not None, f"session {session}: the pump did not move, {stats}"
            # the I/O thread runs one priority below the loop, where the loop got SCHED_FIFO
            rt = stats["realtime"]
            assert rt["io_fifo_priority"] == (rt["fifo_priority"] and rt["fifo_priority"] - 1), rt
        finally:
            emulator.close()


# The firmware's real-time-loop tests that failed under load run in the rt tier, alone: with one
# core busy and three more QEMUs beside it (the wall-clock tier's -n 4), the emulated MCU's
# round trip reached 30 ms and latched link_lost in 1 to 5 runs of 13. QEMU's speed is the
# machine's, not the firmware's.
@pytest.mark.rt
def test_hosts_come_and_go_on_the_running_firmware_5_times(request):
    """The firmware under QEMU, one boot: 5 host sessions in a row open its pty while it still
    streams (or idles, tripped) from the session before, each takes the pump to its target
    (1 ml, then 0 ml, in turn) within 3 s without a fault: the counter carries over (the same
    boot: no device_reset), and whatever the host before left (a tripped watchdog, a stream
    in the pty, the other clocking: host-clocked and free-running sessions alternate) the next
    one's handshake takes over."""
    fw = fresh_firmware(request.getfixturevalue("qemu_firmware"))
    for session in range(5):
        target = 1.0 if session % 2 == 0 else 0.0
        clocking = "host" if session % 2 == 0 else "free"
        with sfa_realtime(fw.port, clocking) as ctl:

            def there(target=target):
                tel = ctl.telemetry()
                return len(tel) > 0 and abs(tel["volume_ml"][-1, 0] - target) < 0.05

            ctl.set_volume([target])
            took = wait_for(lambda: there() or ctl.fault is not None, 3.0)
            fault, stats = ctl.fault, ctl.stats()
        assert fault is None, f"session {session} ({clocking}): fault {fault}, {stats}"
        assert took is not None, f"session {session} ({clocking}): not at {target} ml, {stats}"


# ------------------------------------------------------------------ a host frozen or killed

HOST = textwrap.dedent(
    """
    import sys
    import softforce as sf
    plant = sf.SerialPlant(sys.argv[1], channels=1)
    with sf.Controller(sf.ControllerConfig.sfa_paper(), plant, clock="realtime") as ctl:
        ctl.set_volume([4.5])
        print("moving", flush=True)
        for line in sys.stdin:
            if line.strip() == "fault":
                print(ctl.fault, flush=True)
            elif line.strip() == "clear":
                try:
                    ctl.clear_fault()
                    ctl.set_volume([4.5])
                    print("cleared", flush=True)
                except sf.SoftforceError as e:
                    print(f"error {e}", flush=True)
    """
)


def a_device(request, kind: str):
    """The device of a test: the emulated SFA in this process, or the firmware under QEMU
    (reset to power-up) answering the same calls: pump_flow_ml_s, stats, reset, boot_id."""
    if kind == FIRMWARE:
        return fresh_firmware(request.getfixturevalue("qemu_firmware"))
    return sf.Emulator(sf.SimPlant.sfa(seed=1))


def release(kind: str, device) -> None:
    if kind == EMULATOR:
        device.stop()  # the module's firmware stays up for the next test


@pytest.fixture(params=[EMULATOR, FIRMWARE])
def host_and_device(request):
    """The device in this process (the judge: the emulator, or the firmware's bench port);
    the host in a child process."""
    emu = a_device(request, request.param)
    path = emu.start_pty()
    host = subprocess.Popen(
        [sys.executable, "-c", HOST, path],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
    )
    assert host.stdout.readline().strip() == "moving"
    moving = wait_for(lambda: emu.pump_flow_ml_s()[0] > 1.0, 2.0)
    assert moving is not None, f"pumps not moving; host fault {ask(host, 'fault')}, {emu.stats()}"
    yield emu, host
    if host.poll() is None:
        os.kill(host.pid, signal.SIGCONT)
        host.kill()
    host.wait(5)
    release(request.param, emu)


def ask(host, line):
    host.stdin.write(line + "\n")
    host.stdin.flush()
    return host.stdout.readline().strip()


def test_a_frozen_host_has_its_pumps_stopped_and_they_stay_stopped_until_it_rearms(
    host_and_device,
):
    """SIGSTOP the host while the pumps fill: the device watchdog stops them within its
    timeout (100 ms, + 2 device periods + CI slack = 250 ms). SIGCONT: the host's backlog does
    not restart them (they stay at zero for a 0.5 s look, the host reports a latched link fault)
    until the host re-arms with clear_fault(); then they move again."""
    emu, host = host_and_device
    os.kill(host.pid, signal.SIGSTOP)
    stopped_after = wait_for(lambda: emu.pump_flow_ml_s()[0] == 0.0, 2.0)
    assert stopped_after is not None and stopped_after < 0.25, stopped_after
    assert wait_for(lambda: emu.stats()["watchdog_trips"] >= 1, 1.0) is not None
    assert stays(lambda: emu.pump_flow_ml_s()[0] == 0.0, 0.3), "moved while the host was frozen"
    os.kill(host.pid, signal.SIGCONT)
    assert stays(lambda: emu.pump_flow_ml_s()[0] == 0.0, 0.5), "restarted without re-arming"
    assert ask(host, "fault") in ("link_lost", "device_watchdog")
    assert ask(host, "clear") == "cleared"
    assert wait_for(lambda: emu.pump_flow_ml_s()[0] > 0.5, 2.0) is not None, "not re-armed"


def test_a_killed_host_has_its_pumps_stopped_within_the_watchdog(host_and_device):
    emu, host = host_and_device
    host.kill()
    stopped_after = wait_for(lambda: emu.pump_flow_ml_s()[0] == 0.0, 2.0)
    assert stopped_after is not None and stopped_after < 0.25, stopped_after
    assert stays(lambda: emu.pump_flow_ml_s()[0] == 0.0, 0.5)
    assert emu.stats()["watchdog_trips"] >= 1


# ------------------------------------------------------------------ cut, re-plug, reboot


def assert_the_reboot_is_named_and_a_person_resumes(ctl, old_boot: str, new_boot: str) -> None:
    """A device that rebooted behind a link_lost: clear_fault() raises SerialError naming the
    reboot and both boot IDs, and the fault becomes device_reset; once a person clears that,
    volume hold is refused (the counters restarted at 0) until zero_volumes(), after which
    the same Controller moves the pump again."""
    with pytest.raises(sf.SerialError, match="rebooted") as info:
        ctl.clear_fault()
    assert old_boot in str(info.value) and new_boot in str(info.value), str(info.value)
    assert wait_for(lambda: ctl.fault == "device_reset", 1.0) is not None, ctl.fault
    ctl.clear_fault()
    assert ctl.fault is None, "clear_fault returns once the loop applied it"
    with pytest.raises(sf.ControllerError, match="untrusted"):
        ctl.set_volume([1.0])
    ctl.zero_volumes()
    ctl.telemetry()
    ctl.set_volume([1.0])
    ctl.run_for(1.0)
    tel = ctl.telemetry()
    assert ctl.fault is None
    assert np.ptp(tel["volume_ml"][:, 0]) > 0.3, "the pump moved after the reconnect"


@CLOCKINGS
def test_reconnect_after_a_cable_cut_without_a_new_controller(cable, clocking):
    """Cut the cable while the pump moves: link_lost within 100 ms and zero flow. clear_fault()
    with the cable still cut raises SerialError naming the port and keeps the fault. The
    re-plugged device restarted too (a new `softforce emulate` process: the same default serial
    number, a new boot ID), which is no longer taken silently (protocol v3, device identity):
    clear_fault() raises SerialError naming the reboot and both boot IDs and the fault becomes
    device_reset; clearing that resumes in idle with volume hold refused (the counters
    restarted at 0); after zero_volumes() the same Controller moves the pump again."""
    emulator = EmulatorProcess(cable.device)
    try:
        with sfa_realtime(cable.host, clocking) as ctl:
            ctl.set_volume([3.0])
            assert wait_for(lambda: ctl.stats()["ticks"] > 100, 3.0) is not None
            assert ctl.fault is None, "a fault before the cut: lost_after would not time it"
            cable.cut()
            lost_after = wait_for(lambda: ctl.fault is not None, 1.0)
            assert ctl.fault == "link_lost" and lost_after < 0.1, (ctl.fault, lost_after)
            with pytest.raises(sf.SerialError, match=cable.host):
                ctl.clear_fault()
            assert ctl.fault == "link_lost"
            old_boot = emulator.boot_id
            emulator.close()
            cable.plug()
            emulator = EmulatorProcess(cable.device)
            assert old_boot and emulator.boot_id and emulator.boot_id != old_boot
            assert_the_reboot_is_named_and_a_person_resumes(ctl, old_boot, emulator.boot_id)
    finally:
        emulator.close()


@CLOCKINGS
def test_reconnect_after_a_cable_cut_of_the_firmware_that_rebooted_meanwhile(request, clocking):
    """The firmware's cable cut while the pump moves (its bench's `cut`: the board discards
    what it receives and loses what it sends; the pty stays, so the host sees silence, not a
    vanished port): link_lost within 100 ms, and clear_fault() while still cut raises
    SerialError naming the port and keeps the fault. The board then reboots while the cable
    is out (QEMU's system_reset, which also ends the cut, as a re-plug): clear_fault() raises
    SerialError naming the reboot and both boot IDs, the fault becomes device_reset, and after
    clearing it and zero_volumes() the same Controller moves the pump again. The socat cable
    test above, with the firmware's own cut and reset standing in for socat and a new process."""
    fw = fresh_firmware(request.getfixturevalue("qemu_firmware"))
    with sfa_realtime(fw.port, clocking) as ctl:
        ctl.set_volume([3.0])
        assert wait_for(lambda: ctl.stats()["ticks"] > 100, 3.0) is not None
        assert ctl.fault is None, "a fault before the cut: lost_after would not time it"
        fw.cut(60.0)
        lost_after = wait_for(lambda: ctl.fault is not None, 1.0)
        assert ctl.fault == "link_lost" and lost_after < 0.1, (ctl.fault, lost_after)
        assert wait_for(lambda: fw.pump_flow_ml_s()[0] == 0.0, 0.5) is not None, "watchdog"
        with pytest.raises(sf.SerialError, match=fw.port):
            ctl.clear_fault()
        assert ctl.fault == "link_lost"
        old_boot = f"{fw.boot_id:#010x}"
        fw.system_reset()
        new_boot = f"{fw.boot_id:#010x}"
        assert new_boot != old_boot
        assert_the_reboot_is_named_and_a_person_resumes(ctl, old_boot, new_boot)


@CLOCKINGS
# The emulator only. Under a busy core the firmware's MCU boot under QEMU outlasted the link
# timeout and the reconnect's 3 s (2 of 8 runs in the rt tier): the firmware's reboot is
# judged by test_reconnect_after_a_cable_cut_of_the_firmware_that_rebooted_meanwhile and
# tests/test_firmware.py's boot-ID test, which hold under load.
@pytest.mark.parametrize("kind", [EMULATOR])
def test_a_device_that_reboots_latches_device_reset(request, kind, clocking):
    """Emulator.reset() mid-run (state lost, volumes zero, watchdog unarmed), or the firmware's
    MCU reset through QEMU's system_reset: the host latches device_reset within 100 ms and
    commands zero flow; clear_fault() re-handshakes and the controller reads the re-zeroed
    volume."""
    emu = a_device(request, kind)
    path = emu.start_pty()
    try:
        with sfa_realtime(path, clocking) as ctl:
            ctl.set_volume([3.0])
            ctl.run_for(1.0)
            emu.reset()
            reset_after = wait_for(lambda: ctl.fault is not None, 1.0)
            assert ctl.fault == "device_reset", ctl.fault
            assert reset_after < 0.1
            assert wait_for(lambda: emu.pump_flow_ml_s()[0] == 0.0, 0.5) is not None
            ctl.run_for(0.05)
            tel = ctl.telemetry()
            faulted = np.flatnonzero(tel["fault"] != 0)
            assert np.all(tel["flow_cmd_ml_s"][faulted[0] :] == 0.0)
            ctl.clear_fault()
            assert ctl.fault is None, "clear_fault returns once the loop applied it"
            ctl.run_for(0.1)
            volume = ctl.telemetry()["volume_ml"][-1, 0]
    finally:
        release(kind, emu)
    assert abs(volume) < 0.05, f"volume counter {volume} ml after the reboot"


@pytest.mark.parametrize(
    ("emulator_kw", "field"),
    [
        ({"sample_rate_hz": 100}, "rate_hz"),
        ({"pressure_max_kpa": 300.0}, "pressure_max_kpa"),
        ({"plant_overrides": {"volume_max_ml": 4.0}}, "volume_max_ml"),
    ],
)
def test_device_limits_that_do_not_fit_the_config_are_refused(emulator_kw, field):
    """At start, HELLO's limits are checked against the config: a clear ConfigError naming
    the field and both values, and the plant is not consumed."""
    overrides = emulator_kw.pop("plant_overrides", {})
    emu = sf.Emulator(sf.SimPlant.sfa(seed=1, **overrides), **emulator_kw)
    path = emu.start_pty()
    try:
        plant = sf.SerialPlant(path, channels=1)
        cfg = sf.ControllerConfig.sfa_paper()
        with pytest.raises(sf.ConfigError) as info:
            sf.Controller(cfg, plant, clock="realtime").start()
        assert info.value.field == field
        print(f"\n{info.value}")
        assert "device" in str(info.value)
        assert plant.hello() is not None, "the plant was not consumed"
    finally:
        emu.stop()


# ------------------------------------------------------------------ clocking, negotiated


def test_clocking_is_negotiated_with_a_device_in_another_process(cable):
    """`softforce emulate` offers the host-clocked mode, `--free-running-only` does not: "auto"
    takes what the device offers, "host" against the second is a ConfigError naming
    `clocking`, and a host-clocked link moves the pump."""
    emulator = EmulatorProcess(cable.device)
    try:
        with sfa_realtime(cable.host) as ctl:
            ctl.set_volume([2.5])
            took = wait_for(lambda: ctl.telemetry()["volume_ml"][-1:, 0].sum() > 1.0, 3.0)
            fault = ctl.fault
        assert fault is None and took is not None
        assert sf.SerialPlant(cable.host, channels=1).clocking == "host"
    finally:
        emulator.close()
    emulator = EmulatorProcess(cable.device, "--free-running-only")
    try:
        with pytest.raises(sf.ConfigError, match="clocking.*HOST_CLOCKED"):
            sf.SerialPlant(cable.host, channels=1, clocking="host")
        assert sf.SerialPlant(cable.host, channels=1).clocking == "free"
    finally:
        emulator.close()
