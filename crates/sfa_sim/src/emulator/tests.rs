//! Unit tests of the device state machine and of serving over a pseudo-terminal pair.

use super::testing::*;
use std::sync::atomic::Ordering;
use std::sync::Arc;
use std::time::{Duration, Instant};

use serialport::SerialPort;
use sfa_core::error::CoreError;
use sfa_core::plant::device_flags;
use sfa_proto::{
    DecodeError, ErrorCode, ErrorReply, Frame, FrameDecoder, Message, SampleFrame, MAX_WIRE_LEN,
    PROTOCOL_VERSION,
};

use super::serve::corrupt_one_bit;
use super::*;
use sfa_proto::{frame_type, PerChannel};

fn flows(values: &[i16]) -> Message {
    Message::SetFlow {
        flow_ul_s: PerChannel::from_slice(values).unwrap(),
    }
}

fn device(channels: usize) -> (Device, Arc<Probe>) {
    let (plant, probe) = test_plant(channels);
    (
        Device::new(plant, EmulatorOptions::default()).unwrap(),
        probe,
    )
}

/// Say HELLO (seq 0) and arm the watchdog (seq 1) at `now`, as a host's handshake does.
fn arm(d: &mut Device, timeout_ms: u16, now: Instant) {
    assert!(matches!(
        d.on_frame(Ok(Frame::new(0, Message::Hello)), now),
        Some(Message::HelloReply(_))
    ));
    assert!(d
        .on_frame(Ok(Frame::new(1, Message::SetWatchdog { timeout_ms })), now)
        .is_none());
}

/// The code of an ERROR reply (panics on anything else).
fn refused(reply: Option<Message>) -> ErrorCode {
    match reply {
        Some(Message::Error(e)) => e.code,
        other => panic!("expected an ERROR reply, got {other:?}"),
    }
}

fn watchdog_flag(s: &SampleFrame) -> bool {
    u32::from(s.flags) & device_flags::WATCHDOG != 0
}

// ---- Device: protocol logic without a port ----

#[test]
fn options_are_validated() {
    let bad = |f: fn(&mut EmulatorOptions)| {
        let mut o = EmulatorOptions::default();
        f(&mut o);
        o.validate().unwrap_err().field
    };
    assert_eq!(bad(|o| o.sample_rate_hz = 0), "sample_rate_hz");
    assert_eq!(bad(|o| o.watchdog_ms = 5), "watchdog_ms");
    assert_eq!(bad(|o| o.flow_max_ml_s = 40.0), "flow_max_ml_s");
    assert_eq!(bad(|o| o.pressure_max_kpa = f64::NAN), "pressure_max_kpa");
    assert_eq!(bad(|o| o.volume_max_ml = -1.0), "volume_min_ml");
    assert_eq!(bad(|o| o.volume_target_tau_s = 0.0), "volume_target_tau_s");
    let (plant, _) = test_plant(0);
    assert!(Emulator::new(plant, EmulatorOptions::default()).is_err());
}

#[test]
fn no_samples_before_hello_then_one_per_tick() {
    let (mut d, _) = device(3);
    assert!(d.tick(0.004, 1, 0).is_none());
    let now = Instant::now();
    let reply = d.on_frame(Ok(Frame::new(5, Message::Hello)), now);
    assert!(
        matches!(reply, Some(Message::HelloReply(h)) if h.channels == 3 && h.has_standard_units())
    );
    let s = d.tick(0.004, 1, 4000).expect("streaming");
    assert_eq!(s.ack_seq, 5);
    assert_eq!(s.channels, 3);
    assert_eq!(
        s.pressure_hpa[0],
        sfa_proto::kpa_to_hpa(K_KPA_PER_ML * V0_ML)
    );
    assert_eq!(s.volume_nl[0], sfa_proto::ml_to_nl(V0_ML));
}

#[test]
fn set_flow_integrates_and_is_reported_as_measured_flow() {
    let (mut d, probe) = device(2);
    let now = Instant::now();
    arm(&mut d, 100, now);
    d.on_frame(Ok(Frame::new(2, flows(&[1000, -500]))), now);
    let mut last = None;
    for k in 0..250 {
        last = d.tick(0.004, 1, k * 4000);
    }
    let s = last.unwrap();
    assert!((probe.volume_ml(0) - (V0_ML + 1.0)).abs() < 1e-9);
    assert!((probe.volume_ml(1) - (V0_ML - 0.5)).abs() < 1e-9);
    assert_eq!(s.flow_ul_s[0], 1000);
    assert_eq!(s.flow_ul_s[1], -500);
    assert_eq!(s.ack_seq, 2);
    // a late tick catches the physics up and still reports the true flow
    let s = d.tick(0.004, 5, 0).unwrap();
    assert!((probe.volume_ml(0) - (V0_ML + 1.0 + 0.02)).abs() < 1e-9);
    assert_eq!(s.flow_ul_s[0], 1000);
}

