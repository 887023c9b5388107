//! The loop thread: accounting identities on both clocks, shutdown, and commands.

use std::time::{Duration, Instant};

use sfa_core::control::Fault;
use sfa_core::environment::SimCommand;
use sfa_core::runtime::sched::RealtimeOptions;
use sfa_core::runtime::telemetry;
use sfa_core::runtime::{ClockKind, Command, LoopHandle};
use sfa_core::ControllerConfig;
use sfa_core::CoreError;
use sfa_sim::robot::SimPlant;

/// The loop on a simulated plant, asking for no real-time privileges.
fn start(cfg: ControllerConfig, plant: SimPlant, clock: ClockKind) -> LoopHandle {
    LoopHandle::start_simulated(cfg, Box::new(plant), clock, RealtimeOptions::none()).unwrap()
}

#[test]
fn virtual_clock_runs_exactly_the_granted_ticks() {
    let cfg = ControllerConfig::sfa_paper();
    let h = start(cfg, SimPlant::sfa(1), ClockKind::Virtual);
    h.run_ticks(1000, || true).unwrap();
    h.run_ticks(1, || true).unwrap();
    let flat = h.take_telemetry();
    let layout = h.layout();
    let stats = h.stats();
    assert_eq!(stats.ticks, 1001);
    assert_eq!(flat.len(), 1001 * layout.width());
    let ticks = as_f64(layout.int_column(&flat, telemetry::TICK));
    let t_s = layout.column(&flat, telemetry::T_S);
    for (i, (tick, t)) in ticks.iter().zip(&t_s).enumerate() {
        assert_eq!(*tick, i as f64);
        assert_eq!(*t, i as f64 / 250.0);
    }
}

#[test]
fn realtime_clock_skips_and_counts_every_missed_slot() {
    // Each record's scheduled time names its grid slot. Slots between two records were skipped,
    // and the record after a gap carries the OVERRUN flag. So: the gaps add up to the skipped
    // count (less any skip after the last record, which only the last tick's overrun can cause),
    // and flagged records match counted overruns the same way. No slot is ever replayed.
    let mut cfg = ControllerConfig::see_paper();
    cfg.law.rate_hz = 1000.0;
    let h = start(cfg, SimPlant::see(1), ClockKind::Realtime);
    h.wait(Duration::from_millis(400), || true).unwrap();
    h.stop();
    let layout = h.layout();
    let flat = h.take_telemetry();
    let stats = h.stats();
    let ticks = as_f64(layout.int_column(&flat, telemetry::TICK));
    let flags = as_f64(layout.int_column(&flat, telemetry::FLAGS));
    let slots: Vec<u64> = layout
        .column(&flat, telemetry::T_S)
        .iter()
        .map(|t| (t * 1000.0).round() as u64)
        .collect();
    assert_eq!(ticks.len() as u64, stats.ticks);
    assert!(
        stats.ticks > 100,
        "only {} ticks in 400 ms at 1 kHz",
        stats.ticks
    );
    assert_eq!(slots[0], 0);
    let mut gaps = 0;
    let mut flagged = 0;
    for i in 1..slots.len() {
        assert!(slots[i] > slots[i - 1], "slot replayed at record {i}");
        let gap = slots[i] - slots[i - 1] - 1;
        let overrun_flag = (flags[i] as u32) & telemetry::flags::OVERRUN != 0;
        assert_eq!(
            gap > 0,
            overrun_flag,
            "record {i}: gap {gap}, flag {overrun_flag}"
        );
        gaps += gap;
        flagged += u64::from(overrun_flag);
    }
    let (tail_skips, tail_overruns) = (stats.skipped - gaps, stats.overruns - flagged);
    assert!(tail_overruns <= 1, "{stats:?}");
    assert_eq!(tail_skips > 0, tail_overruns == 1, "{stats:?}");
    assert_eq!(
        slots.last().copied().unwrap() + 1 + tail_skips,
        stats.ticks + stats.skipped
    );
}

#[test]
fn stop_returns_promptly_and_is_idempotent() {
    let h = start(
        ControllerConfig::sfa_paper(),
        SimPlant::sfa(1),
        ClockKind::Realtime,
    );
    let start = Instant::now();
    h.stop();
    h.stop();
    assert!(start.elapsed() < Duration::from_secs(1));
    assert!(!h.is_running());
    assert!(h.set_force(&[1.0]).is_err());
}

