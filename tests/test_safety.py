"""The safety envelope around the loop, tested from outside it: other Python threads, signals,
an injected panic, undrained telemetry, skipped slots. Judged by the simulated plant (its true
force, its pump volumes) and by counters that must add up, never by the estimator alone.

Wall-clock bounds are upper bounds with slack for a loaded 2-core CI machine; each is stated as
the property it checks. Waits are on conditions with a deadline (`wait_for`), never bare sleeps.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
from waiting import wait_for

import softforce as sf
from softforce.telemetry import FAULTS, VOLUME_GUARD

PERIOD_S = 1 / 250
CODE = {name: code for code, name in FAULTS.items() if name}


def realtime(plant=None, cfg=None, **cfg_overrides):
    cfg = cfg or sf.ControllerConfig.sfa_paper()
    for name, value in cfg_overrides.items():
        setattr(cfg, name, value)
    return sf.Controller(cfg, plant or sf.SimPlant.sfa(seed=1), clock="realtime")


def in_thread(target):
    """Start `target` on a daemon thread; returns (thread, results list, errors list)."""
    results, errors = [], []

    def run():
        try:
            results.append(target())
        except BaseException as e:  # noqa: BLE001 - reported to the test
            errors.append(e)

    thread = threading.Thread(target=run, daemon=True)
    thread.start()
    return thread, results, errors


# ------------------------------------------------------------------ threads


@pytest.mark.wallclock
@pytest.mark.parametrize("clock", ["realtime", "virtual"])
def test_other_threads_read_state_while_run_for_waits(clock):
    """A monitoring thread reads fault, stats(), telemetry(), running and config while the main
    thread is inside run_for. No call waits for run_for: the slowest answers in under 0.5 s (a
    third of the run; before the fix the first call blocked until run_for ended, and the bound
    leaves room for a loaded 2-core machine descheduling the thread), the median in under 5 ms,
    and the loop keeps ticking meanwhile."""
    plant = sf.SimPlant.sfa(seed=1)
    with sf.Controller(sf.ControllerConfig.sfa_paper(), plant, clock=clock) as ctl:
        ctl.set_volume([3.0])
        done = threading.Event()
        latencies, ticks_seen, records = [], [], []

        def monitor():
            while not done.is_set():
                for call in (
                    lambda: ctl.fault,
                    ctl.stats,
                    ctl.telemetry,
                    lambda: ctl.running,
                    lambda: ctl.config,
                ):
                    start = time.monotonic()
                    out = call()
                    latencies.append(time.monotonic() - start)
                    if isinstance(out, dict):
                        ticks_seen.append(out["ticks"])
                    if isinstance(out, np.ndarray):
                        records.append(len(out))

        thread = threading.Thread(target=monitor, daemon=True)
        thread.start()
        assert wait_for(lambda: len(latencies) > 0, 2.0) is not None
        ctl.run_for(1.5 if clock == "realtime" else 600.0)
        done.set()
        thread.join(2.0)
        assert not thread.is_alive()
        total = ctl.stats()["ticks"]
    assert len(latencies) > 50, f"only {len(latencies)} calls during run_for"
    assert max(latencies) < 0.5, f"slowest call {max(latencies) * 1e3:.1f} ms"
    assert np.median(latencies) < 0.005, f"median call {np.median(latencies) * 1e3:.1f} ms"
    assert len(set(ticks_seen)) > 5, "the loop ticked while the monitor read"
    assert sum(records) > 0 and sum(records) <= total


@pytest.mark.rt
@pytest.mark.parametrize("clock", ["realtime", "virtual"])
def test_stop_from_another_thread_ends_run_for_within_a_period(clock):
    """stop() from another thread: the run_for in the main thread raises StoppedError within
    100 ms of it (one period is 4 ms; the rest is CI slack), not at the end of the run."""
    with sf.Controller(
        sf.ControllerConfig.sfa_paper(), sf.SimPlant.sfa(seed=1), clock=clock
    ) as ctl:
        stopped_at = []

        def stopper():
            assert wait_for(lambda: ctl.stats()["ticks"] > 25, 5.0) is not None
            stopped_at.append(time.monotonic())
            ctl.stop()

        thread, _, errors = in_thread(stopper)
        with pytest.raises(sf.StoppedError):
            ctl.run_for(10.0 if clock == "realtime" else 100_000.0)
        returned_at = time.monotonic()
        thread.join(2.0)
        assert not errors, errors
        assert not ctl.running
        with pytest.raises(sf.ControllerError):
            ctl.set_volume([2.0])
    took_s = returned_at - stopped_at[0]
    assert took_s < 0.1, f"run_for returned {took_s * 1e3:.0f} ms after stop()"


@pytest.mark.wallclock
def test_ctrl_c_reaches_run_for_while_another_thread_polls():
    """SIGINT during a real-time run_for, with a thread calling stats() in a tight loop (the
    old deadlock): KeyboardInterrupt within 0.5 s of the signal (the signal check runs every
    20 ms)."""
    with realtime() as ctl:
        done = threading.Event()

        def poll():
            while not done.is_set():
                ctl.stats()

        in_thread(poll)
        sent_at = []
        entering = threading.Event()

        def interrupt():
            # 25 ticks (100 ms) after the main thread set `entering`, it is inside run_for
            assert entering.wait(5.0)
            ticks = ctl.stats()["ticks"]
            assert wait_for(lambda: ctl.stats()["ticks"] > ticks + 25, 5.0) is not None
            sent_at.append(time.monotonic())
            os.kill(os.getpid(), signal.SIGINT)

        _, _, interrupt_errors = in_thread(interrupt)
        try:
            with pytest.raises(KeyboardInterrupt):
                entering.set()
                ctl.run_for(10.0)
        except pytest.fail.Exception:
            # say why (a failure seen once under heavy load): did the signal go out at all?
            pytest.fail(
                f"run_for ended without KeyboardInterrupt; signal sent: {bool(sent_at)}, "
                f"interrupting thread: {interrupt_errors or 'no error'}"
            )
        took_s = time.monotonic() - sent_at[0]
        done.set()
    assert took_s < 0.5, f"KeyboardInterrupt {took_s * 1e3:.0f} ms after SIGINT"


# ------------------------------------------------------------------ e-stop


def _first_faulted(tel, fault):
    rows = np.flatnonzero(tel["fault"] == CODE[fault])
    assert len(rows) > 0, f"no record with fault {fault}"
    return rows[0]


@pytest.mark.wallclock
def test_estop_from_a_thread_stops_the_pumps_at_the_next_tick():
    """estop() from another thread while the SFA inflates at full flow: `fault` says estop at
    once, the next tick commands zero flow, the pump volume stops moving (after the pump's
    15 ms lag), and clear_fault() resumes in idle with the pumps under control again."""
    with realtime() as ctl:
        ctl.set_volume([4.5])
        assert wait_for(lambda: ctl.stats()["ticks"] > 50, 5.0) is not None

        def estop():
            tick_before = ctl.stats()["ticks"]
            ctl.estop()
            return tick_before, ctl.fault

        thread, results, errors = in_thread(estop)
        thread.join(2.0)
        assert not errors, errors
        tick_before, fault_at_once = results[0]
        assert fault_at_once == "estop"
        ctl.run_for(0.3)
        tel = ctl.telemetry()
        ctl.clear_fault()
        assert ctl.fault is None, "clear_fault returns once the loop applied it"
        target_ml = tel["volume_ml"][-1, 0] + 0.5
        ctl.set_volume([target_ml])
        ctl.run_for(0.5)
        after = ctl.telemetry()
    first = _first_faulted(tel, "estop")
    # the tick counter read just before estop() may lag the loop by a tick
    assert tel["tick"][first] <= tick_before + 2, (tel["tick"][first], tick_before)
    assert tel["flow_cmd_ml_s"][first - 1, 0] > 1.0, "it was inflating"
    assert np.all(tel["flow_cmd_ml_s"][first:] == 0.0)
    settled = tel["volume_ml"][first + 25 :, 0]  # 100 ms later: the pump lag is 15 ms
    assert np.ptp(settled) < 1e-3, f"volume still moving by {np.ptp(settled)} ml"
    # `after` starts where `tel` was taken: the e-stop's last records (the drain thread may
    # hold a few more on a loaded machine), then none faulted once the clear applied
    cleared = np.flatnonzero(after["fault"] == 0)
    assert len(cleared) > 0, "the clear applied"
    assert np.all(after["fault"][: cleared[0]] == CODE["estop"]), "only the e-stop before it"
    assert np.all(after["fault"][cleared[0] :] == 0), "and no fault after it"
    assert after["volume_ml"][-1, 0] == pytest.approx(target_ml, abs=0.05), "pumps work again"


@pytest.mark.wallclock
def test_estop_from_a_signal_handler_during_run_for():
    """A Python signal handler calls estop() (it runs in the main thread while run_for waits):
    the loop latches estop within 20 ms of signal-check delay plus a tick (here bounded at
    15 ticks = 60 ms), and run_for goes on to its end."""
    with realtime() as ctl:
        previous = signal.signal(signal.SIGUSR1, lambda *_: ctl.estop())
        try:
            ctl.set_volume([4.5])
            sent = []

            def send():
                assert wait_for(lambda: ctl.stats()["ticks"] > 50, 5.0) is not None
                sent.append(ctl.stats()["ticks"])
                os.kill(os.getpid(), signal.SIGUSR1)

            in_thread(send)
            ctl.run_for(0.5)
        finally:
            signal.signal(signal.SIGUSR1, previous)
        tel = ctl.telemetry()
        assert ctl.fault == "estop"
    first = _first_faulted(tel, "estop")
    assert tel["tick"][first] - sent[0] <= 15
    assert np.all(tel["flow_cmd_ml_s"][first:] == 0.0)


def _ignore_sigint_and_sighup() -> None:
    """What a child of nohup, or a background job without job control, starts with."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGHUP, signal.SIG_IGN)


