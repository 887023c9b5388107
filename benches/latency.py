"""Wake lateness of the softforce loop against a pure-Python numpy loop and cyclictest.

    python benches/latency.py                 # 60 s per row and rate (about 22 min)
    python benches/latency.py --quick         # 3 s per row: a smoke test (about 1 min)
    python benches/latency.py --cargo-bench   # also run criterion for the tick compute

Prints ONE markdown table (docs/performance.md explains it). At 250 Hz and at 1 kHz, side by
side in the same run:

* the softforce Rust loop (real-time clock, SCHED_FIFO 80 and memory locking as granted)
  driving the simulated SEE clamped in force control, as in tests/test_force_control.py;
  lateness and compute from its per-tick telemetry (compute = wake to end of plant.write: the
  sample read, the control step, the simulator's physics step and the telemetry record);
* the same loop with a spin window (--spin-us) before each deadline, and the same loop while a
  busy pure-Python thread runs in the process;
* the same control law as a pure-Python numpy loop on an absolute-deadline grid
  (time.monotonic_ns + time.sleep, missed slots skipped as in the Rust loop): as a plain Python
  program runs (SCHED_OTHER, default timer slack), with the Rust loop's privileges
  (SCHED_FIFO 80, timer slack 1 ns), and with those privileges beside a busy Python thread. It
  has no plant: it replays the raw pressure and volume samples the Rust loop recorded in this
  run, and before timing it is checked to reproduce the Rust loop's flow commands on them (the
  largest difference is printed). Leaving the plant out favours Python: its compute is the law
  alone, the Rust loop's includes the simulator;
* cyclictest -m -p80 -i <period> -l <loops> -q (plus -h to read percentiles), when installed.

Each rate's time is split into rounds (10 s by default) and the rows take turns within each
round, so a change in the machine's load hits all of them alike. Percentiles are nearest rank
over every tick; cyclictest reports whole microseconds (truncated). "woke >= 1 period late"
counts the stalls that cost slots; cyclictest skips missed cycles the same way, so that column
compares across all rows.

While the benchmark runs it holds /dev/cpu_dma_latency at 0 (as cyclictest does for itself)
unless --no-pm-qos, so all rows see the same CPU idle policy.
"""

from __future__ import annotations

import argparse
import ctypes
import json
import math
import os
import platform
import re
import shutil
import subprocess
import sys
import threading
import time
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

import softforce as sf

ROOT = Path(__file__).resolve().parents[1]
SETPOINT_N = [0.0, 0.0, 5.0]
INFLATE_ML = [3.0, 3.0, 3.0]
FIFO_PRIORITY = 80
PR_SET_TIMERSLACK = 29


# ---------------------------------------------------------------- results


@dataclass
class Result:
    """One contender at one rate, merged over the rounds."""

    label: str
    rate_hz: float
    key: str = ""
    lateness_ns: list[np.ndarray] = field(default_factory=list)
    compute_ns: list[np.ndarray] = field(default_factory=list)
    skipped: int = 0
    note: str = ""
    histogram_us: np.ndarray | None = None  # cyclictest: counts per whole microsecond
    overflow: int = 0
    max_us: float = 0.0

    def add(self, lateness: np.ndarray, compute: np.ndarray | None, skipped: int) -> None:
        self.lateness_ns.append(np.asarray(lateness, dtype=np.int64))
        if compute is not None:
            self.compute_ns.append(np.asarray(compute, dtype=np.int64))
        self.skipped += int(skipped)

    def add_histogram(self, counts: np.ndarray, overflow: int, max_us: float) -> None:
        if self.histogram_us is None:
            self.histogram_us = np.zeros_like(counts)
        self.histogram_us += counts
        self.overflow += overflow
        self.max_us = max(self.max_us, max_us)

    @property
    def samples(self) -> int:
        if self.histogram_us is not None:
            return int(self.histogram_us.sum()) + self.overflow
        return int(sum(len(x) for x in self.lateness_ns))

    def late_by_a_period(self) -> int:
        """Wakes at least one period late: stalls that cost the slot(s) after them. cyclictest
        skips missed cycles the same way (and counts only the cycles it served), so this count
        compares across all rows, where `skipped` (slots lost) is the loops' alone."""
        period_us = round(1e6 / self.rate_hz)
        if self.histogram_us is not None:
            return int(self.histogram_us[period_us:].sum()) + self.overflow
        return int(sum(int((x >= period_us * 1000).sum()) for x in self.lateness_ns))

    def lateness_us(self, q: float) -> float:
        """Nearest-rank quantile of the wake lateness (us); q = 1 is the maximum."""
        if self.histogram_us is not None:
            return _histogram_quantile(self.histogram_us, self.overflow, self.max_us, q)
        return _quantile(np.concatenate(self.lateness_ns), q) / 1e3

    def compute_us(self, q: float) -> float | None:
        if not self.compute_ns:
            return None
        return _quantile(np.concatenate(self.compute_ns), q) / 1e3