#[test]
fn refuses_wrong_channel_count_and_out_of_range_values() {
    // (unarmed: the field checks come before the watchdog state)
    let (mut d, _) = device(3);
    let now = Instant::now();
    assert_eq!(
        refused(d.on_frame(Ok(Frame::new(1, flows(&[1, 2]))), now)),
        ErrorCode::BadValue
    );
    assert_eq!(
        refused(d.on_frame(Ok(Frame::new(2, flows(&[1, 2, 5001]))), now)),
        ErrorCode::BadValue
    );
    let vol = Message::SetVolume {
        volume_nl: PerChannel::from_slice(&[1, 2, 30_000_000]).unwrap(),
    };
    assert_eq!(
        refused(d.on_frame(Ok(Frame::new(3, vol)), now)),
        ErrorCode::BadValue
    );
    let wrong_way = Message::Error(ErrorReply {
        code: ErrorCode::BadCrc,
        offending_seq: 0,
        offending_type: 0,
    });
    assert_eq!(
        refused(d.on_frame(Ok(Frame::new(4, wrong_way)), now)),
        ErrorCode::UnknownType
    );
    assert_eq!(
        refused(d.on_frame(Err(DecodeError::Cobs), now)),
        ErrorCode::BadFraming
    );
    let st = d.stats().snapshot();
    assert_eq!(
        (
            st.frames_ok,
            st.frames_bad,
            st.commands_refused,
            st.commands_applied
        ),
        (4, 1, 4, 0)
    );
    // a refused frame does not arm or feed the watchdog
    assert!(d.watchdog_deadline().is_none());
}

#[test]
fn power_up_is_unarmed_and_pump_commands_are_refused_with_not_armed() {
    let (mut d, probe) = device(1);
    let t0 = Instant::now();
    assert_eq!(d.watchdog_state(), WatchdogState::Unarmed);
    assert_eq!(d.watchdog_ms(), EmulatorOptions::default().watchdog_ms);
    d.on_frame(Ok(Frame::new(7, Message::Hello)), t0);
    // HELLO, STOP and ZERO are accepted (acknowledged) without arming
    for (seq, m) in [(8, Message::Stop), (9, Message::Zero), (10, Message::Hello)] {
        assert!(!matches!(
            d.on_frame(Ok(Frame::new(seq, m)), t0),
            Some(Message::Error(_))
        ));
    }
    let reply = d.on_frame(Ok(Frame::new(11, flows(&[1000]))), t0);
    assert_eq!(
        reply,
        Some(Message::Error(ErrorReply {
            code: ErrorCode::NotArmed,
            offending_seq: 11,
            offending_type: frame_type::SET_FLOW
        }))
    );
    let target = Message::SetVolume {
        volume_nl: PerChannel::from_slice(&[2_000_000]).unwrap(),
    };
    assert_eq!(
        refused(d.on_frame(Ok(Frame::new(12, target)), t0)),
        ErrorCode::NotArmed
    );
    // a bad value is still a bad value: the field checks come first
    assert_eq!(
        refused(d.on_frame(Ok(Frame::new(13, flows(&[9999]))), t0)),
        ErrorCode::BadValue
    );
    let s = d.tick(0.004, 1, 0).unwrap();
    assert_eq!(s.ack_seq, 10, "refused frames are not acknowledged");
    assert_eq!(probe.flow_ml_s(0), 0.0);
    assert!(!watchdog_flag(&s));
    // unarmed, it never trips, however long the host is silent
    assert!(!d.check_watchdog(t0 + Duration::from_secs(3600)));
    assert!(d.watchdog_deadline().is_none());
    assert_eq!(d.stats().snapshot().watchdog_trips, 0);
}

#[test]
fn set_watchdog_arms_from_its_frame_and_accepted_frames_feed_it() {
    let ms = Duration::from_millis;
    let (mut d, _) = device(1);
    let t0 = Instant::now();
    arm(&mut d, 20, t0);
    assert_eq!(d.watchdog_state(), WatchdogState::Armed { fed_at: t0 });
    assert_eq!(d.watchdog_deadline(), Some(t0 + ms(20)));
    assert_eq!(d.hello_reply().watchdog_ms, 20, "the timeout now in force");
    // an accepted frame (any type) feeds it ...
    d.on_frame(Ok(Frame::new(2, Message::Stop)), t0 + ms(15));
    assert!(!d.check_watchdog(t0 + ms(34)));
    // ... a refused one does not
    let refused_at = t0 + ms(30);
    assert_eq!(
        refused(d.on_frame(Ok(Frame::new(3, flows(&[9999]))), refused_at)),
        ErrorCode::BadValue
    );
    assert_eq!(d.watchdog_deadline(), Some(t0 + ms(35)));
    assert!(d.check_watchdog(t0 + ms(35)), "trips 20 ms after the STOP");
    assert!(d.watchdog_tripped());
    assert!(!d.check_watchdog(t0 + ms(100)), "fires once per trip");
    assert_eq!(d.stats().snapshot().watchdog_trips, 1);
}