#[test]
fn stop_from_another_thread_ends_a_wait_within_a_period() {
    let h = start(
        ControllerConfig::sfa_paper(),
        SimPlant::sfa(1),
        ClockKind::Realtime,
    );
    std::thread::scope(|s| {
        let waiter = s.spawn(|| {
            let result = h.wait(Duration::from_secs(10), || true);
            (result, Instant::now())
        });
        while h.stats().ticks < 10 {
            std::thread::sleep(Duration::from_millis(1));
        }
        let stopped_at = Instant::now();
        h.stop();
        let (result, returned_at) = waiter.join().unwrap();
        assert!(matches!(result, Err(CoreError::Stopped)), "{result:?}");
        // one period is 4 ms; the rest is slack for a loaded machine
        let took = returned_at.saturating_duration_since(stopped_at);
        assert!(took < Duration::from_millis(100), "{took:?}");
    });
}

#[test]
fn estop_latches_at_the_next_tick_and_clear_fault_leaves_it() {
    let cfg = ControllerConfig::sfa_paper();
    let h = start(cfg, SimPlant::sfa(1), ClockKind::Virtual);
    h.set_volume(&[4.0]).unwrap();
    h.run_ticks(100, || true).unwrap();
    h.estop();
    assert_eq!(h.fault(), Some(Fault::Estop), "shown at once");
    h.run_ticks(10, || true).unwrap();
    let layout = h.layout();
    let flat = h.take_telemetry();
    let fault = as_f64(layout.int_column(&flat, telemetry::FAULT));
    let flow = layout.column(&flat, layout.flow_cmd_ml_s());
    assert!(flow[99] > 0.0, "inflating before");
    assert_eq!(
        fault[100],
        f64::from(Fault::Estop as u8),
        "the very next tick"
    );
    assert!(flow[100..].iter().all(|q| *q == 0.0));
    h.clear_fault().unwrap();
    h.run_ticks(1, || true).unwrap();
    assert_eq!(h.fault(), None);
    assert_eq!(h.stats().mode, 0, "resumes in idle");
}

#[test]
fn a_stop_right_after_an_estop_runs_the_tick_that_latches_and_records_it() {
    // Ctrl-C e-stops and stops at once, between two ticks: the telemetry and the recordings
    // ended with records showing no fault, and a file said "faults: none". The shutdown now
    // runs that one tick first, on both clocks; with nothing pending it adds none.
    for clock in [ClockKind::Virtual, ClockKind::Realtime] {
        let h = start(ControllerConfig::sfa_paper(), SimPlant::sfa(1), clock);
        h.set_volume(&[4.0]).unwrap();
        if clock == ClockKind::Virtual {
            h.run_ticks(50, || true).unwrap();
        } else {
            let deadline = Instant::now() + Duration::from_secs(10);
            while h.stats().ticks < 50 && Instant::now() < deadline {
                std::thread::sleep(Duration::from_millis(4));
            }
        }
        h.estop();
        h.stop();
        let layout = h.layout();
        let flat = h.take_telemetry();
        let fault = as_f64(layout.int_column(&flat, telemetry::FAULT));
        let flow = layout.column(&flat, layout.flow_cmd_ml_s());
        let last = fault.len() - 1;
        assert_eq!(fault[last], f64::from(Fault::Estop as u8), "{clock:?}");
        assert_eq!(flow[last], 0.0, "{clock:?}");
        assert_eq!(
            h.stats().ticks,
            fault.len() as u64,
            "{clock:?}: every tick recorded"
        );
        if clock == ClockKind::Virtual {
            assert_eq!(
                fault.len(),
                51,
                "granted 50, and the one that latched the e-stop"
            );
        }
    }
    let h = start(
        ControllerConfig::sfa_paper(),
        SimPlant::sfa(1),
        ClockKind::Virtual,
    );
    h.run_ticks(50, || true).unwrap();
    h.stop();
    assert_eq!(
        h.stats().ticks,
        50,
        "no e-stop pending: no tick after the granted ones"
    );
}

#[test]
fn a_panic_in_the_loop_is_reported_and_nothing_spins() {
    let h = start(
        ControllerConfig::sfa_paper(),
        SimPlant::sfa(1),
        ClockKind::Virtual,
    );
    h.run_ticks(50, || true).unwrap();
    h.send(Command::InjectPanic).unwrap();
    let result = h.run_ticks(50, || true);
    assert!(
        matches!(result, Err(CoreError::LoopDied { .. })),
        "{result:?}"
    );
    assert_eq!(h.fault(), Some(Fault::InternalError));
    assert!(h.panic_message().unwrap().contains("injected"));
    assert!(!h.is_running());
    assert!(matches!(h.idle(), Err(CoreError::LoopDied { .. })));
    assert_eq!(h.take_telemetry().len(), 50 * h.layout().width());
}

