"""Bring-up (softforce.bringup, `softforce bringup`) over real pseudo-terminal pairs against the
emulator, judged by the emulator's own truth (``Emulator.bringup_truth()``: each plunger's
distance from home, what each pump delivered to its line, the air in the lines), never by what
the procedures report about themselves. The tests with a device parameter also run against the
reference firmware under QEMU (its pty), judged by its SIM_PLANT's truth on its bench port.

The robot is the simulated SFA (one channel) with its transducer drift switched off, so that
a tare has one true answer: the offset injected into the emulated transducer.
"""

from __future__ import annotations

import shutil
import signal
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest
from firmware_fixtures import EMULATOR, FIRMWARE, fresh_firmware, qemu_firmware  # noqa: F401
from waiting import wait_for

import softforce as sf
from softforce import bringup as bu
from softforce.calibration import Calibration
from softforce.firmware import Firmware

SOFTFORCE = shutil.which("softforce") or "softforce"
#: How close the host's air estimate must come to the emulator's true air (ml): the slope of
#: a P-V stroke is good to ~0.5 kPa/ml at 55 kPa/ml, i.e. ~2e-4 ml/kPa of compliance, which
#: the isothermal law turns into ~0.03 ml of air at ~25 kPa; 0.04 ml leaves room for that.
AIR_TOLERANCE_ML = 0.04
#: A tare averages 500 samples of 0.3 kPa noise (std of the mean ~0.015 kPa) in 0.1 kPa
#: (1 hPa) steps of the wire: within 0.1 kPa of the injected offset.
TARE_TOLERANCE_KPA = 0.1


def emulator(**bringup) -> tuple[sf.Emulator, sf.SerialPlant]:
    """The SFA 1 ml from home, its counter reading 0 there (as after a power-up anywhere)."""
    plant = sf.SimPlant.sfa(seed=3, initial_volume_ml=1.0, pressure_drift_kpa=0.0)
    emu = sf.Emulator(plant, bringup={"counter_start_ml": 0.0, **bringup})
    path = emu.start_pty()
    # a link that tolerates this loaded 2-core machine (a process was seen descheduled for
    # over 200 ms) as far as the bounds allow: 248 ms without a sample before it is judged lost
    # (the longest link timeout), and the longest device watchdog, 1 s
    plant = sf.SerialPlant(
        path, channels=1, lock_memory=False, link_timeout_periods=62, watchdog_ms=1000
    )
    return emu, plant


@pytest.fixture(params=[EMULATOR, FIRMWARE])
def airy(request):
    """Either device with 0.3 ml of air in its line (the transducer without offset, so the
    air estimate needs no tare): the emulator's one air for every line, the firmware's air of
    line 0, which the liquid moved then washes out (residual: 0.005 ml on the emulator,
    the SIM_PLANT's fixed 0.002 ml)."""
    if request.param == FIRMWARE:
        dev, plant = firmware(request, offset_kpa=0.0, air_ml=0.3)
        yield dev, plant
        del plant  # the module's firmware stays up for the next test
        return
    dev, plant = emulator(home_switch=True, air_ml=0.3, air_residual_ml=0.005)
    yield dev, plant
    del plant
    dev.stop()


def line_air_ml(dev) -> float:
    """The device's true air in line 0 (ml), on its bench: the emulator has one number for
    every line, the firmware one per line."""
    air = dev.bringup_truth()["air_ml"]
    return air if isinstance(air, float) else air[0]


def truth(emu: sf.Emulator) -> dict:
    # the bench's readings are the latest device tick's: wait for one to have run
    assert wait_for(lambda: emu.bringup_truth().get("plunger_ml"), 2.0) is not None
    return emu.bringup_truth()


def stopped(emu: sf.Emulator) -> bool:
    """Every emulated pump driven at zero flow within 1 s."""
    return wait_for(lambda: not np.any(emu.pump_flow_ml_s()), 1.0) is not None


def counters(plant: sf.SerialPlant) -> np.ndarray:
    return np.asarray(plant.drive([0.0] * plant.channels, "elapsed", 0.1)["volume_ml"][-1:])