#[test]
fn a_tripped_watchdog_stays_tripped_until_set_watchdog_re_arms() {
    let ms = Duration::from_millis;
    let (mut d, probe) = device(1);
    let t0 = Instant::now();
    arm(&mut d, 20, t0);
    let target = Message::SetVolume {
        volume_nl: PerChannel::from_slice(&[3_000_000]).unwrap(),
    };
    d.on_frame(Ok(Frame::new(2, target)), t0);
    d.tick(0.004, 1, 0);
    assert!(probe.flow_ml_s(0) > 0.0, "moving to the volume target");
    assert!(d.check_watchdog(t0 + ms(20)));
    let s = d.tick(0.004, 1, 0).unwrap();
    assert_eq!(probe.flow_ml_s(0), 0.0);
    assert!(watchdog_flag(&s));
    // HELLO, STOP and ZERO are accepted but do not clear it
    let mut t = t0 + ms(30);
    for (seq, m) in [(3, Message::Hello), (4, Message::Stop), (5, Message::Zero)] {
        assert!(!matches!(
            d.on_frame(Ok(Frame::new(seq, m)), t),
            Some(Message::Error(_))
        ));
        let s = d.tick(0.004, 1, 0).unwrap();
        assert_eq!(s.ack_seq, seq);
        assert!(watchdog_flag(&s), "still tripped after {m:?}");
        t += ms(5);
    }
    // pump commands are refused and not acknowledged
    assert_eq!(
        refused(d.on_frame(Ok(Frame::new(6, flows(&[1000]))), t)),
        ErrorCode::WatchdogTripped
    );
    assert_eq!(
        refused(d.on_frame(Ok(Frame::new(7, target)), t)),
        ErrorCode::WatchdogTripped
    );
    for _ in 0..25 {
        let s = d.tick(0.004, 1, 0).unwrap();
        assert!(watchdog_flag(&s));
        assert_eq!(s.ack_seq, 5);
        assert_eq!(probe.flow_ml_s(0), 0.0);
    }
    assert_eq!(d.watchdog_state(), WatchdogState::Tripped);
    // SET_WATCHDOG re-arms and clears the flag; the pumps stay at zero (the volume target
    // was cancelled by the trip) until a new command
    d.on_frame(
        Ok(Frame::new(8, Message::SetWatchdog { timeout_ms: 50 })),
        t,
    );
    assert_eq!(d.watchdog_state(), WatchdogState::Armed { fed_at: t });
    let s = d.tick(0.004, 1, 0).unwrap();
    assert!(!watchdog_flag(&s));
    assert_eq!(s.ack_seq, 8);
    assert_eq!(probe.flow_ml_s(0), 0.0);
    d.on_frame(Ok(Frame::new(9, flows(&[1000]))), t);
    d.tick(0.004, 1, 0);
    assert_eq!(probe.flow_ml_s(0), 1.0);
    // and it trips again on the new timeout
    assert!(!d.check_watchdog(t + ms(49)));
    assert!(d.check_watchdog(t + ms(50)));
    assert_eq!(d.stats().snapshot().watchdog_trips, 2);
}

#[test]
fn volume_limits_and_over_pressure_block_flows() {
    let (plant, probe) = test_plant(1);
    let options = EmulatorOptions {
        volume_max_ml: 1.1,
        pressure_max_kpa: 1000.0,
        ..EmulatorOptions::default()
    };
    let mut d = Device::new(plant, options).unwrap();
    let t0 = Instant::now();
    arm(&mut d, 100, t0);
    d.on_frame(Ok(Frame::new(2, flows(&[5000]))), t0);
    let mut flags = 0;
    for _ in 0..20 {
        flags = d.tick(0.004, 1, 0).unwrap().flags;
    }
    assert!(probe.volume_ml(0) <= 1.1 + 5.0 * 0.004 + 1e-9);
    assert_ne!(u32::from(flags) & device_flags::VOLUME_LIMIT, 0);
    assert_eq!(probe.flow_ml_s(0), 0.0);
    // deflating is allowed
    d.on_frame(Ok(Frame::new(3, flows(&[-1000]))), t0);
    d.tick(0.004, 1, 0);
    assert_eq!(probe.flow_ml_s(0), -1.0);

    let (plant, probe) = test_plant(1);
    let options = EmulatorOptions {
        pressure_max_kpa: 40.0, // below 44 kPa/ml * 1 ml
        ..EmulatorOptions::default()
    };
    let mut d = Device::new(plant, options).unwrap();
    arm(&mut d, 100, t0);
    d.on_frame(Ok(Frame::new(2, flows(&[1000]))), t0);
    let s = d.tick(0.004, 1, 0).unwrap();
    assert_eq!(probe.flow_ml_s(0), 0.0);
    assert_ne!(u32::from(s.flags) & device_flags::OVER_PRESSURE, 0);
}