def _quantile(values: np.ndarray, q: float) -> float:
    v = np.sort(values)
    rank = min(max(math.ceil(q * len(v)), 1), len(v))
    return float(v[rank - 1])


def _histogram_quantile(counts: np.ndarray, overflow: int, max_us: float, q: float) -> float:
    total = int(counts.sum()) + overflow
    if q >= 1.0:
        return max_us
    rank = max(math.ceil(q * total), 1)
    seen = np.cumsum(counts)
    index = int(np.searchsorted(seen, rank))
    return float(index) if index < len(counts) else max_us


# ---------------------------------------------------------------- the Rust loop


def see_config(rate_hz: float, spin_us: int = 0) -> sf.ControllerConfig:
    cfg = sf.ControllerConfig.see_paper()
    cfg.rate_hz = rate_hz
    cfg.spin_us = spin_us
    return cfg


def run_rust(rate_hz: float, seconds: float, settle_s: float, spin_us: int) -> dict:
    """The softforce loop on the simulated SEE: inflate, clamp, force control for `seconds`.
    Lateness, compute and skipped slots of the force-control ticks."""
    cfg = see_config(rate_hz, spin_us)
    with sf.Controller(cfg, sf.SimPlant.see(seed=1), clock="realtime") as ctl:
        ctl.set_volume(INFLATE_ML)
        ctl.run_for(settle_s)
        ctl.sim.clamp()
        ctl.set_force(SETPOINT_N)
        ctl.run_for(seconds)
        ctl.stop()
        stats = ctl.stats()
        tel = ctl.telemetry()
    force = tel["mode"] == 2
    slots = np.rint(tel["t_s"][force] * rate_hz).astype(np.int64)
    return {
        "lateness": tel["lateness_ns"][force],
        "compute": tel["compute_ns"][force],
        # Slots skipped between the first and the last force-control tick (the figure the
        # table reports), and over the whole run including the settling before it.
        "skipped": int(slots[-1] - slots[0] + 1 - len(slots)),
        "skipped_run": stats["skipped"],
        "dropped": stats["telemetry_dropped"],
        "realtime": stats["realtime"],
        "tel": tel,
        "cfg": cfg,
    }


# ---------------------------------------------------------------- the numpy law