def firmware(
    request, offset_kpa: float = 7.5, air_ml: float = 0.0
) -> tuple[Firmware, sf.SerialPlant]:
    """The firmware under QEMU set up as `emulator(home_switch, reservoir_valve,
    pressure_offset_kpa=offset_kpa, air_ml=air_ml)`: its plunger 1 ml from home (the line
    holding it), the counter 0 there (a power-up), its transducer offset_kpa off, air_ml of air
    in its line; the same link settings, over QEMU's pty."""
    fw = fresh_firmware(request.getfixturevalue("qemu_firmware"))
    fw.bench.set_plunger(0, 1.0)
    fw.bench.request(f"offset 0 {offset_kpa:.6f}")
    fw.bench.set_air(0, air_ml)
    plant = sf.SerialPlant(
        fw.port, channels=1, lock_memory=False, link_timeout_periods=62, watchdog_ms=1000
    )
    return fw, plant


@pytest.fixture(params=[EMULATOR, FIRMWARE])
def switch(request):
    if request.param == FIRMWARE:
        emu, plant = firmware(request)
        yield emu, plant
        del plant  # the module's firmware stays up for the next test
        return
    emu, plant = emulator(home_switch=True, reservoir_valve=True, pressure_offset_kpa=7.5)
    yield emu, plant
    del plant
    emu.stop()


# ------------------------------------------------------------------ home


@pytest.mark.wallclock
def test_homing_on_the_switch_puts_counter_zero_at_the_end_stop(switch):
    emu, plant = switch
    before = truth(emu)["plunger_ml"][0]
    assert before == pytest.approx(1.0, abs=1e-3)
    report = bu.home(plant)
    assert report.ok and report.method == "switch", report.lines()
    assert abs(truth(emu)["plunger_ml"][0]) < 0.002  # on the switch
    assert report.travel_ml[0] == pytest.approx(before, abs=0.02)
    assert abs(counters(plant)[0]) < 0.002  # and the counter says 0 there
    assert stopped(emu)


@pytest.mark.wallclock
def test_homing_without_a_switch_asks_a_person_then_zeroes_where_the_pumps_are():
    emu, plant = emulator(counter_start_ml=0.4)  # the counter wrong by 0.6 ml
    try:
        asked: list[str] = []
        declined = bu.home(plant, confirm=lambda text: asked.append(text) or False)
        assert not declined.ok and "not confirmed" in declined.reason
        assert asked == [bu.MANUAL_HOME]
        assert counters(plant)[0] == pytest.approx(0.4, abs=1e-3)  # not zeroed
        report = bu.home(plant, confirm=lambda text: True)
        assert report.ok and report.method == "manual"
        assert abs(counters(plant)[0]) < 0.002
        assert truth(emu)["plunger_ml"][0] == pytest.approx(1.0, abs=1e-3)  # nothing moved
        with pytest.raises(sf.ConfigError, match="confirm"):
            bu.home(plant)
    finally:
        del plant
        emu.stop()


# ------------------------------------------------------------------ prime


@pytest.mark.wallclock
def test_priming_removes_the_air_and_the_estimate_tracks_it(airy):
    dev, plant = airy
    assert bu.home(plant).ok
    truth(dev)  # a device tick has run since the homing
    air_before = line_air_ml(dev)
    ends: list[float] = []  # the true air at each cycle's end, from the lab side

    def progress(line: str) -> None:
        if line.startswith("  prime cycle"):
            ends.append(line_air_ml(dev))

    report = bu.prime(plant, progress=progress)
    air_after = line_air_ml(dev)
    assert report.ok and report.stopped in ("converged", "max_cycles"), report.lines()
    # measurably removed: at most a fifth of it left
    assert air_after < 0.2 * air_before, (air_before, air_after)
    # each cycle's estimate lies within the true air over that cycle (it falls during
    # the cycle: between the previous cycle's end and this one's), within the tolerance
    starts = [air_before, *ends[:-1]]
    for k, cycle in enumerate(report.cycles):
        if cycle.air_ml is None:
            continue
        est = cycle.air_ml[0]
        assert ends[k] - AIR_TOLERANCE_ML <= est <= starts[k] + AIR_TOLERANCE_ML, (
            k,
            est,
            starts[k],
            ends[k],
        )
    assert abs(report.air_ml[0] - air_after) < AIR_TOLERANCE_ML, report.lines()
    assert stopped(dev)


@pytest.mark.wallclock
def test_a_stall_mid_way_through_priming_stops_the_pumps_and_keeps_what_was_done():
    emu, plant = emulator(home_switch=True, air_ml=0.3)
    try:
        assert bu.home(plant).ok

        def progress(line: str) -> None:
            if line.startswith("  prime cycle 2"):
                emu.stall(0)

        report = bu.prime(plant, progress=progress)
        assert not report.ok and "STALL" in report.reason, report.lines()
        assert len(report.cycles) == 2  # the two finished cycles are in the report
        assert "ABORTED" in report.lines()[0]
        assert stopped(emu)
    finally:
        del plant
        emu.stop()


