"""The reference firmware (firmware/, docs/firmware.md) under QEMU, judged on its bench port:
what the host-side suites do not already cover for it. The device's watchdog trip time and an
e-stop's latency measured by the device's own clock, its identity (serial number through QEMU's
loader, a new boot ID at every reset), `softforce firmware run`, the SIM_PLANT's air model
(what priming in tests/test_bringup.py removes), and the helpers' pure parts.

Every firmware test talks to the QEMU process over its pty; bounds are stated with what they
allow for.
"""

from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
import time

import pytest
from firmware_fixtures import fresh_firmware, qemu_firmware  # noqa: F401 (a fixture)
from test_bringup_doc import read_until
from test_protocol_doc import (
    SCHEDULING_SLACK_S,
    SET_FLOW,
    SET_VOLUME,
    SET_WATCHDOG,
    Link,
    set_flow_body,
    set_volume_body,
    set_watchdog_body,
)
from waiting import stays, wait_for

import softforce as sf
from softforce.cli import main
from softforce.firmware import (
    IDCFG_ADDR,
    IDCFG_MAGIC,
    Firmware,
    parse_ptys,
    serial_loader_args,
)

PERIOD_US = 4000  # the firmware's 250 Hz
WATCHDOG_MS = 100  # the host's default SET_WATCHDOG


# ------------------------------------------------------------------ pure parts (fast tier)


def test_the_pty_lines_are_read_in_the_order_of_the_serial_options():
    lines = [
        "qemu-system-arm: -serial pty: char device redirected to /dev/pts/7 (label serial1)\n",
        "char device redirected to /dev/pts/5 (label serial0)\n",
        "something else\n",
    ]
    assert parse_ptys(lines) == ["/dev/pts/5", "/dev/pts/7"]


def test_the_serial_number_is_written_as_three_little_endian_words_after_the_magic():
    args = serial_loader_args(b"ABCDEFGHIJKL", 0x1234)
    values = [a for a in args if a.startswith("loader,")]
    assert values[0] == f"loader,addr={IDCFG_ADDR:#x},data={IDCFG_MAGIC:#x},data-len=4"
    assert values[1] == f"loader,addr={IDCFG_ADDR + 4:#x},data={0x44434241:#x},data-len=4"
    assert values[4] == f"loader,addr={IDCFG_ADDR + 16:#x},data={0x1234:#x},data-len=4"
    with pytest.raises(sf.ConfigError, match="serial"):
        serial_loader_args(b"short", 0)


@pytest.mark.parametrize(
    ("argv", "option"),
    [
        (["firmware", "run", "--serial", "12"], "--serial"),
        (["firmware", "run", "--serial", "zz" * 12], "--serial"),
        (["firmware", "run", "--elf", "/nonexistent/fw.elf"], "--elf"),
    ],
)
def test_a_wrong_firmware_run_option_is_one_line_with_status_2(argv, option, capsys):
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and option in err[0], err


# ------------------------------------------------------------------ the device, over QEMU's pty


@pytest.mark.wallclock
def test_the_watchdog_trips_one_timeout_after_the_last_frame_by_the_device_clock(request):
    """A host (docs/protocol.md's client, tests/test_protocol_doc.py) arms the watchdog, sets
    +1 ml/s and then sends nothing more: the device stops its pump when `watchdog_ms` has
    passed since the last frame it accepted, by its own clock (bench: the core's wd_fed_us, the
    model's stopped_us). A trip halts the steppers at once, with no ramp (a safety stop; the
    core used to ramp down at the board's acceleration, 20 ms more from 1 ml/s), checked in
    the main loop once a device period (4 ms), so the pump is at rest `watchdog_ms` after the
    last frame, within a period either way plus 1 ms for the main loop's wake: bounds by the
    device's clock, with none of the host's scheduling in them."""
    fw = fresh_firmware(request.getfixturevalue("qemu_firmware"))
    link = Link(fw.port)
    try:
        link.port.reset_input_buffer()
        link.hello()
        link.wait_ack(link.send(SET_WATCHDOG, set_watchdog_body(WATCHDOG_MS)))
        link.wait_ack(link.send(SET_FLOW, set_flow_body([1000])))
        # the core ramps at the board's acceleration (50 ml/s^2): 20 ms to 1 ml/s
        at_speed = wait_for(lambda: fw.bench.read(0)["flow_ml_s"] == pytest.approx(1.0), 0.08)
        assert at_speed is not None, fw.bench.read(0)
        # the host is silent from here on
        stopped = wait_for(lambda: fw.bench.read(0)["flow_ml_s"] == 0.0, 2.0)
        assert stopped is not None, fw.bench.read(0)
        dev, truth = fw.bench.device(), fw.bench.read(0)
        trip_us = (truth["stopped_us"] - dev["wd_fed_us"]) & 0xFFFFFFFF
        print(f"\npump stopped {trip_us / 1000:.2f} ms after the last accepted frame")
        low = WATCHDOG_MS * 1000 - PERIOD_US
        assert low <= trip_us <= WATCHDOG_MS * 1000 + PERIOD_US + 1000, trip_us
        assert dev["wd"] == "tripped" and dev["trips"] == 1
        assert stays(lambda: fw.bench.read(0)["flow_ml_s"] == 0.0, 0.3), "moved while tripped"
    finally:
        link.close()


