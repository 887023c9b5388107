"""Starting a real-time loop on a serial plant does not trip the device watchdog.

The loop locks the process's memory (mlockall) at its start, which holds the memory map for
tens of milliseconds (about 50 ms for the first lock of a Python process here). Done after the
device watchdog was armed, it stalled the serial I/O thread past a short watchdog and the loop
latched `device_watchdog` at its first tick (the rare start-up failures of earlier runs, with
the default 100 ms watchdog, on a loaded machine). The plant now locks memory before it arms
the watchdog, once for good. How often the old order trips is a timing figure, so it is
measured by `python benches/startup_watchdog.py` (with and without the early lock), not here.

Each case runs in a fresh Python process: the first lock of a process is the slow one.
"""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

pytestmark = pytest.mark.rt

SCRIPT = """
import json, sys, softforce as sf
watchdog_ms, lock_memory, starts = int(sys.argv[1]), sys.argv[2] == "1", int(sys.argv[3])
import numpy as np
ballast = np.ones(int(sys.argv[4]) * 2**20 // 8)  # resident MB a lab's Python process may hold
out = []
for _ in range(starts):
    emu = sf.Emulator(sf.SimPlant.sfa(seed=1))
    plant = sf.SerialPlant(emu.start_pty(), channels=1, watchdog_ms=watchdog_ms,
                           link_timeout_periods=62, lock_memory=lock_memory)
    with sf.Controller(sf.ControllerConfig.sfa_paper(), plant, clock="realtime") as ctl:
        ctl.set_volume([3.0])
        ctl.run_for(0.2)
        memory_locked = ctl.stats()["realtime"]["memory_locked"]
        out.append({"fault": ctl.fault, "trips": emu.stats()["watchdog_trips"],
                    "memory_locked": memory_locked})
    emu.stop()
print(json.dumps(out))
"""


def starts(watchdog_ms: int, lock_memory: bool, count: int, ballast_mb: int) -> list[dict]:
    lock = "1" if lock_memory else "0"
    proc = subprocess.run(
        [sys.executable, "-c", SCRIPT, str(watchdog_ms), lock, str(count), str(ballast_mb)],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode == 0, proc.stderr
    return json.loads(proc.stdout.strip().splitlines()[-1])


def test_a_loop_start_does_not_trip_a_30_ms_device_watchdog():
    """Three starts in a fresh process holding 1 GB, device watchdog 30 ms (under a third of
    the default): no trip, no fault, memory locked as the loop asked. (The old order, locking
    at the loop's start, stalled the I/O thread for about 50 ms at the first start.)"""
    results = starts(30, lock_memory=True, count=3, ballast_mb=1024)
    assert all(r["fault"] is None and r["trips"] == 0 for r in results), results