@pytest.mark.wallclock
def test_a_cut_cable_mid_way_ends_the_step_with_the_pumps_stopped(switch):
    emu, plant = switch
    assert bu.home(plant).ok

    def progress(line: str) -> None:
        if line.startswith("  prime cycle 1"):
            emu.cut(1.5)  # longer than the link timeout and the device watchdog (1 s)

    report = bu.prime(plant, progress=progress)
    assert not report.ok, report.lines()
    # the host saw the silence, or the device's watchdog that tripped meanwhile
    assert "link" in report.reason or "WATCHDOG" in report.reason, report.reason
    assert len(report.cycles) == 1
    assert stopped(emu)


# ------------------------------------------------------------------ tare


@pytest.mark.wallclock
def test_the_tare_recovers_the_injected_offset_and_survives_the_calibration_file(switch, tmp_path):
    emu, plant = switch
    report = bu.tare(plant)
    assert report.ok and report.method == "valve", report.lines()
    assert report.offset_kpa[0] == pytest.approx(7.5, abs=TARE_TOLERANCE_KPA)
    assert report.samples >= 400
    # the valves are closed again: no VALVE_OPEN in the samples after it
    after = plant.drive([0.0], "elapsed", 0.1)
    assert after["device_flags"] and not any(f & bu.VALVE_OPEN for f in after["device_flags"])

    # merged into an existing calibration: every other section kept, the tare read back
    cal = Calibration(
        k_v=[[44.0]],
        p0=[-3.0],
        d_v=[[2.0]],
        a=0.02,
        h=[[1.0]],
        offset_in_kpa=[13.1],
        slope_in=[1.66],
        offset_out_kpa=[16.8],
        slope_out=[3.0],
        deadband_ml_s=0.1,
        metadata={"plant": "test"},
    )
    path = cal.to_toml(tmp_path / "cal.toml")
    bu.save_tare(path, report.offset_kpa)
    back = Calibration.from_toml(path)
    assert back.pressure_offset_kpa[0] == pytest.approx(report.offset_kpa[0])
    back.pressure_offset_kpa = None
    assert back == cal  # nothing else changed
    # a second tare replaces the first instead of adding a section
    bu.save_tare(path, [7.0])
    assert path.read_text().count("[tare]") == 1
    assert Calibration.from_toml(path).pressure_offset_kpa.tolist() == [7.0]
    # and the calibration puts it into the loop's config
    cfg = Calibration.from_toml(path).apply(sf.ControllerConfig.sfa_paper())
    assert list(cfg.pressure_offset_kpa) == [7.0]


def test_a_tare_offset_must_be_one_per_channel_or_one():
    cfg = sf.ControllerConfig.see_paper()
    cfg.pressure_offset_kpa = [1.0, 2.0]
    with pytest.raises(sf.ConfigError, match="pressure_offset_kpa"):
        cfg.validate()


@pytest.mark.wallclock
def test_the_tare_without_a_valve_is_a_confirmed_manual_step():
    emu, plant = emulator()
    try:
        declined = bu.tare(plant, confirm=lambda text: False)
        assert not declined.ok and declined.offset_kpa is None
        with pytest.raises(sf.ConfigError, match="confirm"):
            bu.tare(plant)
        asked: list[str] = []
        report = bu.tare(plant, confirm=lambda text: asked.append(text) or True)
        assert asked == [bu.MANUAL_TARE] and report.method == "manual"
        assert report.ok and report.samples >= 400
    finally:
        del plant
        emu.stop()


# ------------------------------------------------------------------ refill


