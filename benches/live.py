"""The live view's cost to the loop: the loop's compute per tick with the Foxglove live view off,
on without a client, and on with a client connected and subscribed to every topic, in the same
run on the same robot, side by side with the ratio to "off".

    python benches/live.py                 # 3 rounds x 3 phases x 10 s, real-time clock, 250 Hz
    python benches/live.py --seconds 20 --rounds 5 --rate-hz 1000

Real-time clock: the simulated SEE in force control against a clamp; the phases run in turn,
``--rounds`` times (off, on, on + client, off, ...), so a drift of the machine's load spreads
over all three. Compute is the loop's own figure (the telemetry's ``compute_ns``: wake to the
end of ``plant.write``), lateness its wake lateness; both per tick, over every tick of a phase.
The loop's one extra act for the view, overwriting the latest-record slot, comes after that
figure is taken (it is the record's own copy), so the bench also times it in the virtual-clock
rows: the wall time per tick of the loop running flat out (ticks granted back to back, nothing
else to wait for), off and on, which includes every instruction of the tick, that write too.

The client is a real WebSocket client (``websockets``) in a process of its own, as Foxglove
is, speaking ``foxglove.sdk.v1``; it counts the messages it receives (the messages/s column:
the JSON of 50 records a second on /force and /actuators each).
"""

from __future__ import annotations

import argparse
import math
import os
import select
import signal
import subprocess
import sys
import time

import numpy as np

import softforce as sf


def quantile(values: np.ndarray, q: float) -> float:
    v = np.sort(values)
    rank = min(max(math.ceil(q * len(v)), 1), len(v))
    return float(v[rank - 1])


CLIENT = r"""
import json, signal, sys
from websockets.sync.client import connect
stop = []
signal.signal(signal.SIGTERM, lambda *a: stop.append(1))
ws = connect(sys.argv[1], subprotocols=["foxglove.sdk.v1"], open_timeout=5).__enter__()
count = 0
while not stop:
    try:
        frame = ws.recv(timeout=0.1)
    except TimeoutError:
        continue
    except Exception:
        break
    if isinstance(frame, str):
        message = json.loads(frame)
        if message["op"] == "advertise":
            subs = [{"id": i, "channelId": c["id"]} for i, c in enumerate(message["channels"])]
            ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
    else:
        count += 1
        if count == 1:
            print("subscribed", flush=True)
print(count, flush=True)
"""


class Client:
    """A WebSocket client in its own process, as Foxglove would be: subscribes to every channel
    the server advertises and counts the messages that arrive."""

    def __init__(self, url: str) -> None:
        self.proc = subprocess.Popen(
            [sys.executable, "-c", CLIENT, url], stdout=subprocess.PIPE, text=True
        )

    def wait_subscribed(self, timeout_s: float) -> bool:
        ready, _, _ = select.select([self.proc.stdout], [], [], timeout_s)
        return bool(ready) and self.proc.stdout.readline().strip() == "subscribed"

    def close(self) -> int:
        """Stop it; the number of messages it received."""
        self.proc.send_signal(signal.SIGTERM)
        out, _ = self.proc.communicate(timeout=10)
        return int(out.split()[-1])


def realtime(args: argparse.Namespace) -> dict[str, dict[str, list]]:
    cfg = sf.ControllerConfig.see_paper()
    cfg.rate_hz = args.rate_hz
    cfg.telemetry_capacity = max(65536, int(args.rate_hz * args.seconds * 2) + 1000)
    out: dict[str, dict[str, list]] = {
        k: {"compute": [], "lateness": [], "ticks": [], "messages": [], "skipped": []}
        for k in ("off", "on", "on + client")
    }
    with sf.Controller(cfg, sf.SimPlant.see(seed=1), clock="realtime") as ctl:
        ctl.set_volume([3.0, 3.0, 3.0])
        ctl.run_for(1.0)
        ctl.sim.clamp()
        ctl.set_force([0.0, 0.0, 5.0])
        ctl.run_for(1.0)
        granted = ctl.stats()["realtime"]
        print(f"  real-time granted: {granted}")
        for r in range(args.rounds):
            for phase in out:
                view = client = None
                if phase != "off":
                    view = ctl.serve_live(port=0, rate_hz=args.live_hz)
                if phase == "on + client":
                    client = Client(view.url)
                    if not client.wait_subscribed(5.0):
                        raise SystemExit("the client got no message within 5 s")
                ctl.telemetry()
                skipped0 = ctl.stats()["skipped"]
                ctl.run_for(args.seconds)
                tel = ctl.telemetry()
                skipped = ctl.stats()["skipped"] - skipped0
                messages = client.close() if client else 0
                if view:
                    view.stop()
                row = out[phase]
                row["compute"].append(tel["compute_ns"])
                row["lateness"].append(tel["lateness_ns"])
                row["ticks"].append(len(tel))
                row["messages"].append(messages)
                row["skipped"].append(skipped)
                print(
                    f"  round {r + 1} {phase:12s} {len(tel):6d} ticks, compute p50 "
                    f"{np.median(tel['compute_ns']) / 1e3:6.2f} us, {skipped} slots skipped, "
                    f"{messages} messages received"
                )
    return out