class NumpyLaw:
    """ControlStep::step in force mode, in numpy: validity and over-pressure checks, the EMA on
    pressure, flow from the volume difference through the same EMA, P_ext = P - K_V V - D_V q
    - P_0, f_act = a P_ext, f = H f_act, the volume guards on the flow bounds, the PID with
    derivative on the measurement and conditional-integration anti-windup, and the telemetry
    record."""

    def __init__(self, cfg: sf.ControllerConfig, setpoint_n: list[float]) -> None:
        d = cfg.to_dict()
        self.k_v = np.array(d["k_v"])
        self.d_v = np.array(d["d_v"])
        self.p0 = np.array(d["p0"])
        self.h = np.array(d["h"])
        self.a = d["a"]
        self.g_p, self.g_i, self.g_d = (np.array(d[k]) for k in ("g_p", "g_i", "g_d"))
        self.flow_limit = d["flow_limit_ml_s"]
        self.v_min, self.v_max = d["volume_min_ml"], d["volume_max_ml"]
        self.p_max = d["pressure_max_kpa"]
        self.dt = 1.0 / d["rate_hz"]
        self.alpha = 1.0 - math.exp(-2.0 * math.pi * d["ema_cutoff_hz"] / d["rate_hz"])
        n, m = self.k_v.shape[0], self.h.shape[0]
        self.setpoint = np.array(setpoint_n, dtype=float)
        self.target = np.linalg.pinv(self.h) @ self.setpoint
        self.pressure = np.zeros(n)
        self.flow = np.zeros(n)
        self.prev_volume = np.zeros(n)
        self.integral = np.zeros(n)
        self.prev_force = np.zeros(n)
        self.flow_cmd = np.zeros(n)
        self.force_act = np.zeros(n)
        self.force = np.zeros(m)
        self.fault = False
        self.record = np.zeros(7 + 6 * n + 3 * m)
        self.n, self.m = n, m

    def enter_from(self, rec: np.void) -> None:
        """Take the state the Rust loop had after record `rec` (the tick before force control
        began) and enter force control bumplessly, as ControlStep::set_mode does."""
        self.pressure = rec["pressure_kpa"].astype(float).copy()
        self.flow = rec["flow_ml_s"].astype(float).copy()
        self.prev_volume = rec["volume_ml"].astype(float).copy()
        self.force_act = rec["force_act_n"].astype(float).copy()
        self.flow_cmd = rec["flow_cmd_ml_s"].astype(float).copy()
        self.prev_force = self.force_act.copy()
        safe_g_i = np.where(self.g_i > 0, self.g_i, 1.0)
        self.integral = np.where(self.g_i > 0, self.flow_cmd / safe_g_i, 0.0)

    def step(self, pressure_raw: np.ndarray, volume: np.ndarray) -> np.ndarray:
        n = self.n
        if not (np.isfinite(pressure_raw).all() and np.isfinite(volume).all()):
            self.fault = True
        else:
            self.pressure += self.alpha * (pressure_raw - self.pressure)
            flow_raw = (volume - self.prev_volume) / self.dt
            self.flow += self.alpha * (flow_raw - self.flow)
            self.prev_volume = volume.copy()
        if (self.pressure > self.p_max).any():
            self.fault = True
        p_ext = self.pressure - self.k_v @ volume - self.d_v @ self.flow - self.p0
        self.force_act = self.a * p_ext
        self.force = self.h @ self.force_act
        lower = np.where(volume <= self.v_min, 0.0, -self.flow_limit)
        upper = np.where(volume >= self.v_max, 0.0, self.flow_limit)
        if self.fault:
            self.flow_cmd = np.zeros(n)
        else:
            error = self.target - self.force_act
            rate = (self.force_act - self.prev_force) / self.dt
            unclipped = self.g_p * error + self.g_i * self.integral - self.g_d * rate
            hold = ((unclipped > upper) & (error > 0)) | ((unclipped < lower) & (error < 0))
            self.integral = np.where(hold, self.integral, self.integral + error * self.dt)
            out = self.g_p * error + self.g_i * self.integral - self.g_d * rate
            self.prev_force = self.force_act
            self.flow_cmd = np.clip(out, lower, upper)
        r = self.record
        r[7 : 7 + n] = pressure_raw
        r[7 + n : 7 + 2 * n] = self.pressure
        r[7 + 2 * n : 7 + 3 * n] = volume
        r[7 + 3 * n : 7 + 4 * n] = self.flow
        r[7 + 4 * n : 7 + 5 * n] = self.force_act
        r[7 + 5 * n : 7 + 6 * n] = self.flow_cmd
        r[7 + 6 * n : 7 + 6 * n + self.m] = self.force
        r[7 + 6 * n + self.m : 7 + 6 * n + 2 * self.m] = self.setpoint
        return self.flow_cmd