@pytest.mark.wallclock
def test_a_refill_draws_the_plungers_home_and_the_loop_inflates_on_after_it(switch):
    """The refill tops the syringe up (its plunger back on the switch) through the valve, and
    the counter keeps reading the line's volume, so the pump goes on inflating from there, no
    homing needed. The counter that followed the plunger through the valve read the
    device's volume_max after a refill, and the loop could not inflate."""
    emu, plant = switch
    assert bu.home(plant).ok
    pushed = plant.drive([0.5], "volume", 10.0, [1.5])  # 1.5 ml into the line
    assert pushed["end"] == "done", pushed["reason"]
    counters(plant)  # a zero flow: the volume target's last creep ends here
    line_before = truth(emu)["line_volume_ml"][0]
    assert truth(emu)["plunger_ml"][0] == pytest.approx(1.5, abs=0.01)
    report = bu.refill(plant)
    assert report.ok and report.method == "valve", report.lines()
    t = truth(emu)
    assert t["plunger_ml"][0] == pytest.approx(0.0, abs=0.01)  # on the switch: full
    assert t["line_volume_ml"][0] == pytest.approx(line_before, abs=1e-6)
    assert report.volume_ml[0] == pytest.approx(1.5, abs=0.01)  # the counter kept the line
    assert report.drawn_ml[0] == pytest.approx(1.5, abs=0.05)
    assert stopped(emu)
    after = plant.drive([0.5], "volume", 10.0, [2.5])  # and inflates on: 1 ml more
    assert after["end"] == "done", after["reason"]
    assert not any(f & bu.VALVE_OPEN for f in after["device_flags"])
    t = truth(emu)
    assert t["line_volume_ml"][0] == pytest.approx(line_before + 1.0, abs=0.02)
    assert t["plunger_ml"][0] == pytest.approx(1.0, abs=0.02)


@pytest.mark.wallclock
def test_homing_a_plunger_the_line_cannot_give_back_draws_the_rest_from_the_reservoir():
    """A plunger pushed out through its valve (liquid to the reservoir) is further from its
    switch than the line holds: homing takes what the line gives, then draws the rest from the
    reservoir through the valves, and the line keeps its volume. The emulator's robot only: its
    actuator collapses and blocks, as a real one does; the firmware's SIM_PLANT chamber is
    linear and is sucked on below empty instead, which ends homing at under_pressure (the
    documented outcome for such a line, docs/bringup.md section 3)."""
    emu, plant = emulator(home_switch=True, reservoir_valve=True, pressure_offset_kpa=7.5)
    try:
        assert bu.home(plant).ok  # the line withdrawn as far as it goes, the plunger on its switch
        plant.set_valve(1)
        dumped = plant.drive([1.0], "elapsed", 1.5)  # 1.5 ml to the reservoir
        plant.set_valve(0)
        assert dumped["end"] == "done", dumped["reason"]
        line = truth(emu)["line_volume_ml"][0]
        assert truth(emu)["plunger_ml"][0] == pytest.approx(1.5, abs=0.02)
        report = bu.home(plant)
        assert report.ok, report.lines()
        t = truth(emu)
        assert t["plunger_ml"][0] == pytest.approx(0.0, abs=0.01)
        assert t["line_volume_ml"][0] == pytest.approx(line, abs=0.02)
        assert counters(plant)[0] == pytest.approx(0.0, abs=1e-3)
    finally:
        del plant
        emu.stop()


@pytest.mark.wallclock
def test_a_refill_of_a_set_volume_draws_that_much_and_without_switches_needs_one():
    emu, plant = emulator(reservoir_valve=True)
    try:
        with pytest.raises(sf.ConfigError, match="target_ml"):
            bu.refill(plant)
        # a target the timeout cannot reach is refused before anything moves (it drew less
        # and said it was done)
        with pytest.raises(sf.ConfigError, match="target_ml.*timeout_s"):
            bu.refill(plant, target_ml=0.5, flow_ml_s=0.1, timeout_s=1.0)
        assert truth(emu)["plunger_ml"][0] == pytest.approx(1.0, abs=1e-6)
        report = bu.refill(plant, target_ml=0.5, flow_ml_s=1.0)
        assert report.ok, report.lines()
        t = truth(emu)
        assert t["plunger_ml"][0] == pytest.approx(0.5, abs=0.02)  # from 1 ml
        assert t["line_volume_ml"][0] == pytest.approx(1.0, abs=1e-6)
        assert report.drawn_ml[0] == pytest.approx(0.5, abs=0.02)
        assert counters(plant)[0] == pytest.approx(0.0, abs=1e-3)  # counter_start_ml
    finally:
        del plant
        emu.stop()


@pytest.mark.wallclock
def test_a_refill_without_a_valve_is_the_documented_manual_step_and_moves_nothing():
    emu, plant = emulator()
    try:
        asked: list[str] = []
        report = bu.refill(plant, confirm=lambda text: asked.append(text) or True)
        assert report.ok and report.method == "manual" and asked == [bu.MANUAL_REFILL]
        assert truth(emu)["plunger_ml"][0] == pytest.approx(1.0, abs=1e-3)
        assert not bu.refill(plant, confirm=lambda text: False).ok
    finally:
        del plant
        emu.stop()


