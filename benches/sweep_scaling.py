"""Sweep scaling: `softforce sweep` wall time for 1 to N robots, on the local process pool and
on a Dask LocalCluster, through the real console script.

    python benches/sweep_scaling.py                       # the table in docs/performance.md
    python benches/sweep_scaling.py --plants 1 2 --repeats 1 --hold-s 2.5   # a smoke run

For each N it runs `softforce sweep EXPERIMENT --plants N --variation 0.25 --quiet --json`
``--repeats`` times on each engine and prints the median of two figures: the sweep's own wall
time (from the JSON: engine start-up, every robot, the results) and the whole command's (the
interpreter and imports too). The engines: the local pool with one worker (the serial
baseline) and with one per core, and a LocalCluster of one single-threaded worker process
per core, started once beforehand (its start-up is reported apart). Last, one run of
`softforce experiment see-steps`: the virtual clock's speed on the SEE ("Nx real time").
Needs the 'sweep' extra: pip install ".[sweep]".
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import statistics
import subprocess
import tempfile
import time
from pathlib import Path

SOFTFORCE = shutil.which("softforce") or "softforce"


def timed_sweep(args: list[str]) -> tuple[float, float, float]:
    """(sweep wall s, command wall s, simulated s) of one `softforce sweep` run."""
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "sweep.json"
        start = time.perf_counter()
        subprocess.run(
            [SOFTFORCE, "sweep", *args, "--quiet", "--allow-faults", "--json", str(out)],
            check=True,
            capture_output=True,
        )
        total = time.perf_counter() - start
        data = json.loads(out.read_text())
    return data["wall_s"], total, sum(r["simulated_s"] for r in data["records"])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--experiment", default="see-steps")
    parser.add_argument("--plants", type=int, nargs="+", default=[1, 2, 4, 8, 16])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--hold-s", default="6")
    args = parser.parse_args()
    from distributed import LocalCluster

    cores = len(os.sched_getaffinity(0))
    base = [args.experiment, "--variation", "0.25", "--hold-s", args.hold_s]
    start = time.perf_counter()
    with LocalCluster(
        n_workers=cores, threads_per_worker=1, processes=True, dashboard_address=":0"
    ) as cluster:
        cluster_s = time.perf_counter() - start
        engines = {
            "pool, 1 worker": ["--workers", "1"],
            f"pool, {cores} workers": ["--workers", str(cores)],
            f"LocalCluster, {cores} x 1 thread": ["--scheduler", cluster.scheduler_address],
        }
        print(f"# {cores} cores; LocalCluster started in {cluster_s:.2f} s (not counted below)")
        print(f"# softforce sweep {' '.join(base)} --plants N; median of {args.repeats} runs")
        print("# each cell: sweep wall s / whole command s; robot-s = simulated s per wall s")
        print("| N | " + " | ".join(engines) + " |")
        print("|---|" + "---|" * len(engines))
        for n in args.plants:
            cells = []
            for extra in engines.values():
                runs = [
                    timed_sweep([*base, "--plants", str(n), *extra]) for _ in range(args.repeats)
                ]
                sweep_s = statistics.median(r[0] for r in runs)
                total_s = statistics.median(r[1] for r in runs)
                speed = runs[0][2] / sweep_s
                cells.append(f"{sweep_s:.2f} / {total_s:.2f} ({speed:.0f}x)")
            print(f"| {n} | " + " | ".join(cells) + " |")
    proc = subprocess.run(
        [SOFTFORCE, "experiment", "see-steps", "--quiet", "--allow-faults"],
        check=False,
        capture_output=True,
        text=True,
    )
    speed = re.search(
        r"\n(\d+) ticks, ([\d.]+) s simulated in ([\d.]+) s wall \((\d+)x", proc.stdout
    )
    if speed:
        ticks, sim, wall, ratio = speed.groups()
        print(
            f"# one SEE run (softforce experiment see-steps): {ticks} ticks, {sim} s simulated "
            f"in {wall} s wall: {ratio}x real time, {float(wall) / int(ticks) * 1e6:.1f} us a tick"
        )


if __name__ == "__main__":
    main()