@pytest.mark.wallclock
def test_an_estop_stops_the_firmwares_pump_within_two_periods(request):
    """Controller.estop() while the loop fills: the link sends STOP at once; the device's pump
    is at zero flow on the bench within 2 device periods of the e-stop by the host's clock plus
    the scheduling of this 2-core machine (SCHEDULING_SLACK_S), and stays there."""
    fw = fresh_firmware(request.getfixturevalue("qemu_firmware"))
    plant = sf.SerialPlant(fw.port, channels=1)
    cfg = sf.ControllerConfig.sfa_paper()
    with sf.Controller(cfg, plant, clock="realtime") as ctl:
        ctl.set_flow([1.0])
        moving = wait_for(lambda: fw.bench.read(0)["flow_ml_s"] > 0.5, 3.0)
        assert moving is not None, (ctl.fault, fw.bench.read(0))
        t0 = time.monotonic()
        ctl.estop()
        took = wait_for(lambda: fw.bench.read(0)["flow_ml_s"] == 0.0, 1.0)
        assert took is not None, fw.bench.read(0)
        print(f"\ne-stop to zero flow on the bench: {1000 * (time.monotonic() - t0):.1f} ms")
        assert took < 2 * PERIOD_US / 1e6 + SCHEDULING_SLACK_S, took
        assert stays(lambda: fw.bench.read(0)["flow_ml_s"] == 0.0, 0.3)
        assert ctl.fault == "estop"


@pytest.mark.wallclock
def test_the_serial_number_is_the_loaders_and_every_reset_draws_a_new_boot_id():
    """QEMU has no unique ID: the serial number given to Firmware (through QEMU's loader, as
    `softforce firmware run --serial`) is the one HELLO_REPLY carries, across resets; the boot
    ID differs at each of 5 resets (a 32-bit draw: a repeat has chance ~2e-9)."""
    serial = bytes.fromhex("0123456789ABCDEF01234567")
    with Firmware(serial=serial) as fw:
        boots = []
        for _ in range(5):
            plant = sf.SerialPlant(fw.port, channels=1)
            serials, boot_ids = plant.serial_numbers, plant.boot_ids
            del plant
            assert [s.upper() for s in serials] == [serial.hex().upper()], serials
            assert boot_ids == [fw.boot_id], (boot_ids, fw.boot_id)
            boots.append(boot_ids[0])
            fw.system_reset()
        assert len(set(boots)) == len(boots), boots