# ------------------------------------------------------------------ the CLI


#: The CLI's device watchdog in these tests: 1 s, for the loaded machine (as above).
# the longest watchdog and link timeout the bounds allow: a loaded 2-core machine
TOLERANT = ("--watchdog-ms", "1000", "--link-timeout-periods", "62")


def run(*args: str, timeout: float = 120.0, stdin: str = "") -> subprocess.CompletedProcess:
    return subprocess.run(
        [SOFTFORCE, *args], capture_output=True, text=True, timeout=timeout, input=stdin
    )


@pytest.mark.wallclock
def test_the_cli_runs_every_step_and_merges_the_tare_into_the_calibration(tmp_path):
    emu, _plant = emulator(
        home_switch=True, reservoir_valve=True, air_ml=0.2, pressure_offset_kpa=-4.0
    )
    del _plant  # the CLI opens the port itself
    try:
        out = tmp_path / "cal.toml"
        out.write_text('# kept\n[metadata]\nplant = "rig 1"\n')
        proc = run("bringup", emu.path, "all", "--channels", "1", "--out", str(out), *TOLERANT)
        assert proc.returncode == 0, proc.stdout + proc.stderr
        for step in bu.STEPS:
            assert f"{step}: done" in proc.stdout, proc.stdout
        assert "entrapped air left (ml)" in proc.stdout
        text = out.read_text()
        assert text.startswith('# kept\n[metadata]\nplant = "rig 1"\n'), text
        assert bu.read_tare(out)[0] == pytest.approx(-4.0, abs=TARE_TOLERANCE_KPA)
        assert truth(emu)["air_ml"] < 0.2 * 0.2
        assert stopped(emu)
    finally:
        emu.stop()


@pytest.mark.wallclock
def test_two_boards_are_brought_up_in_turn_and_their_tares_merged_in_port_order(tmp_path):
    """`softforce bringup PORT PORT tare --channels 1 --out FILE`: each board's tare through
    its valve, one board after the other, and one [tare] of two offsets in port order, each
    within 0.1 kPa of what its emulator injected."""
    boards = [
        emulator(home_switch=True, reservoir_valve=True, pressure_offset_kpa=offset)
        for offset in (-4.0, 6.0)
    ]
    emus = [emu for emu, _ in boards]
    del boards  # closes the test's plants: the CLI opens the ports itself
    try:
        out = tmp_path / "cal.toml"
        paths = [emu.path for emu in emus]
        proc = run("bringup", *paths, "tare", "--channels", "1", "--out", str(out), *TOLERANT)
        assert proc.returncode == 0, proc.stdout + proc.stderr
        assert "board 1/2" in proc.stdout and "board 2/2" in proc.stdout, proc.stdout
        assert proc.stdout.index(paths[0]) < proc.stdout.index(paths[1])
        tare = bu.read_tare(out)
        assert tare == pytest.approx([-4.0, 6.0], abs=TARE_TOLERANCE_KPA), tare
    finally:
        for emu in emus:
            emu.stop()


@pytest.mark.wallclock
def test_a_board_that_does_not_finish_leaves_the_next_untouched_and_the_file_unchanged(tmp_path):
    """The first board's manual homing refused ("n"): exit 1, the second board's port never
    opened (its emulator received no frame), and --out not written."""
    first, _p1 = emulator()
    del _p1
    # the second board: served, and never opened by this test either
    second = sf.Emulator(sf.SimPlant.sfa(seed=4), bringup={"home_switch": True})
    second.start_pty()
    try:
        out = tmp_path / "cal.toml"
        argv = ["bringup", first.path, second.path, "all", "--channels", "1", "--out", str(out)]
        proc = run(*argv, *TOLERANT, stdin="n\n")
        assert proc.returncode == 1, proc.stdout + proc.stderr
        assert "home: ABORTED" in proc.stdout and "board 2/2" not in proc.stdout, proc.stdout
        assert second.stats()["frames_ok"] == 0
        assert not out.exists()
    finally:
        first.stop()
        second.stop()


@pytest.mark.wallclock
def test_the_cli_manual_steps_read_the_confirmation_from_stdin():
    emu, _plant = emulator()
    del _plant
    try:
        proc = run("bringup", emu.path, "home", "--channels", "1", *TOLERANT, stdin="n\n")
        assert proc.returncode == 1, proc.stdout + proc.stderr
        assert "home: ABORTED: the manual homing was not confirmed" in proc.stdout
        proc = run("bringup", emu.path, "home", "--channels", "1", *TOLERANT, stdin="\n")
        assert proc.returncode == 0 and "home: done" in proc.stdout, proc.stdout
    finally:
        emu.stop()


