//! The overrun streak fault, made deterministic: a test-only plant whose `write` busy-waits
//! longer than the period whenever it is commanded to move, so every tick that commands flow
//! overruns, on a quiet machine or a loaded one (load only makes the tick longer). The loop
//! must latch `overrun` after exactly `overrun_fault_streak` overruns in a row, command zero
//! flow from then on (which ends the overruns: zero flow is a fast write), and keep every
//! telemetry record.

use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use sfa_core::control::Fault;
use sfa_core::plant::{Plant, Sample};
use sfa_core::runtime::sched::{self, RealtimeOptions};
use sfa_core::runtime::telemetry::{self, flags};
use sfa_core::runtime::{ClockKind, LoopHandle};
use sfa_core::ControllerConfig;

const RATE_HZ: f64 = 500.0; // period 2 ms
const BUSY_NS: u64 = 3_000_000; // 1.5 periods

/// One channel; constant, valid, always-fresh samples; `write` busy-waits BUSY_NS when any flow
/// is nonzero and logs the largest |flow| of every write.
struct SlowPlant {
    writes: Arc<Mutex<Vec<f64>>>,
    /// The plant's clock (s): each write and each skipped slot moves it on, so every sample is new.
    time_s: f64,
}

impl Plant for SlowPlant {
    fn channels(&self) -> usize {
        1
    }
    fn axes(&self) -> usize {
        0
    }
    fn read(&mut self, out: &mut Sample) {
        out.pressure_kpa[0] = 100.0;
        out.volume_ml[0] = 2.5;
        out.fresh = true;
        out.time_s = self.time_s;
    }
    fn elapse(&mut self, extra_s: f64) {
        self.time_s += extra_s;
    }
    fn write(&mut self, flow_cmd_ml_s: &[f64], period_s: f64) {
        self.time_s += period_s;
        let moving = flow_cmd_ml_s.iter().fold(0.0f64, |m, q| m.max(q.abs()));
        if moving > 0.0 {
            let until = sched::now_ns() + BUSY_NS;
            while sched::now_ns() < until {
                std::hint::spin_loop();
            }
        }
        // Capacity reserved up front (see `slow_plant`); a test plant, so a lock is fine.
        self.writes.lock().unwrap().push(moving);
    }
}

fn slow_plant() -> (Box<dyn Plant>, Arc<Mutex<Vec<f64>>>) {
    let writes = Arc::new(Mutex::new(Vec::with_capacity(100_000)));
    (
        Box::new(SlowPlant {
            writes: writes.clone(),
            time_s: 0.0,
        }),
        writes,
    )
}

/// SCHED_OTHER on purpose: a SCHED_FIFO thread busy 150 % of every period would hog a CPU.
fn config(streak: u32) -> ControllerConfig {
    let mut cfg = ControllerConfig::sfa_paper();
    cfg.law.rate_hz = RATE_HZ;
    cfg.limits.overrun_fault_streak = streak;
    cfg.runtime.telemetry_capacity = 1 << 14;
    cfg
}

fn has(flag_field: f64, bit: u32) -> bool {
    (flag_field as u32) & bit != 0
}