#[test]
fn an_injected_stall_skips_slots_on_the_virtual_clock_and_the_books_balance() {
    let h = start(
        ControllerConfig::sfa_paper(),
        SimPlant::sfa(1),
        ClockKind::Virtual,
    );
    h.run_ticks(10, || true).unwrap();
    h.send(Command::InjectStall { periods: 3 }).unwrap();
    h.run_ticks(10, || true).unwrap();
    let stats = h.stats();
    assert_eq!((stats.ticks, stats.skipped, stats.overruns), (20, 3, 1));
    assert_eq!(stats.elapsed_s, 23.0 / 250.0);
    let layout = h.layout();
    let flat = h.take_telemetry();
    let slots: Vec<f64> = layout
        .column(&flat, telemetry::T_S)
        .iter()
        .map(|t| (t * 250.0).round())
        .collect();
    assert_eq!(
        slots[10] - slots[9],
        1.0,
        "the stall overruns the tick it is applied in"
    );
    assert_eq!(slots[11] - slots[10], 4.0, "then three slots are skipped");
}

/// An integer telemetry column as numbers (the slots hold the integers' bits).
#[test]
fn an_estop_reaches_a_recording_tap_the_loop_was_waiting_on() {
    // Virtual clock, the recorder slower than the loop (zstd at level 14 is): the loop waits
    // in push_tap for room when Ctrl-C e-stops and stops. That wait used to give up on the
    // shutdown, so the tick that latches the e-stop never ran and the file ended without it.
    let h = start(
        ControllerConfig::sfa_paper(),
        SimPlant::sfa(1),
        ClockKind::Virtual,
    );
    let mut tap = h.take_tap().unwrap();
    let width = h.layout().width();
    h.set_volume(&[2.0]).unwrap();
    // Nobody reads the tap yet: the loop fills it and waits in the tick it is on; run_ticks
    // gives up at the first keep_going poll (every 20 ms) that finds no tick run since the
    // last.
    let mut ticks_seen = u64::MAX;
    h.run_ticks(1_000_000, || {
        let ticks = h.stats().ticks;
        std::mem::replace(&mut ticks_seen, ticks) != ticks
    })
    .unwrap();
    assert!(h.stats().ticks < 1_000_000, "the tap never filled");
    h.estop();
    let mut records = Vec::new();
    std::thread::scope(|s| {
        let stopping = s.spawn(|| h.stop());
        // The tap still full, let the loop see the shutdown: the old loop gave up on it
        // within one park of its wait (200 us) and finished here; the mended one waits for
        // room, the e-stop still to be recorded.
        let full_until = Instant::now() + Duration::from_millis(100);
        while !tap.loop_finished() && Instant::now() < full_until {
            std::thread::sleep(Duration::from_millis(1));
        }
        let deadline = Instant::now() + Duration::from_secs(10);
        while !tap.loop_finished() {
            tap.read_into(&mut records);
            assert!(Instant::now() < deadline, "the loop never finished");
            std::thread::sleep(Duration::from_millis(1));
        }
        tap.read_into(&mut records); // the last record, pushed before `finished`
        stopping.join().unwrap();
    });
    let last = &records[records.len() - width..];
    assert_eq!(
        telemetry::slot_int(last[telemetry::FAULT]),
        i64::from(Fault::Estop as u8),
        "the recording ends with the e-stop"
    );
    assert_eq!(
        records.len() / width,
        h.stats().ticks as usize,
        "every tick"
    );
}

fn as_f64(column: Vec<i64>) -> Vec<f64> {
    column.into_iter().map(|v| v as f64).collect()
}

#[test]
fn an_environment_change_applies_at_the_next_tick_boundary_and_only_to_a_simulated_robot() {
    let h = start(
        ControllerConfig::sfa_paper(),
        SimPlant::sfa(1),
        ClockKind::Virtual,
    );
    assert!(h.is_simulated());
    h.run_ticks(10, || true).unwrap();
    h.sim(SimCommand::Load {
        force_n: [0.0, 0.0, 2.0],
    })
    .unwrap();
    h.run_ticks(5, || true).unwrap();
    let layout = h.layout();
    let force_true_n = layout.column(&h.take_telemetry(), layout.force_true_n());
    // Applied before tick 10 reads its sample, which was measured at the end of tick 9: the
    // load is in the physics from tick 10 on and in the measured true force from tick 11.
    assert_eq!(force_true_n[..11], [0.0; 11]);
    assert_eq!(force_true_n[11..], [2.0; 4]);
    assert_eq!(h.stats().commands, 0, "not a loop command");

    // The same robot started as a plain plant has no environment queue.
    let plain = LoopHandle::start(
        ControllerConfig::sfa_paper(),
        Box::new(SimPlant::sfa(1)),
        ClockKind::Virtual,
        RealtimeOptions::none(),
    )
    .unwrap();
    assert!(!plain.is_simulated());
    assert!(matches!(
        plain.sim(SimCommand::Clamp),
        Err(CoreError::NotSimulated)
    ));
}