def force_trace(tel: np.ndarray) -> tuple[np.void, np.ndarray]:
    """The record before force control began, and the force-control records."""
    force = np.flatnonzero(tel["mode"] == 2)
    if len(force) == 0 or force[0] == 0:
        raise RuntimeError("no force-control records after a settled start")
    return tel[force[0] - 1], tel[force]


def verify_law(cfg: sf.ControllerConfig, tel: np.ndarray) -> tuple[float, int]:
    """Replay the Rust loop's raw samples through NumpyLaw from the state it entered force
    control with; return the largest |flow command difference| (ml/s) and the tick count."""
    before, trace = force_trace(tel)
    law = NumpyLaw(cfg, SETPOINT_N)
    law.enter_from(before)
    worst = 0.0
    for rec in trace:
        q = law.step(rec["pressure_raw_kpa"].astype(float), rec["volume_ml"].astype(float))
        worst = max(worst, float(np.max(np.abs(q - rec["flow_cmd_ml_s"]))))
    return worst, len(trace)


# ---------------------------------------------------------------- the Python loop


@contextmanager
def python_scheduling(fifo: bool):
    """Run the calling thread as SCHED_FIFO 80 with timer slack 1 ns (the Rust loop's
    privileges), or leave it as a plain Python program runs."""
    libc = ctypes.CDLL(None, use_errno=True)
    old_slack = _timer_slack()
    granted = f"SCHED_OTHER, timer slack {old_slack} ns"
    if fifo:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(FIFO_PRIORITY))
            libc.prctl(PR_SET_TIMERSLACK, ctypes.c_ulong(1), 0, 0, 0)
            granted = f"SCHED_FIFO {FIFO_PRIORITY}, timer slack {_timer_slack()} ns"
        except PermissionError as e:
            granted = f"SCHED_FIFO refused ({e}); SCHED_OTHER"
    try:
        yield granted
    finally:
        if fifo:
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
            libc.prctl(PR_SET_TIMERSLACK, ctypes.c_ulong(old_slack), 0, 0, 0)


def _timer_slack() -> int:
    """The main thread's timer slack (ns); the Python loops run on the main thread."""
    try:
        return int(Path("/proc/self/timerslack_ns").read_text())
    except OSError:
        return -1


def run_python(cfg: sf.ControllerConfig, tel: np.ndarray, seconds: float, fifo: bool) -> dict:
    """The numpy law on an absolute-deadline grid: sleep to each deadline, run one step on the
    next recorded sample, skip (never replay) missed slots."""
    before, trace = force_trace(tel)
    pressures = trace["pressure_raw_kpa"].astype(float)
    volumes = trace["volume_ml"].astype(float)
    law = NumpyLaw(cfg, SETPOINT_N)
    law.enter_from(before)
    rate_hz = cfg.rate_hz
    period = round(1e9 / rate_hz)
    ticks = int(round(seconds * rate_hz))
    lateness = np.empty(ticks, dtype=np.int64)
    compute = np.empty(ticks, dtype=np.int64)
    skipped = 0
    with python_scheduling(fifo) as granted:
        origin = time.monotonic_ns() + period
        slot = tick = 0
        while tick < ticks:
            deadline = origin + slot * period
            now = time.monotonic_ns()
            if now < deadline:
                time.sleep((deadline - now) / 1e9)
            wake = time.monotonic_ns()
            j = tick % len(trace)
            law.step(pressures[j], volumes[j])
            done = time.monotonic_ns()
            lateness[tick] = wake - deadline
            compute[tick] = done - wake
            tick += 1
            slot += 1
            next_deadline = origin + slot * period
            if done > next_deadline:
                missed = (done - next_deadline) // period + 1
                slot += missed
                skipped += missed
    return {"lateness": lateness, "compute": compute, "skipped": skipped, "granted": granted}


