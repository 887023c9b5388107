"""The real-time clock: Python cannot stall the loop, its accounting adds up, real-time scheduling
is granted or refused honestly, and a streak of overruns latches a fault.

Microsecond figures are benchmarks (benches/latency.py, docs/performance.md), not asserted here;
these tests assert properties that hold on a loaded machine. The overrun fault is tested
deterministically in Rust (crates/sfa_core/tests/overrun.rs, a plant whose write is slower than
the period).
"""

from __future__ import annotations

import gc
import json
import math
import os
import signal
import subprocess
import sys
import textwrap
import threading
import time
import warnings

import numpy as np
import pytest

import softforce as sf
from softforce import telemetry as T

pytestmark = pytest.mark.rt

# ---------------------------------------------------------------- helpers


def slots_of(tel: np.ndarray, rate_hz: float) -> np.ndarray:
    """Each record's grid slot: t_s is slot / rate_hz on the real-time clock."""
    return np.rint(tel["t_s"] * rate_hz).astype(np.int64)


def longest_skip_run(slots: np.ndarray) -> int:
    """The most consecutive grid slots skipped between two records."""
    if len(slots) < 2:
        return 0
    return int((np.diff(slots) - 1).max())


def loop_threads() -> list[str]:
    """Threads of this process named like the loop thread."""
    names = []
    for tid in os.listdir("/proc/self/task"):
        try:
            with open(f"/proc/self/task/{tid}/comm") as f:
                names.append(f.read().strip())
        except FileNotFoundError:  # the thread ended meanwhile
            pass
    return [n for n in names if n == "sfa-loop"]


# ---------------------------------------------------------------- (1) Python cannot stall it

# A stall witness in its own process (its own GIL): SCHED_FIFO just below the loop's priority,
# pinned to the loop's CPU, sleeping 0.5 ms at a time and noting every gap > 2 ms in
# CLOCK_MONOTONIC. The loop preempts it, so it cannot delay the loop; what delays both is the
# hypervisor taking the vCPU away.
_WITNESS = textwrap.dedent(
    """
    import gc, json, os, signal, sys, time
    cpu, priority = int(sys.argv[1]), int(sys.argv[2])
    os.sched_setaffinity(0, {cpu})
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
        fifo = True
    except PermissionError:
        fifo = False
    gc.disable()
    done = []
    signal.signal(signal.SIGUSR1, lambda *_: done.append(1))
    stalls = []
    print("ready", flush=True)
    last = time.monotonic_ns()
    while not done:
        time.sleep(0.0005)
        now = time.monotonic_ns()
        if now - last > 2_000_000:
            stalls.append((last, now))
        last = now
    print(json.dumps({"fifo": fifo, "stalls": stalls}), flush=True)
    """
)


def _calibrated_sum_n(target_s: float) -> int:
    """n such that sum(range(n)) takes about target_s: one C call, which holds the GIL."""
    t0 = time.perf_counter()
    sum(range(1_000_000))
    per_item = (time.perf_counter() - t0) / 1_000_000
    return max(1_000_000, int(target_s / per_item))


def _origin_bounds(ctl: sf.Controller) -> tuple[int, int, int]:
    """Bounds (CLOCK_MONOTONIC ns) on the loop's grid origin, from the moment its first tick
    became visible: last poll that saw 0 ticks < first tick's end <= first poll that saw 1.
    Returns (low, high, slack) with the first tick's lateness and compute taken off."""
    low = time.monotonic_ns()
    deadline = low + 2_000_000_000
    while True:
        before = time.monotonic_ns()
        ticks = ctl.stats()["ticks"]
        after = time.monotonic_ns()
        if ticks > 0:
            high = after
            break
        low = before
        assert after < deadline, "the loop did not tick within 2 s"
    return low, high, 1_000_000  # slack: push + publish after compute_ns was taken