#[test]
fn set_volume_zero_and_stop() {
    let (mut d, probe) = device(1);
    let t0 = Instant::now();
    arm(&mut d, 100, t0);
    let target = Message::SetVolume {
        volume_nl: PerChannel::from_slice(&[2_000_000]).unwrap(),
    };
    d.on_frame(Ok(Frame::new(2, target)), t0);
    for _ in 0..500 {
        d.tick(0.004, 1, 0);
    }
    assert!(
        (probe.volume_ml(0) - 2.0).abs() < 1e-3,
        "{}",
        probe.volume_ml(0)
    );
    d.on_frame(Ok(Frame::new(3, Message::Zero)), t0);
    let s = d.tick(0.004, 1, 0).unwrap();
    assert!(
        s.volume_nl[0].abs() < 1_000,
        "counter near zero: {}",
        s.volume_nl[0]
    );
    assert_eq!(probe.flow_ml_s(0), 0.0, "ZERO cancels the target");
    d.on_frame(Ok(Frame::new(4, flows(&[100]))), t0);
    d.tick(0.004, 1, 0);
    d.on_frame(Ok(Frame::new(5, Message::Stop)), t0);
    d.tick(0.004, 1, 0);
    assert_eq!(probe.flow_ml_s(0), 0.0);
}

#[test]
fn reset_reboots_the_device_but_not_the_robot() {
    let ms = Duration::from_millis;
    let (mut d, probe) = device(1);
    let t0 = Instant::now();
    arm(&mut d, 20, t0);
    d.on_frame(Ok(Frame::new(2, flows(&[1000]))), t0);
    for _ in 0..100 {
        d.tick(0.004, 1, 0);
    }
    let inflated_ml = probe.volume_ml(0);
    assert!((inflated_ml - (V0_ML + 0.4)).abs() < 1e-9);
    assert!(d.check_watchdog(t0 + ms(20)), "tripped before the reboot");

    d.reset();
    assert_eq!(
        d.watchdog_state(),
        WatchdogState::Unarmed,
        "not tripped either"
    );
    assert_eq!(d.watchdog_ms(), EmulatorOptions::default().watchdog_ms);
    assert!(!d.streaming());
    assert!(d.tick(0.004, 1, 0).is_none(), "silent until HELLO");
    assert_eq!(probe.flow_ml_s(0), 0.0);
    assert_eq!(
        probe.volume_ml(0),
        inflated_ml,
        "the robot keeps its volume"
    );
    assert_eq!(d.stats().snapshot().resets, 1);

    let reply = d.on_frame(Ok(Frame::new(40, Message::Hello)), t0 + ms(30));
    assert!(matches!(reply, Some(Message::HelloReply(h))
        if h.watchdog_ms == EmulatorOptions::default().watchdog_ms));
    let s = d.tick(0.004, 1, 0).expect("streaming after HELLO");
    assert_eq!(s.ack_seq, 40);
    assert_eq!(
        s.volume_nl[0], 0,
        "counters restart at 0 where the pumps are"
    );
    assert!(!watchdog_flag(&s));
    assert_eq!(
        refused(d.on_frame(Ok(Frame::new(41, flows(&[1000]))), t0 + ms(30))),
        ErrorCode::NotArmed
    );
    assert!(!d.check_watchdog(t0 + ms(1000)), "unarmed: no trip");
}

#[test]
fn control_requests_stop_reset_and_cut() {
    let c = EmulatorControl::new();
    assert!(!c.stop_requested() && !c.cable_cut() && !c.take_reset());
    c.reset();
    c.reset();
    assert!(c.take_reset(), "requests merge into one reboot");
    assert!(!c.take_reset());
    let t0 = Instant::now();
    c.cut(Duration::from_millis(50));
    c.cut(Duration::from_millis(1)); // overlapping: does not shorten the cut
    assert!(c.cable_cut());
    let healed = wait_until(Duration::from_secs(2), || !c.cable_cut()).expect("heals");
    assert!(t0.elapsed() >= Duration::from_millis(50), "{healed:?}");
    c.cut(Duration::MAX); // saturates instead of overflowing
    assert!(c.cable_cut());
    c.stop();
    assert!(c.stop_requested());
}

