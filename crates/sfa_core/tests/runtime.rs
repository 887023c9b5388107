//! The loop thread: accounting identities on both clocks, shutdown, and commands.

use std::time::{Duration, Instant};

use sfa_core::rt::RealtimeOptions;
use sfa_core::runtime::{ClockKind, LoopHandle};
use sfa_core::sim::SimPlant;
use sfa_core::telemetry;
use sfa_core::ControllerConfig;

#[test]
fn virtual_clock_runs_exactly_the_granted_ticks() {
    let cfg = ControllerConfig::sfa_paper();
    let h = LoopHandle::start(
        cfg,
        Box::new(SimPlant::sfa(1)),
        ClockKind::Virtual,
        RealtimeOptions::none(),
    )
    .unwrap();
    h.run_ticks(1000, || true).unwrap();
    h.run_ticks(1, || true).unwrap();
    let flat = h.take_telemetry();
    let layout = h.layout();
    let stats = h.stats();
    assert_eq!(stats.ticks, 1001);
    assert_eq!(flat.len(), 1001 * layout.width());
    let ticks = layout.column(&flat, telemetry::TICK);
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
    cfg.rate_hz = 1000.0;
    let h = LoopHandle::start(
        cfg,
        Box::new(SimPlant::see(1)),
        ClockKind::Realtime,
        RealtimeOptions::none(),
    )
    .unwrap();
    h.wait(Duration::from_millis(400), || true).unwrap();
    h.stop();
    let layout = h.layout();
    let flat = h.take_telemetry();
    let stats = h.stats();
    let ticks = layout.column(&flat, telemetry::TICK);
    let flags = layout.column(&flat, telemetry::FLAGS);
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
    let h = LoopHandle::start(
        ControllerConfig::sfa_paper(),
        Box::new(SimPlant::sfa(1)),
        ClockKind::Realtime,
        RealtimeOptions::none(),
    )
    .unwrap();
    let start = Instant::now();
    h.stop();
    h.stop();
    assert!(start.elapsed() < Duration::from_secs(1));
    assert!(!h.is_running());
    assert!(h.set_force(&[1.0]).is_err());
}