def _stressed_run(cfg: sf.ControllerConfig, seconds: float, cpu: int) -> dict:
    """Run the real-time loop (pinned to `cpu`, next to the witness) while Python allocates,
    collects and holds the GIL; return what happened on both sides."""
    sum_n = _calibrated_sum_n(0.15)
    stop = threading.Event()
    gil_holds: list[float] = []
    collections = [0]

    def hog_the_gil() -> None:
        while not stop.is_set():
            t0 = time.perf_counter()
            sum(range(sum_n))  # no GIL release inside: every other Python thread waits
            gil_holds.append(time.perf_counter() - t0)

    def allocate() -> None:
        while not stop.is_set():
            junk = [[i] * 8 for i in range(200_000)]  # ~200k tracked objects for gc
            block = np.ones(5_000_000)  # 40 MB: mmap, page faults, munmap
            block += 1.0
            gc.collect()
            collections[0] += 1
            del junk, block

    witness = subprocess.Popen(
        [sys.executable, "-c", _WITNESS, str(cpu), "70"],
        stdout=subprocess.PIPE,
        text=True,
        cwd="/",
    )
    assert witness.stdout is not None
    assert witness.stdout.readline().strip() == "ready"
    old_interval = sys.getswitchinterval()
    sys.setswitchinterval(0.1)  # a pure-Python thread, too, may keep the GIL for 100 ms
    threads = [threading.Thread(target=f, daemon=True) for f in (hog_the_gil, allocate)]
    main_gaps = []
    try:
        with sf.Controller(cfg, sf.SimPlant.see(seed=1), clock="realtime", cpu=cpu) as ctl:
            origin = _origin_bounds(ctl)
            ctl.set_volume([3.0] * 3)
            for t in threads:
                t.start()
            end = time.monotonic() + seconds
            last = time.monotonic()
            while time.monotonic() < end:
                # The main thread allocates and collects too, and measures how long it was kept
                # from running: that is how long Python as a whole was stalled.
                _ = {i: str(i) for i in range(20_000)}
                gc.collect(0)
                now = time.monotonic()
                main_gaps.append(now - last)
                last = now
            stop.set()
            for t in threads:
                t.join()
            ctl.stop()
            stats = ctl.stats()
            tel = ctl.telemetry()
    finally:
        stop.set()
        sys.setswitchinterval(old_interval)
        witness.send_signal(signal.SIGUSR1)
        out, _ = witness.communicate(timeout=30)
    seen = json.loads(out.strip().splitlines()[-1])
    return {
        "stats": stats,
        "tel": tel,
        "origin": origin,
        "witness_fifo": seen["fifo"],
        "witness_stalls": [tuple(s) for s in seen["stalls"]],
        "longest_gil_hold_s": max(gil_holds, default=0.0),
        "gil_held_s": sum(gil_holds),
        "longest_main_gap_s": max(main_gaps, default=0.0),
        "collections": collections[0],
    }


def unwitnessed_skips(run: dict, rate_hz: float) -> list[dict]:
    """Each gap in the loop's grid, with the time window (CLOCK_MONOTONIC) the stall behind it
    must lie in: from the end of the tick before the late one to the wake after the gap.
    Returned when no stall of the witness overlaps that window."""
    tel, (low, high, slack) = run["tel"], run["origin"]
    period = round(1e9 / rate_hz)
    lat0, comp0 = int(tel["lateness_ns"][0]), int(tel["compute_ns"][0])
    origin_lo, origin_hi = low - lat0 - comp0 - slack, high - lat0 - comp0
    slots = slots_of(tel, rate_hz)
    lost = []
    for i in np.flatnonzero(np.diff(slots) > 1):
        if i == 0:
            start = origin_lo - period
        else:
            start = (
                origin_lo
                + int(slots[i - 1]) * period
                + int(tel["lateness_ns"][i - 1] + tel["compute_ns"][i - 1])
            )
        stop = origin_hi + int(slots[i + 1]) * period + int(tel["lateness_ns"][i + 1])
        if not any(a < stop and b > start for a, b in run["witness_stalls"]):
            lost.append(
                {
                    "record": int(i),
                    "slot": int(slots[i]),
                    "skipped": int(slots[i + 1] - slots[i] - 1),
                    "lateness_ms": float(tel["lateness_ns"][i]) / 1e6,
                    "compute_ms": float(tel["compute_ns"][i]) / 1e6,
                }
            )
    return lost