#[test]
fn a_stalled_pump_stops_and_sets_the_stall_flag_until_freed() {
    let (mut d, probe) = device(2);
    let t0 = Instant::now();
    arm(&mut d, 100, t0);
    d.on_frame(Ok(Frame::new(2, flows(&[1000, 500]))), t0);
    let stall = |s: &SampleFrame| u32::from(s.flags) & device_flags::STALL != 0;
    let s = d.tick(0.004, 1, 0).unwrap();
    assert!(!stall(&s));
    let bench = d.bench();
    assert_eq!(bench.readings().pump_flows_ml_s(), &[1.0, 0.5]);
    bench.stall(1, true).unwrap();
    let s = d.tick(0.004, 1, 0).unwrap();
    assert!(stall(&s), "STALL in the SAMPLE");
    assert_eq!((probe.flow_ml_s(0), probe.flow_ml_s(1)), (1.0, 0.0));
    assert_eq!(bench.readings().pump_flows_ml_s(), &[1.0, 0.0]);
    // the flag is a status of the pump, not of a command: it stays while stalled
    d.on_frame(Ok(Frame::new(3, Message::Stop)), t0);
    assert!(stall(&d.tick(0.004, 1, 0).unwrap()));
    bench.stall(1, false).unwrap();
    d.on_frame(Ok(Frame::new(4, flows(&[0, 500]))), t0);
    let s = d.tick(0.004, 1, 0).unwrap();
    assert!(!stall(&s));
    assert_eq!(
        probe.flow_ml_s(1),
        0.5,
        "a freed pump follows its command again"
    );
    // only the robot's pumps can stall
    let err = bench.stall(2, true).unwrap_err();
    assert_eq!(err.field, "channel");
    assert!(err.rule.contains("0..2"), "{}", err.rule);
    assert_eq!(bench.readings().pump_flows_ml_s().len(), 2);
}

#[test]
fn corruption_never_makes_a_delimiter() {
    for b in 1..=255u8 {
        let mut x = [b];
        corrupt_one_bit(&mut x, 0);
        assert_ne!(x[0], 0);
        assert_ne!(x[0], b);
    }
}

// ---- over a real pseudo-terminal ----

#[test]
fn raw_host_handshake_and_flow_over_pty() {
    let _lock = pty_lock();
    let link = pty();
    let (plant, probe) = test_plant(3);
    let mut emu = start_emulator(plant, EmulatorOptions::default(), link.master);
    let mut host = RawHost::open(&link.path);
    host.send_raw(&[0]);
    let seq = host.send(Message::Hello);
    let reply = host
        .recv_until(Duration::from_secs(1), |f| {
            matches!(f.message, Message::HelloReply(_))
        })
        .expect("HELLO reply");
    let Message::HelloReply(h) = reply.message else {
        unreachable!()
    };
    assert_eq!(
        (h.protocol_version, h.channels, h.sample_rate_hz),
        (PROTOCOL_VERSION, 3, 250)
    );
    let s = host
        .recv_sample(Duration::from_secs(1))
        .expect("samples stream after HELLO");
    assert_eq!(s.ack_seq, seq);
    // a pump command before SET_WATCHDOG is refused: the device is not armed
    let early = host.send(flows(&[500, 0, -250]));
    let e = host
        .recv_until(
            Duration::from_secs(1),
            |f| matches!(f.message, Message::Error(e) if e.offending_seq == early),
        )
        .expect("ERROR for SET_FLOW before SET_WATCHDOG");
    assert!(matches!(e.message, Message::Error(e) if e.code == ErrorCode::NotArmed));
    assert_eq!(probe.flow_ml_s(0), 0.0);
    host.send(Message::SetWatchdog { timeout_ms: 500 });
    let seq = host.send(flows(&[500, 0, -250]));
    let s = host
        .recv_until(
            Duration::from_secs(1),
            |f| matches!(f.message, Message::Sample(s) if s.ack_seq == seq),
        )
        .expect("command acknowledged");
    assert!(matches!(s.message, Message::Sample(_)));
    assert!(wait_until(Duration::from_secs(1), || probe.flow_ml_s(0) == 0.5).is_some());
    assert_eq!(probe.flow_ml_s(2), -0.25);
    let st = stop_emulator(&mut emu).stats().snapshot();
    assert_eq!(st.frames_bad, 0);
    assert!(st.commands_applied >= 3);
    assert_eq!(st.commands_refused, 1);
}

