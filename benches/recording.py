"""Recording throughput: the real-time loop at 1 kHz recorded to MCAP for N minutes, with a busy
Python thread holding the GIL throughout.

    python benches/recording.py --minutes 10      # the figures in docs/performance.md
    python benches/recording.py --minutes 60      # the 1-hour run
    python benches/recording.py --minutes 1       # a smoke run

The simulated SEE on the real-time clock (``rate_hz=1000``) in force control against a clamp,
recorded with ``Controller.record``. Meanwhile a second Python thread computes in pure Python
without pause (it holds the GIL except for the interpreter's 5 ms switches), and the main thread
drains ``telemetry()`` only every ``--drain-s`` seconds (default 30 s; the default
``telemetry_capacity`` of 65536 records lasts 65 s at 1 kHz, so ``--drain-s 120`` makes
``telemetry()`` drop the oldest records, while the recorder, fed by the loop itself, must not).

It prints: ticks run, skipped slots, records written and dropped by the recorder beside
``stats()["telemetry_dropped"]``, the file's size, the throughput (records/s and MB/s of
payload), and the recorder's capacity: the same recording on the virtual clock, where the loop
waits for the recorder, so records/s there is what the recorder thread sustains. With
``--verify`` (default on) it then streams the file back and checks that the ticks are
consecutive from the first to the last (no record lost between them). Exit status 1 when a
record was dropped or missing.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import threading
import time
from pathlib import Path

import softforce as sf


def busy(stop: threading.Event, spins: list[int]) -> None:
    """Pure-Python work holding the GIL: what a script's analysis or a GUI does."""
    while not stop.is_set():
        sum(i * i for i in range(100_000))
        spins[0] += 1


def verify(path: Path) -> tuple[int, int, int]:
    """Stream /telemetry back: (records, first tick, ticks missing between first and last)."""
    from mcap.reader import make_reader

    count, first, last = 0, None, None
    with open(path, "rb") as f:
        for _schema, _channel, message in make_reader(f).iter_messages(
            topics=["/telemetry"], log_time_order=False
        ):
            tick = json.loads(message.data)["tick"]
            if first is None:
                first = tick
            last = tick
            count += 1
    if first is None:
        return 0, 0, 0
    return count, first, (last - first + 1) - count


def capacity(path: Path, seconds: float) -> tuple[int, float]:
    """The virtual clock recorded: the loop waits for the recorder, so this is its rate."""
    cfg = sf.ControllerConfig.see_paper()
    cfg.rate_hz = 1000.0
    with sf.Controller(cfg, sf.SimPlant.see(seed=2)) as ctl:
        ctl.set_volume([3.0, 3.0, 3.0])
        start = time.perf_counter()
        with ctl.record(path) as rec:
            ctl.run_for(seconds)
        wall = time.perf_counter() - start
        ctl.telemetry()
    return rec.stats()["records"], wall


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--minutes", type=float, default=10.0, help="run length (default 10)")
    parser.add_argument(
        "--drain-s", type=float, default=30.0, help="telemetry() every S seconds (default 30)"
    )
    parser.add_argument("--out", help="the .mcap to write (default: a temporary file, removed)")
    parser.add_argument("--no-verify", action="store_true", help="skip reading the file back")
    args = parser.parse_args()
    if not args.minutes > 0:
        parser.error("--minutes must be > 0")
    folder = None
    if args.out:
        path = Path(args.out)
    else:
        folder = tempfile.TemporaryDirectory(prefix="softforce-recording-")
        path = Path(folder.name) / "bench.mcap"

    cfg = sf.ControllerConfig.see_paper()
    cfg.rate_hz = 1000.0
    stop = threading.Event()
    spins = [0]
    worker = threading.Thread(target=busy, args=(stop, spins), name="busy-python")
    seconds = args.minutes * 60.0
    drained = 0
    print(
        f"# softforce recording bench: SEE, real-time clock at {cfg.rate_hz:g} Hz, "
        f"{args.minutes:g} min, busy Python thread on, telemetry() every {args.drain_s:g} s; "
        f"{os.cpu_count()} CPUs, load {os.getloadavg()[0]:.2f}; {path}"
    )
    with sf.Controller(cfg, sf.SimPlant.see(seed=1), clock="realtime") as ctl:
        ctl.set_volume([3.0, 3.0, 3.0])
        ctl.run_for(2.0)
        ctl.sim.clamp()
        ctl.set_force([0.0, 0.0, 5.0])
        drained += len(ctl.telemetry())
        worker.start()
        start = time.perf_counter()
        try:
            with ctl.record(path) as rec:
                end = start + seconds
                next_report = start + 60.0
                while (now := time.perf_counter()) < end:
                    ctl.run_for(min(args.drain_s, end - now))
                    drained += len(ctl.telemetry())
                    if time.perf_counter() >= next_report:
                        next_report += 60.0
                        s = rec.stats()
                        print(
                            f"  {time.perf_counter() - start:6.0f} s: {s['records']} records, "
                            f"{s['dropped']} dropped, telemetry_dropped "
                            f"{ctl.stats()['telemetry_dropped']}",
                            flush=True,
                        )
                recording_s = time.perf_counter() - start
                ticks_before_stop = ctl.stats()["ticks"]
            rec_stats = rec.stats()
        finally:
            stop.set()
            worker.join()
        stats = ctl.stats()
        realtime = stats["realtime"]
    size_mb = path.stat().st_size / 1e6
    records = rec_stats["records"]
    print(f"ticks run (whole loop)        {stats['ticks']}  (skipped slots {stats['skipped']})")
    granted = f"fifo {realtime['fifo_priority']}, refused {realtime['refused']}"
    print(f"realtime granted              {granted}")
    print(f"recorded records              {records}")
    print(f"dropped by the recorder       {rec_stats['dropped']}")
    print(f"telemetry_dropped (telemetry()) {stats['telemetry_dropped']}  (drained {drained})")
    print(f"busy thread iterations        {spins[0]}")
    print(
        f"throughput                    {records / recording_s:.0f} records/s, "
        f"{rec_stats['payload_bytes'] / recording_s / 1e6:.2f} MB/s payload; file {size_mb:.1f} MB "
        f"({size_mb * 1e6 / max(records, 1):.0f} B/record)"
    )
    ok = rec_stats["dropped"] == 0 and rec_stats["error"] is None
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        meta = {m.name: m.metadata for m in make_reader(f).iter_metadata()}
    first_tick = int(meta["softforce.recording"]["first_tick"])
    # every tick from the recording's start to its stop (the loop may tick once more meanwhile)
    expected = ticks_before_stop - first_tick
    print(f"ticks while recording         >= {expected} (from tick {first_tick})")
    ok = ok and records >= expected
    n, wall = capacity(path.with_name("capacity.mcap"), 60.0)
    print(f"recorder capacity (virtual)   {n / wall:.0f} records/s ({n} records in {wall:.2f} s)")
    path.with_name("capacity.mcap").unlink()
    if not args.no_verify:
        count, first, missing = verify(path)
        print(f"read back                     {count} records from tick {first}, {missing} missing")
        ok = ok and count == records and missing == 0
    if folder is not None:
        folder.cleanup()
    print("PASS: no record lost" if ok else "FAIL: records lost")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