#[test]
fn a_streak_of_overruns_latches_the_fault_with_zero_flow_and_keeps_telemetry() {
    const STREAK: u32 = 5;
    let (plant, writes) = slow_plant();
    let h = LoopHandle::start(
        config(STREAK),
        plant,
        ClockKind::Realtime,
        RealtimeOptions::none(),
    )
    .unwrap();
    h.set_flow(&[1.0]).unwrap();
    let deadline = Instant::now() + Duration::from_secs(5);
    while h.fault().is_none() && Instant::now() < deadline {
        h.wait(Duration::from_millis(5), || true).unwrap();
    }
    assert_eq!(
        h.fault(),
        Some(Fault::Overrun),
        "no overrun fault in 5 s: {:?}",
        h.stats()
    );
    // Latched: a new flow command is refused, the pumps stay stopped.
    h.set_flow(&[1.0]).unwrap();
    h.wait(Duration::from_millis(100), || true).unwrap();
    h.stop();

    let stats = h.stats();
    let layout = h.layout();
    let flat = h.take_telemetry();
    let ticks = as_f64(layout.int_column(&flat, telemetry::TICK));
    let fault = as_f64(layout.int_column(&flat, telemetry::FAULT));
    let flag = as_f64(layout.int_column(&flat, telemetry::FLAGS));
    let mode = as_f64(layout.int_column(&flat, telemetry::MODE));
    let flow = layout.column(&flat, layout.flow_cmd_ml_s());
    let slots: Vec<u64> = layout
        .column(&flat, telemetry::T_S)
        .iter()
        .map(|t| (t * RATE_HZ).round() as u64)
        .collect();

    // Telemetry kept: every tick has its record, in order, none dropped.
    assert_eq!(stats.fault, Some(Fault::Overrun));
    assert_eq!(Fault::Overrun.name(), "overrun");
    assert_eq!(stats.telemetry_dropped, 0);
    assert_eq!(ticks.len() as u64, stats.ticks);
    assert!(ticks.iter().enumerate().all(|(i, t)| *t == i as f64));

    // The first faulted record f: before it no fault, from it on the fault, zero flow, idle.
    let f = fault
        .iter()
        .position(|&c| c == f64::from(Fault::Overrun as u8))
        .expect("a record with the overrun fault");
    let n = STREAK as usize;
    assert!(
        f >= n,
        "latched at record {f}, before {n} overruns could have happened"
    );
    assert!(fault[..f].iter().all(|&c| c == 0.0));
    for i in f..ticks.len() {
        assert_eq!(fault[i], f64::from(Fault::Overrun as u8), "record {i}");
        assert!(has(flag[i], flags::FAULT), "record {i}");
        assert_eq!(flow[i], 0.0, "record {i} commands flow while latched");
        assert_eq!(mode[i], 0.0, "record {i} is not idle");
    }
    assert!(
        ticks.len() > f + 10,
        "too few ticks after the fault to see the pumps stay stopped"
    );

    // Exactly STREAK overruns in a row latched it: an overrun of tick j is flagged on record
    // j + 1, so records f-STREAK+1 ..= f are flagged and record f-STREAK is not (had tick
    // f-STREAK-1 overrun too, the streak would have been complete one tick earlier).
    for (i, &fl) in flag.iter().enumerate().take(f + 1).skip(f + 1 - n) {
        assert!(
            has(fl, flags::OVERRUN),
            "record {i} of the streak is not flagged"
        );
    }
    assert!(
        !has(flag[f - n], flags::OVERRUN),
        "the streak is longer than {STREAK}"
    );
    // Those ticks commanded flow (that is what made their writes slow).
    assert!(
        flow[f - n..f].iter().all(|&q| q == 1.0),
        "{:?}",
        &flow[f - n..f]
    );

    // The plant itself saw zero flow from the faulted tick on, and every tick wrote once.
    let writes = writes.lock().unwrap();
    assert_eq!(writes.len(), ticks.len());
    assert!(writes[..f].iter().rev().take(n).all(|&q| q == 1.0));
    assert!(
        writes[f..].iter().all(|&q| q == 0.0),
        "flow written after the fault"
    );

    // Accounting: skipped slots are gaps in the grid, each gap flagged, never replayed.
    assert!(stats.overruns >= u64::from(STREAK));
    assert!(stats.skipped >= stats.overruns);
    let mut gaps = 0;
    for i in 1..slots.len() {
        assert!(slots[i] > slots[i - 1], "slot replayed at record {i}");
        let gap = slots[i] - slots[i - 1] - 1;
        assert_eq!(gap > 0, has(flag[i], flags::OVERRUN), "record {i}");
        gaps += gap;
    }
    assert!(gaps <= stats.skipped);
}

#[test]
fn without_a_streak_limit_overruns_are_counted_but_never_latch() {
    // The counter-test: the same slow ticks with overrun_fault_streak = 0 keep commanding flow.
    let (plant, _writes) = slow_plant();
    let h = LoopHandle::start(
        config(0),
        plant,
        ClockKind::Realtime,
        RealtimeOptions::none(),
    )
    .unwrap();
    h.set_flow(&[1.0]).unwrap();
    h.wait(Duration::from_millis(200), || true).unwrap();
    h.stop();
    let stats = h.stats();
    let layout = h.layout();
    let flat = h.take_telemetry();
    let flow = layout.column(&flat, layout.flow_cmd_ml_s());
    assert_eq!(stats.fault, None);
    assert!(stats.overruns >= 20, "{stats:?}");
    assert_eq!(flow.last().copied(), Some(1.0));
}

/// An integer telemetry column as numbers (the slots hold the integers' bits).
fn as_f64(column: Vec<i64>) -> Vec<f64> {
    column.into_iter().map(|v| v as f64).collect()
}