#[test]
fn watchdog_stops_pumps_when_the_host_goes_quiet() {
    let _lock = pty_lock();
    let link = pty();
    let (plant, probe) = test_plant(1);
    let emu = start_emulator(plant, EmulatorOptions::default(), link.master);
    let mut host = RawHost::open(&link.path);
    let timeout_ms = 50u16;
    host.send(Message::Hello);
    host.send(Message::SetWatchdog { timeout_ms });
    let sent_at = Instant::now(); // before the last host frame reaches the device
    host.send(flows(&[1000]));
    // the host now says nothing
    let tripped = wait_until(Duration::from_secs(1), || {
        emu.stats.watchdog_trips.load(Ordering::Acquire) == 1
    });
    assert!(tripped.is_some(), "watchdog never fired");
    let trip_after = sent_at.elapsed();
    assert!(wait_until(Duration::from_millis(100), || probe.flow_ml_s(0) == 0.0).is_some());
    let zero_after = sent_at.elapsed();
    println!(
        "watchdog {timeout_ms} ms: tripped {trip_after:?}, pumps zero {zero_after:?} \
         after the last command was sent"
    );
    assert_eq!(
        emu.stats.snapshot().commands_applied,
        3,
        "the flow was applied"
    );
    assert!(probe.volume_ml(0) > V0_ML, "and pumped until the trip");
    // not before the timeout; within the timeout plus the link and scheduling delays
    // (slack 50 ms) and, for the pump, one device period
    let timeout = Duration::from_millis(u64::from(timeout_ms));
    assert!(trip_after >= timeout, "{trip_after:?}");
    assert!(
        trip_after <= timeout + Duration::from_millis(50),
        "{trip_after:?}"
    );
    assert!(
        zero_after <= timeout + Duration::from_millis(4 + 50),
        "{zero_after:?}"
    );
    // (samples queued before the trip come first)
    let flagged = host.recv_until(Duration::from_secs(1), |f| {
        matches!(f.message, Message::Sample(s) if u32::from(s.flags) & device_flags::WATCHDOG != 0)
    });
    assert!(flagged.is_some(), "samples carry the WATCHDOG flag");
    let acked = |host: &mut RawHost, seq: u8| -> SampleFrame {
        let f = host
            .recv_until(
                Duration::from_secs(1),
                |f| matches!(f.message, Message::Sample(s) if s.ack_seq == seq),
            )
            .expect("acknowledged");
        let Message::Sample(s) = f.message else {
            unreachable!()
        };
        s
    };
    // STOP is accepted but the watchdog stays tripped; SET_FLOW is refused
    let seq = host.send(Message::Stop);
    assert_ne!(
        u32::from(acked(&mut host, seq).flags) & device_flags::WATCHDOG,
        0
    );
    let refused = host.send(flows(&[1000]));
    let e = host
        .recv_until(
            Duration::from_secs(1),
            |f| matches!(f.message, Message::Error(e) if e.offending_seq == refused),
        )
        .expect("ERROR for SET_FLOW while tripped");
    assert!(matches!(e.message, Message::Error(e) if e.code == ErrorCode::WatchdogTripped));
    assert_eq!(probe.flow_ml_s(0), 0.0);
    // SET_WATCHDOG re-arms and clears the flag
    let seq = host.send(Message::SetWatchdog { timeout_ms: 500 });
    assert_eq!(
        u32::from(acked(&mut host, seq).flags) & device_flags::WATCHDOG,
        0
    );
    assert_eq!(emu.stats.snapshot().watchdog_trips, 1);
}

#[test]
fn bad_frames_get_error_replies_over_pty() {
    let _lock = pty_lock();
    let mut link = pty();
    let (plant, _) = test_plant(3);
    let emu = start_emulator(plant, EmulatorOptions::default(), link.master);
    let mut host = RawHost::open(&link.path);
    host.send(Message::Hello);
    // a corrupted SET_FLOW, injected through the third handle on the slave side
    let mut buf = [0u8; MAX_WIRE_LEN];
    let n = sfa_proto::encode_set_flow(77, &[1, 2, 3], &mut buf).unwrap();
    buf[4] ^= 0x10;
    use std::io::Write;
    link.slave.write_all(&buf[..n]).unwrap();
    let e = host
        .recv_until(Duration::from_secs(1), |f| {
            matches!(f.message, Message::Error(_))
        })
        .expect("ERROR reply");
    let Message::Error(e) = e.message else {
        unreachable!()
    };
    assert!(
        matches!(e.code, ErrorCode::BadCrc | ErrorCode::BadFraming),
        "{e:?}"
    );
    // a valid frame the device refuses: wrong channel count
    let seq = host.send(flows(&[1, 2]));
    let e = host
        .recv_until(
            Duration::from_secs(1),
            |f| matches!(f.message, Message::Error(e) if e.offending_seq == seq),
        )
        .expect("ERROR reply");
    let Message::Error(e) = e.message else {
        unreachable!()
    };
    assert_eq!(
        (e.code, e.offending_type),
        (ErrorCode::BadValue, frame_type::SET_FLOW)
    );
    // garbage (two bad chunks, one empty), then the device still serves
    host.send_raw(&[0x13, 0x37, 0xFF, 0x00, 0x00, 0x42, 0x00]);
    assert!(host.recv_sample(Duration::from_secs(1)).is_some());
    let counted = wait_until(Duration::from_secs(1), || {
        emu.stats.snapshot().frames_bad >= 3
    });
    let st = emu.stats.snapshot();
    assert!(counted.is_some(), "{st:?}");
    assert_eq!(st.commands_refused, 1);
}

/// HELLO, SET_WATCHDOG `timeout_ms`, SET_FLOW `flow_ul_s`: a host that arms and pumps.
fn arm_and_flow(host: &mut RawHost, timeout_ms: u16, flow_ul_s: &[i16]) -> u8 {
    host.send_raw(&[0]);
    host.send(Message::Hello);
    host.send(Message::SetWatchdog { timeout_ms });
    let seq = host.send(flows(flow_ul_s));
    host.recv_until(
        Duration::from_secs(1),
        |f| matches!(f.message, Message::Sample(s) if s.ack_seq == seq),
    )
    .expect("SET_FLOW acknowledged");
    seq
}

