"""Soak: the real-time loop over the emulated serial link for N minutes, faults on a schedule.

    python benches/soak.py --minutes 10      # the figures in docs/safety.md
    python benches/soak.py --minutes 1       # a smoke run

The simulated SFA behind the device emulator on a pseudo-terminal pair (the real serial path),
the host on the real-time clock in force control against a clamp, with every 10th device frame
corrupted throughout. Every cycle of 12 s injects, in turn, one fault from the outside and then
clears it as a user would:

  cut     the device hears and says nothing for 0.3 s (a cut cable): link_lost or
          device_watchdog; clear_fault() reconnects and re-arms
  estop   Controller.estop() from a second Python thread
  reset   Emulator.reset(): the device reboots (volumes zero, watchdog unarmed): device_reset
  starve  nobody reads telemetry for the whole cycle (the bound on held records must hold)

It prints one table: ticks, skipped slots, overruns, faults latched and cleared by kind, frames
bad, records read and dropped (capacity 2000 records: a starved cycle drops the oldest), and
resident memory at the start, after the first round of faults and at the end. Memory must stay
flat after that round (within 5 MB): telemetry held for Python is bounded by telemetry_capacity
whatever the script does. The exit code is 1 when it grew.
"""

from __future__ import annotations

import argparse
import collections
import sys
import threading
import time

import softforce as sf

CYCLE_S = 12.0
SCHEDULE = ["cut", "estop", "reset", "starve"]


def rss_mb() -> float:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    return float("nan")


def wait_for(condition, timeout_s: float) -> bool:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if condition():
            return True
        time.sleep(0.002)
    return False


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--minutes", type=float, default=10.0)
    args = parser.parse_args()
    if not args.minutes > 0:
        parser.error("--minutes must be > 0")

    emu = sf.Emulator(sf.SimPlant.sfa(seed=1), corrupt_every_n_frames=10)
    path = emu.start_pty()
    cfg = sf.ControllerConfig.sfa_paper()
    cfg.telemetry_capacity = 2_000  # 8 s at 250 Hz: a starved 12 s cycle must drop and count
    plant = sf.SerialPlant(path, channels=1, link_timeout_periods=10)
    latched: collections.Counter[str] = collections.Counter()
    cleared: collections.Counter[str] = collections.Counter()
    records = 0
    clear_errors: list[str] = []
    rss_initial = rss_start = rss_end = float("nan")
    end_at = time.monotonic() + args.minutes * 60
    with sf.Controller(cfg, plant, clock="realtime") as ctl:

        def recover() -> None:
            fault = ctl.fault
            if fault is None:
                return
            latched[fault] += 1
            for _ in range(3):  # a reconnect right after a reboot may need a second try
                try:
                    ctl.clear_fault()
                    break
                except sf.SerialError as e:
                    clear_errors.append(str(e))
            if wait_for(lambda: ctl.fault is None, 1.0):
                cleared[fault] += 1
            if fault == "device_reset":
                # the rebooted device's counters restarted at 0: volume hold and force control
                # are refused until they are zeroed (protocol v3, docs/protocol.md §10 step 8)
                ctl.zero_volumes()
            ctl.set_volume([3.0])
            ctl.run_for(1.0)
            emu.sim.clamp()
            ctl.set_force([3.0])

        ctl.set_volume([3.0])
        ctl.run_for(1.5)
        emu.sim.clamp()
        ctl.set_force([3.0])
        ctl.run_for(2.0)
        records += len(ctl.telemetry())
        rss_initial = rss_mb()
        cycle = 0
        while time.monotonic() < end_at:
            kind = SCHEDULE[cycle % len(SCHEDULE)]
            cycle += 1
            started = time.monotonic()
            emu.sim.release()
            if kind == "cut":
                emu.cut(0.3)
            elif kind == "estop":
                threading.Thread(target=ctl.estop).start()
            elif kind == "reset":
                emu.reset()
            if kind != "starve":
                wait_for(lambda: ctl.fault is not None, 2.0)
                recover()
            while time.monotonic() - started < CYCLE_S and time.monotonic() < end_at:
                ctl.run_for(1.0)
                if ctl.fault is not None:  # an unscheduled fault: count it and go on
                    recover()
                if kind != "starve":
                    records += len(ctl.telemetry())
            if cycle == len(SCHEDULE):
                # The baseline: after one round of every fault. The first extra Python thread
                # (the e-stop's) maps an 8 MB stack, locked by mlockall(MCL_FUTURE) and kept by
                # glibc for the next threads: a one-time step, not growth.
                rss_start = rss_mb()
            print(
                f"  {time.monotonic() - end_at + args.minutes * 60:6.0f} s  cycle {cycle:3d} "
                f"{kind:6s} ticks {ctl.stats()['ticks']:7d}  rss {rss_mb():6.1f} MB",
                flush=True,
            )
        # stopped first: the records and the tick count are then read of the same, last tick
        # (a running loop can finish a tick between the two reads)
        ctl.stop()
        records += len(ctl.telemetry())
        rss_end = rss_mb()
        stats = ctl.stats()
    emu.stop()
    device = emu.stats()
    rows = [
        ("minutes", f"{args.minutes:g}"),
        ("ticks", stats["ticks"]),
        ("skipped slots / overruns", f"{stats['skipped']} / {stats['overruns']}"),
        ("faults latched", dict(latched)),
        ("faults cleared", dict(cleared)),
        ("clear_fault retries (SerialError)", len(clear_errors)),
        (
            "frames bad (host) / corrupted (device)",
            f"{stats['frames_bad']} / {device['frames_corrupted']}",
        ),
        ("device watchdog trips", device["watchdog_trips"]),
        ("records read / dropped", f"{records} / {stats['telemetry_dropped']}"),
        ("records read + dropped == ticks", records + stats["telemetry_dropped"] == stats["ticks"]),
        (
            "resident memory initial / after round 1 / end (MB)",
            f"{rss_initial:.1f} / {rss_start:.1f} / {rss_end:.1f}",
        ),
    ]
    print("\n| soak | value |\n|---|---|")
    for name, value in rows:
        print(f"| {name} | {value} |")
    if clear_errors:
        print("\nclear_fault errors:", *sorted(set(clear_errors)), sep="\n  ")
    flat = rss_end - rss_start < 5.0
    print(f"\nmemory {'flat' if flat else 'GREW'} after round 1: {rss_end - rss_start:+.1f} MB")
    return 0 if flat else 1


if __name__ == "__main__":
    sys.exit(main())
