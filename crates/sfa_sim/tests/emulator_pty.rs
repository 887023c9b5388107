//! The emulator serving over a pseudo-terminal pair: a raw host's handshake, flows, bad frames,
//! the watchdog, reset, cut and stall as bytes on a real tty. Their own test binary, so the
//! crate's unit tests (`cargo test -p sfa_sim --lib`) stay fast.

use std::sync::atomic::Ordering;
use std::sync::Arc;
use std::time::{Duration, Instant};

use serialport::SerialPort;
use sfa_core::error::CoreError;
use sfa_core::plant::device_flags;
use sfa_proto::{
    frame_type, ErrorCode, Frame, FrameDecoder, Message, PerChannel, SampleFrame, MAX_WIRE_LEN,
    PROTOCOL_VERSION,
};
use sfa_sim::emulator::testing::*;
use sfa_sim::emulator::*;

fn flows(values: &[i16]) -> Message {
    Message::SetFlow {
        flow_ul_s: PerChannel::from_slice(values).unwrap(),
    }
}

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