#[test]
fn reset_over_pty_silences_the_device_and_restarts_its_clock_and_counters() {
    let _lock = pty_lock();
    let link = pty();
    let (plant, probe) = test_plant(1);
    let options = EmulatorOptions::default();
    let mut emu = start_emulator(plant, options.clone(), link.master);
    let mut host = RawHost::open(&link.path);
    arm_and_flow(&mut host, 5000, &[1000]); // the host says nothing more before the reboot
                                            // pump until the device clock and the counter are well away from 0
    let away = host.recv_until(Duration::from_secs(3), |f| {
        matches!(f.message, Message::Sample(s)
            if s.device_time_us > 1_000_000 && s.volume_nl[0] > 200_000)
    });
    let Some(Frame {
        message: Message::Sample(away),
        ..
    }) = away
    else {
        panic!("no SAMPLE after 1 s of device time and 0.2 ml pumped");
    };
    let inflated_ml = probe.volume_ml(0);

    let reset_at = Instant::now();
    emu.control.reset();
    let done = wait_until(Duration::from_secs(1), || {
        emu.stats.resets.load(Ordering::Acquire) == 1
    });
    assert!(done.is_some(), "the reboot was not done within 1 s");
    // silent until HELLO: in a look of 150 ms (a streaming device sends a SAMPLE every
    // 4 ms) only SAMPLEs sent before the reboot arrive, stamped on the old clock, which
    // was past `away` (1 s); the new clock reads at most the time since the request
    for (_, f) in host.recv_all(Duration::from_millis(150)) {
        assert!(
            matches!(f.message, Message::Sample(s) if s.device_time_us >= away.device_time_us),
            "the rebooted device sent {f:?}"
        );
    }
    assert!(wait_until(Duration::from_secs(1), || probe.flow_ml_s(0) == 0.0).is_some());
    assert!(emu.bench.readings().pump_flow_ml_s[0] == 0.0);
    let kept_ml = probe.volume_ml(0);
    assert!(kept_ml >= inflated_ml, "the robot stays inflated");

    // a pump command before the new session: NOT_ARMED, the host knows it rebooted
    let early = host.send(flows(&[1000]));
    let e = host.recv_until(
        Duration::from_secs(1),
        |f| matches!(f.message, Message::Error(e) if e.offending_seq == early),
    );
    let e = e.expect("ERROR for SET_FLOW after the reboot");
    assert!(matches!(e.message, Message::Error(e) if e.code == ErrorCode::NotArmed));
    assert_eq!(
        e.seq, 0,
        "the device's first frame after the reboot has seq 0"
    );

    let hello = host.send(Message::Hello);
    let reply = host
        .recv_until(Duration::from_secs(1), |f| {
            matches!(f.message, Message::HelloReply(_))
        })
        .expect("HELLO reply");
    let Message::HelloReply(h) = reply.message else {
        unreachable!()
    };
    assert_eq!((reply.seq, h.watchdog_ms), (1, options.watchdog_ms));
    let s = host.recv_sample(Duration::from_secs(1)).expect("streaming");
    let since_reset_us = reset_at.elapsed().as_micros() as u32;
    println!(
        "after the reboot: device time {} us, {since_reset_us} us since the request",
        s.device_time_us
    );
    assert!(
        s.device_time_us <= since_reset_us,
        "the device clock restarted at 0"
    );
    assert_eq!(s.ack_seq, hello);
    assert_eq!(
        s.volume_nl[0], 0,
        "the counter restarted at 0 where the pump stood"
    );
    assert_eq!(u32::from(s.flags) & device_flags::WATCHDOG, 0);
    let st = stop_emulator(&mut emu).stats().snapshot();
    assert_eq!((st.resets, st.watchdog_trips), (1, 0));
}