def numpy_step_us(n: int, iterations: int = 20000) -> float:
    """Median time of one NumpyLaw.step in a hot loop (no sleeping), for n actuators, with the
    configuration benches/tick.rs uses."""
    cfg = sf.ControllerConfig.see_paper()
    cfg.k_v = [[44.0 if i == j else 1.2 for j in range(n)] for i in range(n)]
    cfg.p0 = [0.0] * n
    cfg.d_v = (np.eye(n) * 4.46).tolist()
    cfg.h = [[1.0 if i == j else 0.1 for j in range(n)] for i in range(n)]
    cfg.g_p, cfg.g_i, cfg.g_d = [1.97] * n, [0.02] * n, [0.2] * n
    law = NumpyLaw(cfg, [1.0] * n)
    pressure = np.zeros(n)
    volume = np.zeros(n)
    times = np.empty(iterations, dtype=np.int64)
    for k in range(iterations):
        wobble = (k % 17) * 0.01
        pressure[:] = 130.0 + wobble + np.arange(n)
        volume[:] = 3.0 + wobble * 0.001
        t0 = time.perf_counter_ns()
        law.step(pressure, volume)
        times[k] = time.perf_counter_ns() - t0
    return float(np.median(times)) / 1e3


# ---------------------------------------------------------------- cyclictest


def run_cyclictest(rate_hz: float, seconds: float) -> dict:
    interval_us = round(1e6 / rate_hz)
    loops = int(round(seconds * rate_hz))
    cmd = ["cyclictest", "-m", f"-p{FIFO_PRIORITY}", "-i", str(interval_us), "-l", str(loops)]
    cmd += ["-q", "-h", "10000"]
    out = subprocess.run(cmd, capture_output=True, text=True, check=True).stdout
    counts = np.zeros(10000, dtype=np.int64)
    overflow = 0
    max_us = 0.0
    for line in out.splitlines():
        m = re.match(r"^(\d+)\s+(\d+)\s*$", line)
        if m:
            counts[int(m.group(1))] += int(m.group(2))
        elif line.startswith("# Max Latencies:"):
            max_us = float(line.split(":")[1].split()[0])
        elif line.startswith("# Histogram Overflows:"):
            overflow = int(line.split(":")[1].split()[0])
    return {"counts": counts, "overflow": overflow, "max_us": max_us, "command": " ".join(cmd)}


# ---------------------------------------------------------------- cargo bench


def cargo_bench(quick: bool) -> dict[str, float]:
    """criterion's point estimate (ns) for each tick_compute/n and sim_write."""
    cmd = ["cargo", "bench", "-p", "sfa_sim", "--bench", "tick", "--", "--noplot"]
    if quick:
        cmd += ["--warm-up-time", "1", "--measurement-time", "2"]
    print("running:", " ".join(cmd), file=sys.stderr, flush=True)
    out = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, check=True).stdout
    figures = {}
    units = {"ps": 1e-3, "ns": 1.0, "µs": 1e3, "us": 1e3, "ms": 1e6}
    pattern = r"^(\S+)\s+time:\s+\[\S+ \S+ (\S+) (\S+) \S+ \S+\]"
    for m in re.finditer(pattern, out.replace("\n" + " " * 24, " "), re.M):
        figures[m.group(1)] = float(m.group(2)) * units[m.group(3)]
    return figures


# ---------------------------------------------------------------- the machine


def machine() -> dict:
    model = ""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return {
        "date": time.strftime("%Y-%m-%d %H:%M:%S %Z"),
        "nproc": os.cpu_count(),
        "cpu": model,
        "kernel": platform.release(),
        "loadavg": Path("/proc/loadavg").read_text().split()[:3],
        "python": platform.python_version(),
        "numpy": np.__version__,
        "softforce": sf.__version__,
    }