def virtual(args: argparse.Namespace) -> dict[str, float]:
    """ns per tick of the loop flat out on the virtual clock, off and on (best of rounds)."""
    cfg = sf.ControllerConfig.see_paper()
    best = {"off": float("inf"), "on": float("inf"), "on + client": float("inf")}
    seconds = args.virtual_ticks / cfg.rate_hz
    cfg.telemetry_capacity = args.virtual_ticks + 1000
    with sf.Controller(cfg, sf.SimPlant.see(seed=1)) as ctl:
        ctl.set_volume([3.0, 3.0, 3.0])
        ctl.run_for(1.0)
        ctl.telemetry()
        for _ in range(args.rounds):
            for phase in best:
                view = client = None
                if phase != "off":
                    view = ctl.serve_live(port=0, rate_hz=args.live_hz)
                if phase == "on + client":
                    client = Client(view.url)
                    ctl.run_for(0.004)
                    if not client.wait_subscribed(5.0):
                        raise SystemExit("the client got no message within 5 s")
                t0 = time.perf_counter()
                ctl.run_for(seconds)
                wall = time.perf_counter() - t0
                ctl.telemetry()
                if client:
                    client.close()
                if view:
                    view.stop()
                best[phase] = min(best[phase], wall / args.virtual_ticks * 1e9)
    return best


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seconds", type=float, default=10.0, help="per phase (default 10)")
    parser.add_argument("--rounds", type=int, default=3, help="rounds of the phases (default 3)")
    parser.add_argument("--rate-hz", type=float, default=250.0, help="loop rate (default 250)")
    parser.add_argument("--live-hz", type=float, default=50.0, help="view rate (default 50)")
    parser.add_argument("--virtual-ticks", type=int, default=200_000)
    args = parser.parse_args()
    print(
        f"# softforce live-view bench: SEE, real-time clock at {args.rate_hz:g} Hz, view at "
        f"{args.live_hz:g} Hz, {args.rounds} rounds x 3 phases x {args.seconds:g} s; "
        f"{os.cpu_count()} CPUs, load {os.getloadavg()[0]:.2f}"
    )
    rt = realtime(args)
    base = np.concatenate(rt["off"]["compute"])
    print(
        "\nreal-time clock, per tick (us)  "
        "compute p50   p99    p99.9  max    mean  ratio(mean)  lateness p99  skipped  msgs/s"
    )
    for phase, row in rt.items():
        c = np.concatenate(row["compute"])
        lat = np.concatenate(row["lateness"])
        secs = args.seconds * args.rounds
        print(
            f"  {phase:30s} {np.median(c) / 1e3:6.2f} {quantile(c, 0.99) / 1e3:6.2f} "
            f"{quantile(c, 0.999) / 1e3:6.2f} {c.max() / 1e3:6.1f} {c.mean() / 1e3:6.2f} "
            f"{c.mean() / base.mean():8.3f}    {quantile(lat, 0.99) / 1e3:10.1f}  "
            f"{sum(row['skipped']):7d}  {sum(row['messages']) / secs:6.1f}"
        )
    vt = virtual(args)
    print(
        f"\nvirtual clock flat out, wall ns per tick (best of {args.rounds} x "
        f"{args.virtual_ticks} ticks; includes the slot write)"
    )
    for phase, ns in vt.items():
        print(f"  {phase:30s} {ns:8.0f} ns   ratio {ns / vt['off']:.3f}")


if __name__ == "__main__":
    main()