#[test]
fn cut_over_pty_drops_all_bytes_and_the_armed_watchdog_trips() {
    let _lock = pty_lock();
    let link = pty();
    let (plant, probe) = test_plant(1);
    let emu = start_emulator(plant, EmulatorOptions::default(), link.master);
    let mut host = RawHost::open(&link.path);
    let timeout_ms = 50u16;
    arm_and_flow(&mut host, timeout_ms, &[1000]);
    let cut = Duration::from_millis(300);
    // the host keeps feeding the watchdog every 10 ms, before, during and after the cut
    let mut received = host.recv_all(Duration::from_millis(50));
    let cut_at = Instant::now();
    emu.control.cut(cut);
    while cut_at.elapsed() < cut + Duration::from_millis(200) {
        host.send(flows(&[1000]));
        received.extend(host.recv_all(Duration::from_millis(10)));
    }
    let samples: Vec<(Instant, SampleFrame, u8)> = received
        .iter()
        .filter_map(|(t, f)| match f.message {
            Message::Sample(s) => Some((*t, s, f.seq)),
            _ => None,
        })
        .collect();
    // by the device's clock, no SAMPLE went out for the length of the cut
    let (gap_at, gap_us) = samples
        .windows(2)
        .map(|w| w[1].1.device_time_us.wrapping_sub(w[0].1.device_time_us))
        .enumerate()
        .max_by_key(|&(_, gap)| gap)
        .expect("samples on both sides of the cut");
    let (before, after) = (&samples[gap_at], &samples[gap_at + 1]);
    println!(
        "cut {cut:?}: no SAMPLE for {gap_us} us of device time; first one after arrived \
         {:?} after the request; seq {} -> {}",
        after.0 - cut_at,
        before.2,
        after.2
    );
    // nothing arrived during the cut: the device sends nothing until it ends
    assert!(after.0 >= cut_at + cut, "a frame arrived during the cut");
    // and by the device's clock the gap spans the cut, less one period before it; a SAMPLE
    // is stamped when its tick starts, so a descheduled emulator thread may stamp one
    // measured in the cut but sent after it: 50 ms of slack for a loaded machine, and as
    // much for the first SAMPLE after the cut to go out
    let (period, slack) = (Duration::from_millis(4), Duration::from_millis(50));
    assert!(
        gap_us >= (cut - period - slack).as_micros() as u32,
        "{gap_us} us"
    );
    assert!(
        gap_us <= (cut + period + slack).as_micros() as u32,
        "{gap_us} us"
    );
    // the device did not know: its sequence counter ran on through the cut
    assert!(after.2.wrapping_sub(before.2) > 1, "no seq gap");
    // the watchdog tripped during the cut (the feeds never arrived) and stays tripped
    assert_ne!(u32::from(after.1.flags) & device_flags::WATCHDOG, 0);
    assert!(samples[gap_at + 1..]
        .iter()
        .all(|(_, s, _)| u32::from(s.flags) & device_flags::WATCHDOG != 0));
    let refused = received.iter().any(
        |(_, f)| matches!(f.message, Message::Error(e) if e.code == ErrorCode::WatchdogTripped),
    );
    assert!(
        refused,
        "SET_FLOW after the cut is refused with WATCHDOG_TRIPPED"
    );
    assert_eq!(probe.flow_ml_s(0), 0.0);
    let st = emu.stats.snapshot();
    assert_eq!(st.watchdog_trips, 1);
    assert!(
        st.cut_bytes_dropped > 0 && st.cut_frames_dropped > 0,
        "{st:?}"
    );
}

#[test]
fn stall_over_pty_raises_the_stall_flag_in_samples() {
    let _lock = pty_lock();
    let link = pty();
    let (plant, probe) = test_plant(1);
    let emu = start_emulator(plant, EmulatorOptions::default(), link.master);
    let mut host = RawHost::open(&link.path);
    arm_and_flow(&mut host, 1000, &[1000]);
    assert!(wait_until(Duration::from_secs(1), || probe.flow_ml_s(0) == 1.0).is_some());
    emu.bench.stall(0, true).unwrap();
    let stalled = host.recv_until(Duration::from_secs(1), |f| {
        matches!(f.message, Message::Sample(s) if u32::from(s.flags) & device_flags::STALL != 0)
    });
    assert!(stalled.is_some(), "no SAMPLE with STALL within 1 s");
    assert_eq!(probe.flow_ml_s(0), 0.0);
    assert_eq!(emu.bench.readings().pump_flows_ml_s(), &[0.0]);
}

#[test]
fn serve_path_serves_a_device_path_until_stopped() {
    let _lock = pty_lock();
    // here the emulator opens the slave by path and the test talks through the master
    let Pty {
        mut master,
        path,
        slave,
    } = pty();
    let control = Arc::new(EmulatorControl::new());
    let control2 = Arc::clone(&control);
    let (plant, _) = test_plant(2);
    let server = std::thread::spawn(move || {
        serve_path(&path, 115_200, plant, EmulatorOptions::default(), control2)
    });
    let mut buf = [0u8; MAX_WIRE_LEN];
    let n = sfa_proto::encode_hello(9, &mut buf).unwrap();
    let mut decoder = FrameDecoder::new();
    let mut hello = None;
    // the emulator may open the path after our first HELLO: retry until it answers
    let answered = wait_until(Duration::from_secs(2), || {
        use std::io::{Read, Write};
        master.write_all(&buf[..n]).unwrap();
        let mut rx = [0u8; 256];
        master.set_timeout(Duration::from_millis(20)).unwrap();
        if let Ok(k) = master.read(&mut rx) {
            decoder.push_bytes(&rx[..k], |r| {
                if let Ok(Frame {
                    message: Message::HelloReply(h),
                    ..
                }) = r
                {
                    hello = Some(h);
                }
            });
        }
        hello.is_some()
    });
    assert!(answered.is_some(), "no HELLO reply");
    assert_eq!(hello.unwrap().channels, 2);
    control.stop();
    let stats = server.join().unwrap().expect("serve_path");
    assert!(stats.commands_applied >= 1);
    drop(slave);
    let err = serve_path(
        "/nonexistent/tty",
        115_200,
        test_plant(1).0,
        EmulatorOptions::default(),
        control,
    );
    assert!(matches!(err, Err(CoreError::Serial { .. })));
}