@contextmanager
def pm_qos(enabled: bool):
    """Hold /dev/cpu_dma_latency at 0 us, as cyclictest does while it runs."""
    fd = None
    if enabled:
        try:
            fd = os.open("/dev/cpu_dma_latency", os.O_WRONLY)
            os.write(fd, (0).to_bytes(4, "little"))
        except OSError:
            fd = None
    try:
        yield fd is not None
    finally:
        if fd is not None:
            os.close(fd)


# ---------------------------------------------------------------- the run


@contextmanager
def busy_python_thread(enabled: bool):
    """A thread of ordinary pure-Python work in this process (what an application does beside
    its controller: parsing, plotting, logging). It competes for the GIL, not for a CPU core
    the loops could not get: it runs SCHED_OTHER."""
    if not enabled:
        yield
        return
    stop = threading.Event()

    def work() -> None:
        while not stop.is_set():
            sum(i * i for i in range(10_000))

    thread = threading.Thread(target=work, daemon=True)
    thread.start()
    try:
        yield
    finally:
        stop.set()
        thread.join()


# key: (label, reference row for the ratio column)
CONTENDERS = {
    "rust": ("softforce Rust loop", None),
    "spin": ("softforce Rust loop, spin {spin} us", "rust"),
    "rust-busy": ("softforce Rust loop + busy Python thread", "rust"),
    "python": ("pure-Python numpy loop (SCHED_OTHER)", "rust"),
    "python-fifo": ("pure-Python numpy loop (SCHED_FIFO 80)", "rust"),
    "python-fifo-busy": (
        "pure-Python numpy loop (SCHED_FIFO 80) + busy Python thread",
        "rust-busy",
    ),
    "cyclictest": ("cyclictest -m -p80 -i {interval}", "rust"),
}