@pytest.mark.wallclock
def test_firmware_run_prints_both_ptys_and_a_sigint_ends_qemu():
    """`softforce firmware run`: the host-link pty answers HELLO, and SIGINT stops the command
    and its QEMU within 5 s (no QEMU left behind)."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "softforce", "firmware", "run"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        bufsize=0,
    )
    try:
        # bound: the images are built and QEMU booted well within 60 s, even loaded
        said = read_until(proc, proc.stdout, r"\n", 60.0, count=3)
        host, bench, banner = (said.splitlines() + ["", "", ""])[:3]
        assert host.startswith("host link: /dev/pts/"), said + proc.stderr.read().decode()
        assert bench.startswith("bench port: /dev/pts/"), bench
        qemu_pid = int(banner.split("pid ")[1].split(")")[0])
        plant = sf.SerialPlant(host.split(": ")[1].strip(), channels=1)
        del plant  # the handshake: HELLO answered
        proc.send_signal(signal.SIGINT)
        assert proc.wait(5) == 0
        gone = wait_for(lambda: not os.path.exists(f"/proc/{qemu_pid}"), 5.0)
        assert gone is not None, "QEMU outlived softforce firmware run"
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(5)


@pytest.mark.wallclock
def test_freeze_stops_the_devices_clock_and_thaw_resumes_it(request):
    """QMP stop/cont: while frozen the bench does not answer (the MCU does not run: the request
    fails after its 2 s bound), and the device's clock (TIM2, on QEMU's virtual clock) does not
    count the frozen time: it falls behind the wall clock by most of the freeze (> 0.25 s)."""
    fw = fresh_firmware(request.getfixturevalue("qemu_firmware"))
    t0_us, wall0 = fw.bench.read(0)["t_us"], time.monotonic()
    fw.freeze()
    try:
        with pytest.raises(sf.SerialError, match="no reply"):
            fw.bench.request("ping")  # bounded by the bench timeout
        assert wait_for(lambda: time.monotonic() - wall0 >= 0.3, 1.0) is not None
    finally:
        fw.thaw()
    assert fw.bench.ping()
    wall_s = time.monotonic() - wall0
    device_s = ((fw.bench.read(0)["t_us"] - t0_us) & 0xFFFFFFFF) / 1e6
    assert device_s < wall_s - 0.25, (device_s, wall_s)


@pytest.mark.wallclock
def test_the_bench_clamps_and_loads_the_simulated_chamber(request):
    """The SIM_PLANT through the bench port, driven over the protocol: 0.2 ml into the free
    chamber raises the line's true pressure by k_eff = 1 / (C_line + 1 / k) with the model's
    k = 100 kPa/ml (19 kPa); clamped, the next 0.2 ml raises it with k = 1000 kPa/ml (133
    kPa); a 2 N load adds 20 kPa to the chamber's law at once (13.3 kPa in the line, whose
    compliance takes its share); release returns the chamber to its free law. The volumes are
    SET_VOLUME targets (the line's true volume, bench), the pressures the bench's truth."""
    fw = fresh_firmware(request.getfixturevalue("qemu_firmware"))
    link = Link(fw.port)

    def go_to(volume_ml: float) -> float:
        seq = link.send(SET_VOLUME, set_volume_body([round(volume_ml * 1e6)]))
        link.wait_ack(seq, keepalive=lambda: link.send(SET_WATCHDOG, set_watchdog_body(1000)))
        line = lambda: fw.bench.read(0)["line_ml"]  # noqa: E731
        assert wait_for(lambda: abs(line() - volume_ml) < 2e-4, 3.0) is not None, line()
        return fw.bench.read(0)["kpa"]

    def k_eff(k_kpa_ml: float) -> float:
        return 1 / (0.0005 + 1 / k_kpa_ml)

    try:
        link.port.reset_input_buffer()
        link.hello()
        link.wait_ack(link.send(SET_WATCHDOG, set_watchdog_body(1000)))
        free = go_to(0.2)
        assert free == pytest.approx(0.2 * k_eff(100), rel=0.01)
        fw.bench.clamp()
        assert fw.bench.read(0)["clamped"] == 1
        clamped = go_to(0.4)
        assert clamped - free == pytest.approx(0.2 * k_eff(1000), rel=0.01)
        fw.bench.load(2.0)
        assert fw.bench.read(0)["kpa"] - clamped == pytest.approx(20 * k_eff(1000) / 1000, rel=0.01)
        fw.bench.load(0.0)
        fw.bench.free()
        assert fw.bench.read(0)["kpa"] == pytest.approx(0.4 * k_eff(100), rel=0.01)
    finally:
        link.close()


ATM_KPA = 101.325  # the SIM_PLANT's (and the emulator's) atmospheric pressure


def free_line_kpa(line_ml: float, air_ml: float) -> float:
    """The free SIM_PLANT's line pressure for its volume and air (sim_plant.h): the root above
    -Patm of V = P / k + C_line P + V_air0 P / (Patm + P), by bisection (the law increases)."""
    lo, hi = -ATM_KPA + 1e-9, 1e4
    for _ in range(100):
        mid = 0.5 * (lo + hi)
        if mid / 100.0 + 0.0005 * mid + air_ml * mid / (ATM_KPA + mid) > line_ml:
            hi = mid
        else:
            lo = mid
    return lo


@pytest.mark.wallclock
def test_the_sim_plants_air_washes_out_by_the_emulators_law_and_an_open_valve_keeps_it(request):
    """0.3 ml of air set on the bench softens the line by the isothermal law (the true
    pressure is the law's for the line's volume); pumping 0.2 ml to the reservoir through the
    open valve leaves the line's volume and its air as they were; the same through the closed
    valve takes the air to residual + (air - residual) exp(-|dV| / 2 ml), residual 0.002 ml
    (the emulator's washout); a volume outside 0..5 ml is refused, naming the rule."""
    fw = fresh_firmware(request.getfixturevalue("qemu_firmware"))
    fw.bench.set_plunger(0, 1.0)
    fw.bench.set_air(0, 0.3)
    before = fw.bench.read(0)
    assert before["air_ml"] == pytest.approx(0.3, abs=1e-6)
    assert before["kpa"] == pytest.approx(free_line_kpa(1.0, 0.3), abs=0.01)
    assert before["kpa"] < free_line_kpa(1.0, 0.0) - 10.0, "the air softens the line"
    plant = sf.SerialPlant(fw.port, channels=1, lock_memory=False, watchdog_ms=1000)
    try:
        plant.set_valve(1)
        plant.drive([-0.2], "elapsed", 1.0)
        to_reservoir = fw.bench.read(0)
        assert to_reservoir["plunger_ml"] < before["plunger_ml"] - 0.15, to_reservoir
        assert to_reservoir["line_ml"] == pytest.approx(before["line_ml"], abs=1e-6)
        assert to_reservoir["air_ml"] == pytest.approx(0.3, abs=1e-6)
        plant.set_valve(0)
        plant.drive([-0.2], "elapsed", 1.0)
        through = fw.bench.read(0)
        moved_ml = before["line_ml"] - through["line_ml"]
        assert moved_ml > 0.15, through
        washed = 0.002 + (0.3 - 0.002) * math.exp(-moved_ml / 2.0)
        assert through["air_ml"] == pytest.approx(washed, abs=1e-4), (through, washed)
        assert through["kpa"] == pytest.approx(
            free_line_kpa(through["line_ml"], through["air_ml"]), abs=0.01
        )
    finally:
        del plant
    with pytest.raises(sf.SerialError, match="air volume in 0..5 ml"):
        fw.bench.set_air(0, 9.0)


@pytest.mark.wallclock
def test_a_pty_left_full_by_a_departed_host_does_not_freeze_the_next_reset(request):
    """A host that closes its port while the device streams SAMPLEs leaves them to fill the
    pty; QEMU's UART then blocks its main loop on the write, and with it the bench port and
    QMP: the next test's system_reset timed out (seen once in CI). The reset now drains the
    ptys first. Shown from outside: the bench stops answering (QEMU frozen), and the reset
    still brings the device back within its boot bound, answering HELLO on the same port."""
    fw = request.getfixturevalue("qemu_firmware")
    fresh_firmware(fw)
    plant = sf.SerialPlant(fw.port, channels=1, clocking="free", lock_memory=False)
    assert wait_for(lambda: fw.bench.device()["samples"] > 25, 2.0) is not None
    del plant  # gone, the device still streaming at 250 Hz into the pty

    def frozen() -> bool:
        try:
            fw.bench.device()
        except sf.SerialError:
            return True
        return False

    assert wait_for(frozen, 20.0) is not None, "QEMU never blocked"
    fw.system_reset()  # raised TimeoutError from QMP before the drain
    assert fw.bench.device()["wd"] == "unarmed"
    plant = sf.SerialPlant(fw.port, channels=1, lock_memory=False)
    try:
        assert plant.hello()["channels"] == 1
    finally:
        del plant


@pytest.mark.wallclock  # a process, and a wait for its output
@pytest.mark.parametrize(("script", "said"), [("exec sleep 30", "said no"), ("true", "exited")])
def test_a_qemu_that_announces_no_ptys_is_an_error_within_the_boot_timeout(
    tmp_path, monkeypatch, script, said
):
    """A QEMU that prints nothing and does not exit (or exits at once) is a SerialError
    within boot_timeout_s, not a wait for ever on its output."""
    import softforce.firmware as fw_module

    qemu = tmp_path / "qemu-system-arm"
    qemu.write_text(f"#!/bin/sh\n{script}\n")
    qemu.chmod(0o755)
    elf = tmp_path / "fw.elf"
    elf.write_bytes(b"")
    monkeypatch.setattr(fw_module, "QEMU", str(qemu))
    start = time.monotonic()
    with pytest.raises(sf.SerialError, match=f"QEMU {said}.*before it announced two ptys"):
        Firmware(elf, boot_timeout_s=1.0)
    assert time.monotonic() - start < 10.0  # bound: the 1 s timeout, and a loaded machine