def test_python_cannot_stall_the_loop(see_cfg):
    """While Python allocates heavily, calls gc.collect() and holds the GIL for 150+ ms at a
    time, the 250 Hz loop skips no slot: it never takes the GIL and never waits on Python.

    Robustness on a loaded, shared 2-core VM: the loop thread runs SCHED_FIFO (granted here to
    root), so neither Python nor a compiler can preempt it, and its memory is locked. What FIFO
    cannot prevent is the hypervisor descheduling the vCPU: 4-8 ms stalls, every few seconds
    under load, which cyclictest sees too and which skip a slot whatever the loop does. So a
    stall witness (a separate FIFO process on the loop's CPU) runs alongside: a skip is excused
    only if the witness was stalled in the same window, and then the attempt is repeated (up to
    three times) looking for one with no skip at all. A loop that waited on Python would skip
    >= 25 slots in a row during every GIL hold, with the witness running freely: it fails.
    """
    rate_hz = 250.0
    see_cfg.rate_hz = rate_hz
    cpu = min(os.sched_getaffinity(0))
    attempts = []
    for _ in range(3):
        run = _stressed_run(see_cfg.copy(), seconds=3.0, cpu=cpu)
        stats, tel = run["stats"], run["tel"]
        slots = slots_of(tel, rate_hz)
        fifo = stats["realtime"]["fifo_priority"]
        summary = {
            "skipped": stats["skipped"],
            "longest_skip_run": longest_skip_run(slots),
            "ticks": stats["ticks"],
            "fifo": fifo,
            "witness_stalls": len(run["witness_stalls"]),
            **{k: run[k] for k in ("longest_gil_hold_s", "gil_held_s", "longest_main_gap_s")},
            "collections": run["collections"],
        }
        attempts.append(summary)
        # The stress was real: Python as a whole was stalled for >= 100 ms at a time (25 slots),
        # for a third of the run, and the allocating and collecting thread ran.
        assert run["longest_gil_hold_s"] >= 0.1, summary
        assert run["longest_main_gap_s"] >= 0.1, summary
        assert run["gil_held_s"] >= 1.0, summary
        assert run["collections"] >= 1, summary
        # The loop kept ticking through it, every tick recorded, on the CPU it asked for.
        assert stats["telemetry_dropped"] == 0
        assert len(tel) == stats["ticks"]
        assert stats["ticks"] + stats["skipped"] >= 0.9 * 3.0 * rate_hz
        assert stats["realtime"]["cpu"] == cpu
        # Never a skip run as long as half the GIL stall just proven, and far fewer skips in all
        # than a GIL-bound loop's (which would lose every slot of the ~1 s of GIL holds).
        assert summary["longest_skip_run"] < 0.05 * rate_hz, summary
        assert stats["skipped"] < 0.05 * run["gil_held_s"] * rate_hz, summary
        if fifo is None or not run["witness_fifo"]:
            # SCHED_FIFO refused (not root, no CAP_SYS_NICE / RLIMIT_RTPRIO): the loop competes
            # with the Python threads for the CPU under CFS, and neither an occasional skip nor
            # the witness is the scheduler's guarantee any more. The weaker properties above
            # still fail for a loop that waits on Python; that is what is asserted.
            return
        assert unwitnessed_skips(run, rate_hz) == [], summary
        if stats["skipped"] == 0:
            return
    # Three attempts, each losing only slots the witness proves the hypervisor took.
    warnings.warn(
        f"every attempt lost slots to vCPU stalls (all witnessed): {attempts}", stacklevel=1
    )


# ---------------------------------------------------------------- (2) accounting identities