def fmt(x: float | None, digits: int = 1) -> str:
    return "" if x is None else f"{x:.{digits}f}"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seconds", type=float, default=60.0, help="per contender and rate")
    parser.add_argument("--quick", action="store_true", help="3 s each: a smoke test")
    parser.add_argument("--round-s", type=float, default=10.0, help="length of one turn")
    parser.add_argument("--spin-us", type=int, default=200, help="spin row (0: leave it out)")
    parser.add_argument("--rates", type=float, nargs="+", default=[250.0, 1000.0])
    parser.add_argument("--cargo-bench", action="store_true", help="run criterion too")
    parser.add_argument("--no-busy", action="store_true", help="leave out the busy-thread rows")
    parser.add_argument("--no-cyclictest", action="store_true")
    parser.add_argument("--no-pm-qos", action="store_true")
    parser.add_argument(
        "--only", nargs="+", choices=list(CONTENDERS), help="run only these rows (rust always)"
    )
    parser.add_argument("--json", metavar="FILE", help="also write the figures as JSON")
    args = parser.parse_args(argv)
    seconds = 3.0 if args.quick else args.seconds
    round_s = min(args.round_s, seconds)
    rounds = max(1, round(seconds / round_s))
    settle_s = 1.0 if args.quick else 2.0
    cyclictest = None if args.no_cyclictest else shutil.which("cyclictest")
    keys = [k for k in CONTENDERS if not (k == "spin" and not args.spin_us)]
    keys = [k for k in keys if not (args.no_busy and k.endswith("busy"))]
    keys = [k for k in keys if not (k == "cyclictest" and not cyclictest)]
    if args.only:
        keys = [k for k in keys if k == "rust" or k in args.only]

    info = machine()
    started = time.monotonic()
    results: list[Result] = []
    notes: list[str] = []
    law_checks = []
    with pm_qos(not args.no_pm_qos) as qos:
        for rate in args.rates:
            per = seconds / rounds
            rows = {
                k: Result(
                    CONTENDERS[k][0].format(spin=args.spin_us, interval=round(1e6 / rate)), rate
                )
                for k in keys
            }
            whole_run_skips = 0
            trace = None
            for r in range(rounds):
                # Take turns, rotating the order every round; the Rust loop goes first in the
                # first round, since the Python loop replays its telemetry.
                jobs = [k for k in keys if k in rows]
                jobs = jobs[r % len(jobs) :] + jobs[: r % len(jobs)]
                if trace is None:
                    jobs.remove("rust")
                    jobs.insert(0, "rust")
                for job in jobs:
                    print(f"{rate:g} Hz round {r + 1}/{rounds}: {job}", file=sys.stderr, flush=True)
                    row = rows[job]
                    busy = job.endswith("busy")
                    if job.startswith("rust") or job == "spin":
                        spin_us = args.spin_us if job == "spin" else 0
                        with busy_python_thread(busy):
                            out = run_rust(rate, per, settle_s, spin_us)
                        row.add(out["lateness"], out["compute"], out["skipped"])
                        row.note = _granted(out["realtime"])
                        if out["dropped"]:
                            notes.append(f"{rate:g} Hz {job}: {out['dropped']} records dropped")
                        if job == "rust":
                            whole_run_skips += out["skipped_run"]
                            if trace is None:
                                trace = (out["cfg"], out["tel"])
                                law_checks.append((rate, *verify_law(*trace)))
                    elif job.startswith("python"):
                        with busy_python_thread(busy):
                            out = run_python(*trace, per, fifo="fifo" in job)
                        row.add(out["lateness"], out["compute"], out["skipped"])
                        row.note = out["granted"]
                    else:
                        try:
                            out = run_cyclictest(rate, per)
                        except subprocess.CalledProcessError as e:
                            notes.append(f"cyclictest failed ({e.returncode}): {e.stderr.strip()}")
                            del rows["cyclictest"]
                            continue
                        row.add_histogram(out["counts"], out["overflow"], out["max_us"])
                        row.note = "SCHED_FIFO 80 (cyclictest's own), whole microseconds"
            for key, row in rows.items():
                row.key = key
                results.append(row)
            notes.append(
                f"{rate:g} Hz softforce Rust loop: {whole_run_skips} slots skipped over its whole "
                "runs, settling included"
            )

    compute_rows = [(3, numpy_step_us(3))]
    criterion: dict[str, float] = {}
    if args.cargo_bench:
        try:
            criterion = cargo_bench(args.quick)
        except subprocess.CalledProcessError as e:
            notes.append(f"cargo bench failed ({e.returncode}): {e.stderr.strip()[-500:]}")
        compute_rows = [(n, numpy_step_us(n)) for n in (1, 3, 6, 12)]
    info["loadavg_after"] = Path("/proc/loadavg").read_text().split()[:3]
    info["duration_s"] = round(time.monotonic() - started)

    print_table(info, results, compute_rows, criterion, law_checks, qos, seconds, rounds)
    for note in notes:
        print(f"# {note}")
    if args.json:
        figures = to_json(info, results, compute_rows, criterion)
        Path(args.json).write_text(json.dumps(figures, indent=1))
    return 0


def _granted(rt: dict | None) -> str:
    if not rt:
        return ""
    parts = [f"SCHED_FIFO {rt['fifo_priority']}" if rt["fifo_priority"] else "SCHED_OTHER"]
    parts.append("memory locked" if rt["memory_locked"] else "memory not locked")
    if rt["refused"]:
        parts.append("refused: " + "; ".join(rt["refused"]))
    return ", ".join(parts)


