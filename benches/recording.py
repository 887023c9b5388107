"""Recording sizes and throughput. First the sizes: the same SEE run at 250 Hz recorded in each
encoding x compression, bytes per record and MB per hour side by side. Then the throughput: the
real-time loop at 1 kHz recorded to MCAP for N minutes, with a busy Python thread holding the
GIL throughout.

    python benches/recording.py --sizes-only      # the size table in docs/recording.md
    python benches/recording.py --sizes-only --sizes-clock realtime --sizes-s 60
                                                  # the same on the real-time clock (~7 min)
    python benches/recording.py --minutes 10      # the figures in docs/performance.md
    python benches/recording.py --minutes 60      # the 1-hour run
    python benches/recording.py --minutes 1       # a smoke run

The size run: the simulated SEE (seed 1) on the virtual clock at 250 Hz, 10 s settling in
volume hold, then clamped in force control at 5 N, recorded for ``--sizes-s`` seconds of robot
time (default 120 s: 30 000 records) in each of the six formats. Bytes per record is the whole
file (chunks, indexes, schemas, metadata) over the records; MB per hour is that at 250 records a
second. The virtual clock records no lateness or compute time (0, which protobuf leaves out);
``--sizes-clock realtime`` records the same run on the real-time clock instead (slower: the run
takes its robot time six times over).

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
import os
import sys
import tempfile
import threading
import time
from pathlib import Path

import softforce as sf
from softforce.recording import summarise


def busy(stop: threading.Event, spins: list[int]) -> None:
    """Pure-Python work holding the GIL: what a script's analysis or a GUI does."""
    while not stop.is_set():
        sum(i * i for i in range(100_000))
        spins[0] += 1


def verify(path: Path) -> tuple[int, int, int]:
    """Stream /telemetry back: (records, first tick, ticks missing between first and last)."""
    s = summarise(path)
    if not s["records"]:
        return 0, 0, 0
    return s["records"], s["first_tick"], s["ticks_missing"]


TARGET_MB_PER_HOUR = 60.0  # issue 25: at most this at 250 Hz on the SEE
SIZE_RATE_HZ = 250.0