def _bucket(ns: int) -> int:
    """sfa_core::runtime::histogram's bucket: 100 ns wide below 100 us, 10 us wide below 10 ms, one
    overflow bucket."""
    if ns < 100_000:
        return ns // 100
    return min(1000 + (ns - 100_000) // 10_000, 1000 + 990)


def _upper_edge(bucket: int) -> int:
    if bucket < 1000:
        return (bucket + 1) * 100
    return 100_000 + (bucket - 1000 + 1) * 10_000


def expected_summary(values: np.ndarray) -> dict:
    """What stats() must report for these per-tick durations (nearest rank, reported as the
    upper edge of the rank's bucket, never above the maximum)."""
    v = np.sort(values.astype(np.int64))
    count, top = len(v), int(v[-1])

    def quantile(q: float) -> int:
        rank = max(math.ceil(q * count), 1)
        return min(_upper_edge(_bucket(int(v[rank - 1]))), top)

    return {
        "count": count,
        "mean_ns": float(int(v.sum())) / count,
        "p50_ns": quantile(0.5),
        "p99_ns": quantile(0.99),
        "p999_ns": quantile(0.999),
        "max_ns": top,
    }


@pytest.mark.parametrize(
    ("rate_hz", "fifo_priority"),
    [(250.0, 80), (1000.0, 80), (20000.0, 0)],
    ids=["250Hz", "1kHz", "20kHz-other"],
)
def test_realtime_accounting_identities(see_cfg, rate_hz, fifo_priority):
    """Per record: t_s * rate - tick = slots skipped before it. Per run: slots = ticks + skipped,
    gaps are flagged overruns, and the histograms summarise exactly the telemetry's lateness_ns
    and compute_ns. At 20 kHz under SCHED_OTHER slots are usually skipped, so the identities are
    exercised with gaps as well as without."""
    see_cfg.rate_hz = rate_hz
    with sf.Controller(
        see_cfg, sf.SimPlant.see(seed=1), clock="realtime", fifo_priority=fifo_priority
    ) as ctl:
        ctl.set_volume([3.0] * 3)
        ctl.run_for(1.0)
        ctl.stop()
        stats = ctl.stats()
        tel = ctl.telemetry()

    ticks, skipped, overruns = stats["ticks"], stats["skipped"], stats["overruns"]
    assert stats["telemetry_dropped"] == 0
    assert len(tel) == ticks > 0.5 * rate_hz
    np.testing.assert_array_equal(tel["tick"], np.arange(ticks))
    slots = slots_of(tel, rate_hz)
    np.testing.assert_allclose(tel["t_s"] * rate_hz, slots, rtol=0, atol=1e-6)

    # Every record: its slot minus its tick index is the number of slots skipped before it.
    gaps = np.diff(slots, prepend=-1) - 1
    assert slots[0] == 0 and np.all(gaps >= 0), "a slot was replayed"
    np.testing.assert_array_equal(slots - tel["tick"], np.cumsum(gaps))
    # A gap follows an overrun, and the record after it carries the OVERRUN flag.
    flagged = (tel["flags"] & T.OVERRUN) != 0
    np.testing.assert_array_equal(flagged, gaps > 0)
    # Only the last tick's overrun can skip slots no record follows.
    tail_overruns = overruns - int(flagged.sum())
    tail_skipped = skipped - int(gaps.sum())
    assert tail_overruns in (0, 1)
    assert (tail_skipped > 0) == (tail_overruns == 1)
    assert skipped >= overruns and (skipped == 0) == (overruns == 0)
    assert slots[-1] + 1 + tail_skipped == ticks + skipped
    assert stats["elapsed_s"] * rate_hz == pytest.approx(ticks + skipped, rel=1e-12)

    # The histograms hold exactly the telemetry's per-tick figures.
    for name, field in (("lateness", "lateness_ns"), ("compute", "compute_ns")):
        assert stats[name] == expected_summary(tel[field]), name
    assert np.all(tel["compute_ns"] > 0)


# ---------------------------------------------------------------- (3) require_realtime


def _impossible_cpus() -> list[int]:
    """A CPU the kernel has never heard of, and one beyond CPU_SETSIZE (1024)."""
    return [max(os.cpu_count() or 1, 1) + 64, 5000]


@pytest.mark.parametrize("cpu", _impossible_cpus())
def test_require_realtime_raises_when_affinity_is_refused(see_cfg, cpu):
    """Forced refusal: pinning to a CPU that does not exist. Required: RealtimeError naming it,
    and no loop thread left behind. Not required: the loop runs and reports the refusal."""
    before = len(loop_threads())
    with pytest.raises(sf.RealtimeError, match=f"CPU affinity {cpu}"):
        sf.Controller(
            see_cfg, sf.SimPlant.see(seed=1), clock="realtime", cpu=cpu, require_realtime=True
        ).start()
    assert len(loop_threads()) <= before  # the refused loop's thread was stopped and joined

    with sf.Controller(see_cfg, sf.SimPlant.see(seed=1), clock="realtime", cpu=cpu) as ctl:
        ctl.run_for(0.2)
        stats = ctl.stats()
    assert stats["realtime"]["cpu"] is None
    assert any(f"CPU affinity {cpu}" in r for r in stats["realtime"]["refused"])
    assert stats["ticks"] > 0


def test_require_realtime_here_either_grants_everything_or_raises(see_cfg):
    """Under this process's own privileges: either the loop starts with every request granted,
    or RealtimeError names exactly what a non-required loop reports as refused."""
    plant = sf.SimPlant.see(seed=1)
    before = len(loop_threads())
    try:
        ctl = sf.Controller(see_cfg, plant, clock="realtime", require_realtime=True).start()
    except sf.RealtimeError as e:
        assert len(loop_threads()) <= before
        with sf.Controller(see_cfg, sf.SimPlant.see(seed=1), clock="realtime") as ctl:
            refused = ctl.stats()["realtime"]["refused"]
        assert refused, "RealtimeError raised although nothing was refused"
        for reason in refused:
            assert reason.split(":")[0] in str(e)
    else:
        with ctl:
            ctl.run_for(0.2)
            rt = ctl.stats()["realtime"]
        assert rt["refused"] == []
        assert rt["fifo_priority"] == 80 and rt["memory_locked"] and rt["timer_slack_ns"] == 1


_CHILD = textwrap.dedent(
    """
    import json, os, resource, sys
    import softforce as sf
    mode, cpu = sys.argv[1], int(sys.argv[2])
    if mode == "unprivileged":
        # An ordinary user: no CAP_SYS_NICE or CAP_IPC_LOCK, RLIMIT_RTPRIO 0.
        resource.setrlimit(resource.RLIMIT_RTPRIO, (0, 0))
        os.setgid(65534)
        os.setuid(65534)
    out = {}
    for require in (True, False):
        try:
            with sf.Controller(sf.ControllerConfig.see_paper(), sf.SimPlant.see(seed=1),
                               clock="realtime", require_realtime=require, cpu=cpu) as ctl:
                ctl.run_for(0.2)
                out[str(require)] = {"realtime": ctl.stats()["realtime"],
                                     "ticks": ctl.stats()["ticks"]}
        except sf.RealtimeError as e:
            out[str(require)] = {"error": str(e)}
    print(json.dumps(out))
    """
)


def _child(mode: str, cpu: int) -> dict:
    proc = subprocess.run(
        [sys.executable, "-c", _CHILD, mode, str(cpu)],
        capture_output=True,
        text=True,
        timeout=60,
        cwd="/",
    )
    assert proc.returncode == 0, proc.stderr
    return json.loads(proc.stdout.strip().splitlines()[-1])


def _capabilities() -> int:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("CapEff:"):
                return int(line.split()[1], 16)
    return 0


CAP_SETGID, CAP_SETUID, CAP_IPC_LOCK, CAP_SYS_NICE = 6, 7, 14, 23


def _has(*caps: int) -> bool:
    return all(_capabilities() >> c & 1 for c in caps)


def _memlock_unbounded() -> bool:
    import resource

    return _has(CAP_IPC_LOCK) or resource.getrlimit(resource.RLIMIT_MEMLOCK)[0] == (
        resource.RLIM_INFINITY
    )


@pytest.mark.skipif(
    not (_has(CAP_SYS_NICE) and _memlock_unbounded()),
    reason="needs CAP_SYS_NICE and CAP_IPC_LOCK (or RLIMIT_MEMLOCK unlimited)",
)
def test_require_realtime_starts_when_everything_is_granted():
    """A privileged process (here root with CAP_SYS_NICE and CAP_IPC_LOCK) gets SCHED_FIFO,
    mlockall(MCL_CURRENT | MCL_FUTURE), timer slack and the CPU: require_realtime=True starts."""
    cpu = max(os.sched_getaffinity(0))
    granted = _child("privileged", cpu)
    for require in ("True", "False"):
        run = granted[require]
        assert "error" not in run, run
        rt = run["realtime"]
        assert rt["refused"] == [], rt
        assert rt["fifo_priority"] == 80 and rt["memory_locked"] is True
        assert rt["cpu"] == cpu and rt["timer_slack_ns"] == 1
        assert run["ticks"] > 0


@pytest.mark.skipif(
    not _has(CAP_SETGID, CAP_SETUID), reason="needs CAP_SETUID/CAP_SETGID to become a plain user"
)
def test_require_realtime_raises_for_an_unprivileged_user():
    """The same program after dropping to an unprivileged user is refused SCHED_FIFO and the
    memory lock: required, it raises RealtimeError naming both; not required, it runs and says
    so."""
    cpu = max(os.sched_getaffinity(0))
    refused = _child("unprivileged", cpu)
    error = refused["True"]["error"]
    assert "SCHED_FIFO priority 80" in error and "mlockall" in error, error
    rt = refused["False"]["realtime"]
    assert rt["fifo_priority"] is None and rt["memory_locked"] is False
    assert any("SCHED_FIFO" in r for r in rt["refused"]), rt
    assert any(r.startswith("mlockall") for r in rt["refused"]), rt
    assert rt["cpu"] == cpu  # affinity needs no privilege
    assert refused["False"]["ticks"] > 0


# (4) The overrun fault is tested deterministically in crates/sfa_core/tests/overrun.rs: a
# plant whose write() outlasts the period makes every tick overrun, which no Python-side load
# can promise on a given machine.