def print_table(info, results, compute_rows, criterion, law_checks, qos, seconds, rounds):
    print(
        f"# softforce timing, {info['date']}: {info['nproc']} CPUs ({info['cpu']}), "
        f"kernel {info['kernel']}, load {' '.join(info['loadavg'])} before and "
        f"{' '.join(info['loadavg_after'])} after ({info['duration_s']} s)"
    )
    print(
        f"# {seconds:g} s per contender and rate in {rounds} round(s); "
        f"/dev/cpu_dma_latency held at 0 us: {'yes' if qos else 'no'}; "
        f"Python {info['python']}, numpy {info['numpy']}"
    )
    for rate, worst, n in law_checks:
        print(
            f"# numpy law vs Rust loop at {rate:g} Hz on the same samples: max |flow command "
            f"difference| {worst:.1e} ml/s over {n} ticks"
        )
    print()
    columns = [
        "rate", "loop", "ticks", "skipped", "woke >= 1 period late", "lateness p50 us", "p99 us",
        "p99.9 us", "max us", "compute p50 us", "p99 us", "ratio",
    ]  # fmt: skip
    print("| " + " | ".join(columns) + " |")
    print("|" + "|".join(["---"] * len(columns)) + "|")
    by_key = {(r.rate_hz, r.key): r for r in results}
    for res in results:
        ratio = ""
        ref_key = CONTENDERS[res.key][1]
        ref = by_key.get((res.rate_hz, ref_key)) if ref_key else None
        if ref is not None:
            this, ours = res.lateness_us(0.999), ref.lateness_us(0.999)
            if res.key == "cyclictest":
                ratio = f"ours/cyclictest p99.9 {ours / this:.2f}x"
            elif res.key.startswith("python"):
                ratio = f"python/ours p99.9 {this / ours:.1f}x"
            else:
                ratio = f"this/ours p99.9 {this / ours:.2f}x"
        skipped = "" if res.histogram_us is not None else str(res.skipped)
        cells = [
            f"{res.rate_hz:g} Hz", res.label, str(res.samples), skipped,
            str(res.late_by_a_period()), fmt(res.lateness_us(0.5)), fmt(res.lateness_us(0.99)),
            fmt(res.lateness_us(0.999)), fmt(res.lateness_us(1.0)),
            fmt(res.compute_us(0.5), 2), fmt(res.compute_us(0.99), 2), ratio,
        ]  # fmt: skip
        print("| " + " | ".join(cells) + " |")

    def tick_row(label: str, us: float, digits: int, ratio: str = "") -> None:
        cells = ["tick", label, "", "", "", "", "", "", "", f"{us:.{digits}f}", "", ratio]
        print("| " + " | ".join(cells) + " |")

    for n, numpy_us in compute_rows:
        rust_ns = criterion.get(f"tick_compute/{n}")
        if rust_ns is not None:
            ratio = f"numpy/Rust {numpy_us * 1e3 / rust_ns:.0f}x"
            tick_row(f"Rust ControlStep::step, n = {n} (criterion)", rust_ns / 1e3, 3, ratio)
        tick_row(f"numpy law step, n = {n} (hot loop, median)", numpy_us, 2)
    if "sim_write_see_4ms" in criterion:
        sim_us = criterion["sim_write_see_4ms"] / 1e3
        tick_row("simulated SEE physics step, 4 ms (criterion)", sim_us, 3)
    print()
    for res in results:
        if res.note:
            print(f"# {res.rate_hz:g} Hz {res.label}: {res.note}")
    if not criterion:
        print(
            "# Rust tick compute: cargo bench -p sfa_sim --bench tick "
            "(or pass --cargo-bench to put it in this table)"
        )


def to_json(info, results, compute_rows, criterion) -> dict:
    rows = []
    for res in results:
        rows.append(
            {
                "rate_hz": res.rate_hz,
                "loop": res.label,
                "ticks": res.samples,
                "skipped": None if res.histogram_us is not None else res.skipped,
                "late_by_a_period": res.late_by_a_period(),
                "lateness_us": {q: res.lateness_us(v) for q, v in _QS.items()},
                "compute_us": {q: res.compute_us(v) for q, v in _QS.items()},
                "note": res.note,
            }
        )
    return {
        "machine": info,
        "rows": rows,
        "numpy_step_us": dict(compute_rows),
        "criterion_ns": criterion,
    }


_QS = {"p50": 0.5, "p99": 0.99, "p99.9": 0.999, "max": 1.0}

if __name__ == "__main__":
    sys.exit(main())
