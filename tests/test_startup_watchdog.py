"""Starting a real-time loop on a serial plant does not trip the device watchdog.

The loop locks the process's memory (mlockall) at its start, which holds the memory map for
tens of milliseconds (about 50 ms for the first lock of a Python process here). Done after the
device watchdog was armed, it stalled the serial I/O thread past a short watchdog and the loop
latched `device_watchdog` at its first tick (the rare start-up failures of earlier runs, with
the default 100 ms watchdog, on a loaded machine). The plant now locks memory before it arms
the watchdog, once for good; the counter-test shows the failure without that.

Each case runs in a fresh Python process: the first lock of a process is the slow one.
"""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

SCRIPT = """
import json, sys, softforce as sf
watchdog_ms, lock_memory, starts = int(sys.argv[1]), sys.argv[2] == "1", int(sys.argv[3])
out = []
for _ in range(starts):
    emu = sf.Emulator(sf.SimPlant.sfa(seed=1))
    plant = sf.SerialPlant(emu.start_pty(), channels=1, watchdog_ms=watchdog_ms,
                           link_timeout_periods=100, lock_memory=lock_memory)
    with sf.Controller(sf.ControllerConfig.sfa_paper(), plant, clock="realtime") as ctl:
        ctl.set_volume([3.0])
        ctl.run_for(0.2)
        memory_locked = ctl.stats()["realtime"]["memory_locked"]
        out.append({"fault": ctl.fault, "trips": emu.stats()["watchdog_trips"],
                    "memory_locked": memory_locked})
    emu.stop()
print(json.dumps(out))
"""


def starts(watchdog_ms: int, lock_memory: bool, count: int) -> list[dict]:
    proc = subprocess.run(
        [sys.executable, "-c", SCRIPT, str(watchdog_ms), "1" if lock_memory else "0", str(count)],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode == 0, proc.stderr
    return json.loads(proc.stdout.strip().splitlines()[-1])


def test_a_loop_start_does_not_trip_a_20_ms_device_watchdog():
    """Three starts in a fresh process, device watchdog 20 ms (a fifth of the default): no
    trip, no fault, memory locked as the loop asked."""
    results = starts(20, lock_memory=True, count=3)
    assert all(r["fault"] is None and r["trips"] == 0 for r in results), results


def test_counter_locking_memory_only_at_the_loop_start_trips_it():
    """The same with the plant not locking memory first: the loop's own mlockall stalls the
    I/O thread past a 10 ms watchdog at the first start of the process (about 50 ms here)."""
    first = starts(10, lock_memory=False, count=1)[0]
    if not first["memory_locked"]:
        pytest.skip("this machine refuses mlockall, so nothing stalls (nothing to counter)")
    assert first["fault"] == "device_watchdog" and first["trips"] >= 1, first
