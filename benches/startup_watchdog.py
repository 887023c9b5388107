"""How often a real-time loop's start trips a short device watchdog, with and without the
serial plant locking memory before it arms the watchdog (`SerialPlant(lock_memory=...)`).

Each trial is a fresh Python process (the first mlockall of a process is the slow one) that
holds BALLAST MB, opens an emulated pump on a pty with a WATCHDOG ms watchdog and starts a
real-time controller on it. Prints the trips out of the trials for both orders.

    python benches/startup_watchdog.py --trials 20 --watchdog-ms 20 --ballast-mb 1024
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from test_startup_watchdog import SCRIPT  # noqa: E402  (the test's own trial, run many times)


def trial(watchdog_ms: int, lock_memory: bool, ballast_mb: int) -> bool:
    argv = [str(watchdog_ms), "1" if lock_memory else "0", "1", str(ballast_mb)]
    proc = subprocess.run(
        [sys.executable, "-c", SCRIPT, *argv], capture_output=True, text=True, timeout=60
    )
    result = json.loads(proc.stdout.strip().splitlines()[-1])[0]
    return result["trips"] > 0 or result["fault"] == "device_watchdog"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--trials", type=int, default=20)
    parser.add_argument("--watchdog-ms", type=int, default=20)
    parser.add_argument("--ballast-mb", type=int, default=1024)
    args = parser.parse_args()
    print(
        f"{args.trials} fresh processes each, {args.ballast_mb} MB held, watchdog "
        f"{args.watchdog_ms} ms"
    )
    for lock_memory, label in (
        (False, "lock at the loop's start (before)"),
        (True, "lock before arming the watchdog (now)"),
    ):
        trips = sum(
            trial(args.watchdog_ms, lock_memory, args.ballast_mb) for _ in range(args.trials)
        )
        print(f"| {label} | {trips} of {args.trials} starts tripped the watchdog |")


if __name__ == "__main__":
    main()