@pytest.mark.wallclock
@pytest.mark.parametrize(
    ("sig", "code", "ignored_at_start"),
    [
        (signal.SIGINT, 130, False),
        (signal.SIGTERM, 143, False),
        (signal.SIGHUP, 129, False),
        (signal.SIGQUIT, 131, False),
        (signal.SIGINT, 130, True),
        (signal.SIGHUP, 129, True),
    ],
)
def test_the_cli_estops_and_exits_cleanly_on_a_signal(sig, code, ignored_at_start):
    """`softforce demo --realtime` interrupted mid-run by Ctrl-C, kill, a closed terminal or
    Ctrl-\\, also when started with SIGINT and SIGHUP ignored (nohup, a background job): it
    e-stops and exits with 128 + signal, no traceback."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "softforce", "demo", "--realtime", "--plant", "sim-sfa"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        preexec_fn=_ignore_sigint_and_sighup if ignored_at_start else None,
    )
    try:
        # The first progress line means the controller runs inside the signal guard.
        line = proc.stdout.readline()
        while line and "steady-state error" not in line:
            line = proc.stdout.readline()
        time.sleep(0.3)  # let it get into the first step; only the timing of the kill
        proc.send_signal(sig)
        _, err = proc.communicate(timeout=10)
    finally:
        proc.kill()
    assert proc.returncode == code, err
    assert "Traceback" not in err, err


# ------------------------------------------------------------------ bounded memory


@pytest.mark.wallclock
def test_undrained_realtime_telemetry_stays_within_capacity():
    """Nobody calls telemetry() for 1200 ticks with capacity 300: at most 300 records are held,
    they are the newest (consecutive ticks up to the last), and records held + dropped = ticks."""
    with realtime(telemetry_capacity=300) as ctl:
        assert wait_for(lambda: ctl.stats()["ticks"] >= 1200, 15.0) is not None
        ctl.stop()
        tel = ctl.telemetry()
        stats = ctl.stats()
    assert len(tel) <= 300
    assert len(tel) + stats["telemetry_dropped"] == stats["ticks"]
    assert tel["tick"][-1] == stats["ticks"] - 1
    np.testing.assert_array_equal(np.diff(tel["tick"]), 1)


@pytest.mark.wallclock
def test_run_for_drains_within_capacity_and_the_virtual_clock_drops_nothing():
    with realtime(telemetry_capacity=200) as ctl:
        ctl.run_for(2.0)
        ctl.stop()
        tel, stats = ctl.telemetry(), ctl.stats()
    assert len(tel) <= 200 and len(tel) + stats["telemetry_dropped"] == stats["ticks"]
    cfg = sf.ControllerConfig.sfa_paper()
    cfg.telemetry_capacity = 200
    with sf.Controller(cfg, sf.SimPlant.sfa(seed=1)) as ctl:
        ctl.run_for(10.0)
        tel, stats = ctl.telemetry(), ctl.stats()
    assert len(tel) == stats["ticks"] == 2500 and stats["telemetry_dropped"] == 0


# ------------------------------------------------------------------ panic guard


@pytest.mark.wallclock
@pytest.mark.parametrize("clock", ["virtual", "realtime"])
def test_a_panic_in_the_loop_latches_internal_error_and_nothing_hangs(clock):
    """An injected panic in the loop thread: the fault is internal_error with the panic's
    message, the loop is marked finished, the waiting run_for raises ControllerError (within
    1 s), later calls raise instead of spinning, and the telemetry before it is kept."""
    with sf.Controller(
        sf.ControllerConfig.sfa_paper(), sf.SimPlant.sfa(seed=1), clock=clock
    ) as ctl:
        ctl.set_volume([3.0])
        ctl.run_for(0.2)
        ctl._loop._inject_panic()
        start = time.monotonic()
        with pytest.raises(sf.ControllerError, match="internal_error"):
            ctl.run_for(5.0)
        took_s = time.monotonic() - start
        assert ctl.fault == "internal_error"
        assert "injected" in ctl.panic_message
        assert not ctl.running
        with pytest.raises(sf.ControllerError, match="injected"):
            ctl.set_force([1.0])
        tel = ctl.telemetry()
    assert took_s < 1.0
    assert len(tel) >= 45 and np.all(np.diff(tel["tick"]) == 1)


# ------------------------------------------------------------------ honest derivatives


def _clamped_step(stall_every=0, stall_periods=3):
    """SFA clamped at 60 %, a 0 -> 4 N step; with `stall_every`, a stall of `stall_periods`
    slots is injected every that many ticks during the rise (virtual clock: deterministic)."""
    cfg = sf.ControllerConfig.sfa_paper()
    with sf.Controller(cfg, sf.SimPlant.sfa(seed=1)) as ctl:
        ctl.set_volume([3.0])
        ctl.run_for(2.0)
        ctl.sim.clamp()
        ctl.run_for(0.5)
        ctl.telemetry()
        ctl.set_force([4.0])
        for _ in range(25 if stall_every else 1):
            if stall_every:
                ctl._loop._inject_stall(stall_periods)
            ctl.run_for((stall_every or 25 * 10) * PERIOD_S)
        ctl.run_for(3.0)
        return ctl.telemetry(), ctl.stats()


def test_skipped_slots_keep_the_accounting_and_cause_no_derivative_spike():
    """Stalls of 3 slots every 10 ticks through a force step. The accounting identity holds
    (elapsed = (ticks + skipped) periods; t_s jumps 4 periods after each stall), the estimate
    stays as close to the simulated force sensor across a stall as elsewhere (with the nominal
    period the volume step of a stall read as 4x the flow: a ~1 N spike), and the true force
    settles as without stalls."""
    tel, stats = _clamped_step(stall_every=10)
    base, _ = _clamped_step()
    assert stats["skipped"] == 25 * 3 and stats["overruns"] == 25
    assert stats["elapsed_s"] == pytest.approx((stats["ticks"] + stats["skipped"]) * PERIOD_S)
    jumps = np.flatnonzero(np.round(np.diff(tel["t_s"]) / PERIOD_S) == 4)
    assert len(jumps) == 25
    # estimate - true changes slowly (the robot's unmodelled effects); a spike is a jump of it
    # across the stall, from the tick before to the tick after
    error = tel["force_n"][:, 0] - tel["force_true_n"][:, 0]
    jump = np.abs(error[jumps + 1] - error[jumps])
    steady = np.abs(np.diff(error[:300]))
    print(
        f"\nchange of (estimate - true) across a stall: max {jump.max():.3f} N, "
        f"tick to tick before the step: max {steady.max():.3f} N"
    )
    assert jump.max() < steady.max() + 0.25
    final = np.mean(tel["force_true_n"][-250:, 0])
    final_base = np.mean(base["force_true_n"][-250:, 0])
    # settles as without stalls, at the paper-sized error of Table II (worst cell 1.02 N)
    assert abs(final - final_base) < 0.05 and abs(final - 4.0) < 1.0


def test_the_volume_limit_refuses_flow_past_it_without_a_fault():
    """Flow at the limit towards volume_max_ml: the pump stops there (within the pump's lag),
    the VOLUME_GUARD flag says why, and it is a status, not a fault: flow back is allowed."""
    cfg = sf.ControllerConfig.sfa_paper()
    with sf.Controller(cfg, sf.SimPlant.sfa(seed=1)) as ctl:
        ctl.set_flow([cfg.flow_limit_ml_s])
        ctl.run_for(3.0)
        tel = ctl.telemetry()
        ctl.set_flow([-1.0])
        ctl.run_for(0.5)
        back = ctl.telemetry()
        assert ctl.fault is None
    at_max = tel["volume_ml"][:, 0] >= cfg.volume_max_ml
    guarded = at_max & ((tel["flags"] & VOLUME_GUARD) != 0)
    assert at_max.any() and np.array_equal(guarded, at_max)
    assert tel["volume_ml"][:, 0].max() <= cfg.volume_max_ml + 0.1  # 15 ms lag at 5 ml/s
    assert np.all(tel["flow_cmd_ml_s"][guarded, 0] <= 0.0)
    assert back["volume_ml"][-1, 0] < tel["volume_ml"][-1, 0] - 0.3