WRONG = [
    (["bringup", "/dev/nonexistent-port", "home"], "PORT"),
    (["bringup", "{port}", "fly"], "step"),
    (["bringup", "{port}", "home", "--channels", "13"], "--channels"),
    (["bringup", "{port}", "home", "--watchdog-ms", "5"], "--watchdog-ms"),
    (["bringup", "{port}", "home", "--out", "c.toml"], "--out"),
    (["bringup", "{port}", "tare", "--out", "/nonexistent/dir/c.toml"], "--out"),
    (["emulate", "--port", "{port}", "--air-ml", "9"], "--air-ml"),
    (["bringup", "{port}", "{port}", "home"], "PORT"),
    (["bringup", "{port}", "home", "--channels", "1,1"], "--channels"),
    (["bringup", "{port}", "home", "--channels", "three"], "--channels"),
]


@pytest.mark.wallclock
@pytest.mark.parametrize(("argv", "option"), WRONG, ids=[" ".join(a) for a, _ in WRONG])
def test_a_wrong_input_is_one_line_with_status_2_and_moves_nothing(argv, option, tmp_path):
    emu, _plant = emulator(home_switch=True)
    del _plant
    try:
        before = truth(emu)["plunger_ml"]
        args = [a.replace("{port}", emu.path) for a in argv]
        proc = subprocess.run(
            [SOFTFORCE, *args], capture_output=True, text=True, timeout=60, cwd=tmp_path
        )
        assert proc.returncode == 2, (proc.returncode, proc.stdout, proc.stderr)
        lines = proc.stderr.strip().splitlines()
        assert len(lines) == 1 and option in lines[0], proc.stderr
        assert "Traceback" not in proc.stderr
        assert truth(emu)["plunger_ml"] == before
        assert list(tmp_path.iterdir()) == []
    finally:
        emu.stop()


@pytest.mark.wallclock
@pytest.mark.parametrize(
    ("signum", "status", "why"),
    [(signal.SIGINT, 130, "interrupted (Ctrl-C)"), (signal.SIGTERM, 143, "terminated (SIGTERM)")],
)
def test_a_signal_stops_the_pumps_and_keeps_the_finished_steps_reports(signum, status, why):
    """Ctrl-C or SIGTERM mid-way through priming: the host stops the pumps itself (they are at
    zero within 0.5 s of the signal, where the device watchdog, set to its longest, 1 s, would
    take a second after the host's last frame), says why, and keeps the reports of the steps
    it finished."""
    emu, _plant = emulator(home_switch=True, reservoir_valve=True, air_ml=0.3)
    del _plant
    try:
        proc = subprocess.Popen(
            [SOFTFORCE, "bringup", emu.path, "all", "--channels", "1", *TOLERANT],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        lines: list[str] = []
        deadline = time.monotonic() + 60
        assert proc.stdout is not None
        while time.monotonic() < deadline:
            line = proc.stdout.readline()
            lines.append(line)
            if line.startswith("  prime cycle 1") or not line:
                break
        assert any(line.startswith("  prime cycle 1") for line in lines), lines
        proc.send_signal(signum)  # in the middle of priming cycle 2
        stopped_after = wait_for(lambda: not np.any(emu.pump_flow_ml_s()), 3.0)
        out, err = proc.communicate(timeout=30)
        text = "".join(lines) + out
        assert proc.returncode == status, (text, err)
        assert "home: done" in text and "tare: done" in text, text
        assert f"prime: ABORTED: {why}" in text, text
        assert f"{why}; the pumps were stopped" in err, err
        assert stopped_after is not None and stopped_after < 0.5, stopped_after

    finally:
        emu.stop()


@pytest.mark.wallclock
def test_calibrate_keeps_a_tare_already_in_its_out_file(tmp_path):
    out = tmp_path / "cal.toml"
    bu.save_tare(out, [0.0])
    proc = run("calibrate", "--plant", "sim-sfa", "--out", str(out), "--points", "3")
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "the tare of" in proc.stdout
    assert Path(out).read_text().count("[tare]") == 1
    assert Calibration.from_toml(out).pressure_offset_kpa.tolist() == [0.0]
