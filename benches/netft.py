"""The reference force/torque sensor's alignment on the serial plant: the SFA on a pty (pump
emulator) with the emulated Net F/T on its bench, the loop on the real-time clock, for N seconds.

    python benches/netft.py --seconds 60      # the figures quoted in docs/netft.md
    python benches/netft.py --seconds 5       # a smoke run
    python benches/netft.py --outages 5       # silence and recovery (docs/netft.md)

It prints, beside the bound the alignment rule states (half a record period at the stream
rate, before network jitter and the pump clock mapping's error): the ticks run, the fraction
whose reference was valid, ``stale_reads``, and the mean and largest distance between each
pump sample's time and the receive time of the sensor sample used; and the link's counters
(records, lost, reordered). Exit status 1 when a tick's reference was not the bench's load.

``--outages N`` instead powers the emulated box off for ``--off-s`` seconds (default 2) and on
again as rebooted, N times, with ``sf.NetFT`` reading it and no loop: how long ``available``
took to go False after each power-off and True after each power-on, and the client's start
requests. Exit status 1 when it did not come back within 5 s.
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np

import softforce as sf


def wait_until(condition, timeout_s: float) -> float | None:
    """Seconds until ``condition()`` held, polled every ms; None after ``timeout_s``."""
    start = time.monotonic()
    while not condition():
        if time.monotonic() - start > timeout_s:
            return None
        time.sleep(0.001)
    return time.monotonic() - start


def outages(count: int, off_s: float, rate_hz: int) -> int:
    """The box off for ``off_s`` and on again, ``count`` times: the client's flips, in ms."""
    emu = sf.Emulator(sf.SimPlant.sfa(seed=1))
    emu.start_pty()  # the box is served beside a running pump emulator
    address = emu.serve_netft(rate_hz=rate_hz)
    sensor = sf.NetFT(address, http_port=emu.netft_http_port())
    print(f"netft outages: {count} x {off_s:g} s off, {rate_hz} Hz stream, silence_ms 100")
    offs, ons, failed = [], [], 0
    try:
        for i in range(count):
            wait_until(lambda: sensor.available, 5.0)
            restarts = sensor.stats()["restarts"]
            emu.netft_power(False)
            off = wait_until(lambda: not sensor.available, 5.0)
            time.sleep(max(0.0, off_s - (off or 0.0)))
            emu.netft_power(True)
            on = wait_until(lambda: sensor.available, 5.0)
            if off is None or on is None:
                failed += 1
                print(f"  outage {i + 1}: no flip within 5 s ({sensor.stats()})", file=sys.stderr)
                continue
            offs.append(1000 * off)
            ons.append(1000 * on)
            sent = sensor.stats()["restarts"] - restarts
            print(
                f"  outage {i + 1}: available False {1000 * off:6.1f} ms after the power-off, "
                f"True {1000 * on:6.1f} ms after the power-on; {sent} start requests"
            )
    finally:
        sensor.stop()
        emu.stop()
    if offs:
        print(f"  False after {min(offs):.1f} to {max(offs):.1f} ms (silence_ms 100)")
        print(f"  True after {min(ons):.1f} to {max(ons):.1f} ms (the back-off caps at 1000 ms)")
    return 1 if failed else 0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--rate-hz", type=int, default=1000, help="the Net F/T's stream rate")
    ap.add_argument("--outages", type=int, default=0, help="power the box off N times instead")
    ap.add_argument("--off-s", type=float, default=2.0, help="each outage's length (default 2)")
    args = ap.parse_args()
    if args.outages > 0:
        return outages(args.outages, args.off_s, args.rate_hz)
    emu = sf.Emulator(sf.SimPlant.sfa(seed=1))
    path = emu.start_pty()
    address = emu.serve_netft(rate_hz=args.rate_hz)
    emu.sim.set_load(2.0)
    sensor = sf.NetFT(address, http_port=emu.netft_http_port())
    plant = sf.SerialPlant(path, channels=1, link_timeout_periods=62, force_sensor=sensor)
    wrong = 0
    ticks = valid = 0
    start = time.perf_counter()
    with sf.Controller(sf.ControllerConfig.sfa_paper(), plant, clock="realtime") as ctl:
        ctl.set_volume([3.0])
        while time.perf_counter() - start < args.seconds:
            ctl.run_for(1.0)
            f = ctl.telemetry()["force_true_n"][:, 0]
            ok = np.isfinite(f)
            ticks += len(f)
            valid += int(ok.sum())
            wrong += int(np.count_nonzero(f[ok] != 2.0))
    s, e = sensor.stats(), emu.netft_stats()
    emu.stop()
    bound_us = 0.5e6 / args.rate_hz
    print(f"netft alignment, {args.seconds:g} s at {args.rate_hz} Hz (loop 250 Hz, serial SFA)")
    print(f"  ticks                     {ticks}")
    print(
        f"  reference valid           {valid / max(ticks, 1):.4%}  (stale_reads {s['stale_reads']})"
    )
    mean, top = s["align_mean_us"], s["align_max_us"]
    print(f"  |t_pump - t_sensor| mean  {mean:8.1f} us   bound {bound_us:.0f} us + jitter")
    print(f"  |t_pump - t_sensor| max   {top:8.1f} us   staleness 10000 us")
    print(
        f"  records                   {s['accepted']} accepted, {s['lost']} lost, "
        f"{s['reordered']} reordered (emulator sent {e['records_sent']})"
    )
    print(f"  sensor thread SCHED_FIFO  {s['fifo_priority']}")
    if wrong:
        print(f"  {wrong} ticks had a reference other than the 2 N load", file=sys.stderr)
    return 1 if wrong else 0


if __name__ == "__main__":
    sys.exit(main())