def record_sizes(folder: Path, seconds: float, clock: str) -> list[tuple[str, str, int, int]]:
    """The size run in every format: (encoding, compression, records, file bytes) each."""
    from softforce.recording import COMPRESSIONS, ENCODINGS

    out = []
    for encoding in ENCODINGS:
        for compression in COMPRESSIONS:
            cfg = sf.ControllerConfig.see_paper()
            cfg.rate_hz = SIZE_RATE_HZ
            path = folder / f"size-{encoding}-{compression}.mcap"
            with sf.Controller(cfg, sf.SimPlant.see(seed=1), clock=clock) as ctl:
                ctl.set_volume([3.0, 3.0, 3.0])
                ctl.run_for(10.0)
                ctl.sim.clamp()
                ctl.set_force([0.0, 0.0, 5.0])
                with ctl.record(path, encoding=encoding, compression=compression) as rec:
                    for _ in range(int(seconds // 10)):
                        ctl.run_for(10.0)
                        ctl.telemetry()  # the real-time clock's buffer stays bounded
                records = rec.stats()["records"]
            out.append((encoding, compression, records, path.stat().st_size))
            path.unlink()
    return out


def print_sizes(rows: list[tuple[str, str, int, int]]) -> None:
    """The table: bytes per record and MB per hour per format, and against the target."""
    print(
        f"{'encoding':10s} {'compression':12s} {'records':>8s} {'file MB':>8s} "
        f"{'B/record':>9s} {'MB/hour':>8s}  vs JSON uncompressed"
    )
    base = next(b / n for e, c, n, b in rows if (e, c) == ("json", "none"))
    for encoding, compression, records, size in rows:
        per_record = size / records
        per_hour = per_record * SIZE_RATE_HZ * 3600 / 1e6
        mark = "  <= target" if per_hour <= TARGET_MB_PER_HOUR else ""
        print(
            f"{encoding:10s} {compression:12s} {records:8d} {size / 1e6:8.2f} "
            f"{per_record:9.1f} {per_hour:8.1f}  {base / per_record:5.1f}x smaller{mark}"
        )
    print(f"target: at most {TARGET_MB_PER_HOUR:g} MB/hour at {SIZE_RATE_HZ:g} Hz")


def rss_mb() -> float:
    """This process's resident memory (VmRSS), MB."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def added_rss_mb(path: Path | None, seconds: float) -> tuple[int, float, float]:
    """The SEE at 1 kHz on the virtual clock for ``seconds``, recorded to ``path`` (or not):
    (records written, wall s of the run, RSS at its end over RSS before it, MB)."""
    cfg = sf.ControllerConfig.see_paper()
    cfg.rate_hz = 1000.0
    with sf.Controller(cfg, sf.SimPlant.see(seed=2)) as ctl:
        ctl.set_volume([3.0, 3.0, 3.0])
        ctl.run_for(1.0)
        ctl.telemetry()
        before_mb = rss_mb()
        start = time.perf_counter()
        if path is None:
            ctl.run_for(seconds)
            return 0, time.perf_counter() - start, rss_mb() - before_mb
        with ctl.record(path) as rec:
            ctl.run_for(seconds)
            added_mb = rss_mb() - before_mb
        wall = time.perf_counter() - start
        ctl.telemetry()
    return rec.stats()["records"], wall, added_mb


def capacity(path: Path, seconds: float) -> tuple[int, float, float]:
    """The virtual clock recorded: the loop waits for the recorder, so this is its rate. And
    the resident memory the recorder costs: the recorded run's added RSS less the same run's
    unrecorded (which holds the same telemetry() buffer)."""
    _, _, unrecorded_mb = added_rss_mb(None, seconds)
    records, wall, recorded_mb = added_rss_mb(path, seconds)
    return records, wall, recorded_mb - unrecorded_mb


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--minutes", type=float, default=10.0, help="run length (default 10)")
    parser.add_argument(
        "--drain-s", type=float, default=30.0, help="telemetry() every S seconds (default 30)"
    )
    parser.add_argument("--out", help="the .mcap to write (default: a temporary file, removed)")
    parser.add_argument("--no-verify", action="store_true", help="skip reading the file back")
    parser.add_argument(
        "--sizes-s", type=float, default=120.0, help="robot seconds per format (default 120)"
    )
    parser.add_argument(
        "--sizes-clock", choices=("virtual", "realtime"), default="virtual", help="of the size run"
    )
    parser.add_argument(
        "--sizes-only", action="store_true", help="the size table only, not the 1 kHz run"
    )
    args = parser.parse_args()
    if not args.sizes_s >= 10:
        parser.error("--sizes-s must be >= 10")
    if not args.minutes > 0:
        parser.error("--minutes must be > 0")
    folder = None
    if args.out:
        path = Path(args.out)
    else:
        folder = tempfile.TemporaryDirectory(prefix="softforce-recording-")
        path = Path(folder.name) / "bench.mcap"

    print(
        f"# softforce recording sizes: SEE, {args.sizes_clock} clock at {SIZE_RATE_HZ:g} Hz, "
        f"force control at 5 N against a clamp, {args.sizes_s:g} s per format"
    )
    print_sizes(record_sizes(path.parent, args.sizes_s, args.sizes_clock))
    if args.sizes_only:
        if folder is not None:
            folder.cleanup()
        return 0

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
    n, wall, added_mb = capacity(path.with_name("capacity.mcap"), 60.0)
    print(f"recorder capacity (virtual)   {n / wall:.0f} records/s ({n} records in {wall:.2f} s)")
    print(f"recorder resident memory      +{added_mb:.0f} MB (RSS, recorded run over unrecorded)")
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
