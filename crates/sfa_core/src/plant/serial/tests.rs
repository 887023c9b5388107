//! Unit tests of the pure parts: device clock, host clock map, config checks, options. The
//! real serial path (an emulator or a scripted device on a pseudo-terminal pair) is tested in
//! `sfa_sim/tests/serial_link.rs`, beside the emulator.

//! The pure parts: device clock, host clock map, config checks, options. The real serial
//! path (an emulator or a scripted device on a pseudo-terminal pair) is tested in
//! `sfa_sim/tests/serial_link.rs`, beside the emulator.

use proptest::prelude::Rng;
use proptest::test_runner::{RngAlgorithm, TestRng};
use sfa_proto::{unit_exp, HelloReply, SampleFrame, PROTOCOL_VERSION};

use super::clock::{wrapping_diff_us, DeviceClock, HostClockMap};
use super::limits::{check_config_against_device, same_device, DeviceLimits};
use super::rtt::{median, percentile_nearest_rank, RttRing};
use super::shared::plant_sample;
use super::*;
use crate::control::ControllerConfig;
use crate::error::CoreError;
use crate::plant::{device_flags, MAX_CHANNELS};

const BAUD: u32 = 115_200;
const PERIOD_NS: u64 = 4_000_000;

/// A seeded stream of uniform numbers in [0, 1) (proptest's ChaCha; the simulator's
/// SplitMix64 lives in sfa_sim, which depends on this crate).
struct Uniform(TestRng);

impl Uniform {
    fn new(seed: u8) -> Self {
        Self(TestRng::from_seed(RngAlgorithm::ChaCha, &[seed; 32]))
    }
    fn uniform(&mut self) -> f64 {
        (self.0.next_u64() >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
    }
}

// -----------------------------------------------------------------------------------------
// Pure: device clock, host clock map, config check
// -----------------------------------------------------------------------------------------

#[test]
fn device_clock_unwraps_across_the_u32_wrap_and_refuses_going_back() {
    assert_eq!(wrapping_diff_us(3, u32::MAX), 4);
    assert_eq!(wrapping_diff_us(u32::MAX, 3), -4);
    let mut clock = DeviceClock::default();
    let start = u32::MAX - 5_000; // 5 ms before the wrap
    assert_eq!(clock.unwrap(start), Some(u64::from(start)));
    let (mut raw, mut expected) = (start, u64::from(start));
    for _ in 0..10 {
        raw = raw.wrapping_add(4_000);
        expected += 4_000;
        assert_eq!(clock.unwrap(raw), Some(expected));
    }
    assert!(expected > u64::from(u32::MAX) && raw < 50_000, "wrapped");
    assert_eq!(
        clock.unwrap(raw),
        Some(expected),
        "the same reading is not going back"
    );
    // 1 us earlier: the device restarted its clock; the timeline stays where it was
    assert_eq!(clock.unwrap(raw - 1), None);
    assert_eq!(clock.unwrap(0), None);
    assert_eq!(clock.unwrap(raw + 4_000), Some(expected + 4_000));
}

/// The host clock when the device clock read 0, in these tests (ns): the host booted
/// about 17 min before the device.
const HOST_AT_DEVICE_ZERO_NS: u64 = 1_000_000_000_000;
/// The quickest transit of a sample (ns).
const TRANSIT_NS: u64 = 300_000;

/// A sample measured at host time `measured_ns` by a device whose clock runs `drift_ppm`
/// fast, received `TRANSIT_NS + delay_ns` later: (device ns, host receive ns).
fn synthetic(measured_ns: u64, drift_ppm: f64, delay_ns: u64) -> (u64, u64) {
    let since_zero_ns = (measured_ns - HOST_AT_DEVICE_ZERO_NS) as f64;
    let device_ns = (since_zero_ns * (1.0 + drift_ppm * 1e-6)).round() as u64;
    (device_ns, measured_ns + TRANSIT_NS + delay_ns)
}

/// Run a stream of 250 Hz samples with a random extra delay of 0..2 ms through a map;
/// returns the largest |stamp - (measured + TRANSIT_NS)| after the first second, and
/// checks on every sample that the stamp is never later than the receive time.
fn stream_error_ns(drift_ppm: f64, duration_s: u64) -> i64 {
    let mut rng = Uniform::new(7);
    let mut map = HostClockMap::default();
    let mut worst_ns = 0i64;
    for k in 1..=duration_s * 250 {
        let measured_ns = HOST_AT_DEVICE_ZERO_NS + k * PERIOD_NS;
        let delay_ns = (rng.uniform() * 2e6) as u64;
        let (device_ns, rx_ns) = synthetic(measured_ns, drift_ppm, delay_ns);
        let stamp_ns = map.observe(device_ns, rx_ns);
        assert!(stamp_ns <= rx_ns, "stamped after it arrived");
        if k > 250 {
            let error_ns = stamp_ns as i64 - (measured_ns + TRANSIT_NS) as i64;
            worst_ns = worst_ns.max(error_ns.abs());
        }
    }
    worst_ns
}

#[test]
fn host_clock_map_stamps_a_steady_stream_with_its_measurement_time() {
    // jitter of up to 2 ms on every sample; the stamp stays within 0.2 ms of the
    // measurement time plus the quickest transit
    let worst_ns = stream_error_ns(0.0, 10);
    assert!(worst_ns < 200_000, "{worst_ns} ns");
}

#[test]
fn host_clock_map_tracks_a_device_clock_drifting_100_ppm_either_way() {
    // over 100 s a 100 ppm drift is 10 ms; tracked, the stamp stays within 0.5 ms
    for drift_ppm in [100.0, -100.0] {
        let worst_ns = stream_error_ns(drift_ppm, 100);
        assert!(worst_ns < 500_000, "{drift_ppm} ppm: {worst_ns} ns");
    }
}

#[test]
fn host_clock_map_stamps_a_backlog_after_a_500_ms_stall_as_old() {
    let mut map = HostClockMap::default();
    let mut rng = Uniform::new(3);
    let at = |k: u64| HOST_AT_DEVICE_ZERO_NS + k * PERIOD_NS;
    for k in 1..=500 {
        let (device_ns, rx_ns) = synthetic(at(k), 0.0, (rng.uniform() * 2e6) as u64);
        map.observe(device_ns, rx_ns);
    }
    // the host stalls for 500 ms; the 125 samples measured meanwhile wait in the port and
    // are all read at once when it resumes
    let read_ns = at(625) + TRANSIT_NS;
    let mut ages_ns = vec![];
    for k in 501..=625 {
        let (device_ns, _) = synthetic(at(k), 0.0, 0);
        let stamp_ns = map.observe(device_ns, read_ns);
        let error_ns = stamp_ns as i64 - (at(k) + TRANSIT_NS) as i64;
        assert!(
            (0..300_000).contains(&error_ns),
            "sample {k}: {error_ns} ns"
        );
        ages_ns.push(read_ns - stamp_ns);
    }
    assert!(
        ages_ns[0] > 490_000_000,
        "oldest looks {} ms old",
        ages_ns[0] / 1_000_000
    );
    assert!(
        ages_ns[124] < 1_000_000,
        "newest looks {} ns old",
        ages_ns[124]
    );
    // and the stream after the stall is stamped as well as before it
    for k in 626..=700 {
        let (device_ns, rx_ns) = synthetic(at(k), 0.0, (rng.uniform() * 2e6) as u64);
        let error_ns = map.observe(device_ns, rx_ns) as i64 - (at(k) + TRANSIT_NS) as i64;
        assert!(
            (0..300_000).contains(&error_ns),
            "sample {k}: {error_ns} ns"
        );
    }
}

#[test]
fn device_time_maps_smoothly_across_the_u32_wrap() {
    let (mut clock, mut map) = (DeviceClock::default(), HostClockMap::default());
    let raw_start = u32::MAX - 2_000_000; // 2 s before the wrap
    let host_start_ns = 5_000_000_000;
    for k in 0..1000u64 {
        let raw = raw_start.wrapping_add((k * 4_000) as u32);
        let device_us = clock.unwrap(raw).expect("never backwards");
        assert_eq!(device_us, u64::from(raw_start) + k * 4_000);
        let measured_ns = host_start_ns + k * PERIOD_NS;
        let stamp_ns = map.observe(device_us * 1000, measured_ns + TRANSIT_NS);
        assert_eq!(stamp_ns, measured_ns + TRANSIT_NS, "sample {k}");
    }
}

#[test]
fn sample_frames_convert_to_plant_units() {
    let mut f = SampleFrame {
        device_time_us: 123,
        flags: device_flags::STALL as u16,
        ack_seq: 0,
        channels: 2,
        pressure_hpa: [0; MAX_CHANNELS],
        volume_nl: [0; MAX_CHANNELS],
        flow_ul_s: [0; MAX_CHANNELS],
    };
    f.pressure_hpa[1] = 1321;
    f.volume_nl[1] = 2_500_000;
    f.flow_ul_s[1] = -250;
    let s = plant_sample(&f, 12.5, 77);
    assert!((s.pressure_kpa[1] - 132.1).abs() < 1e-9);
    assert!((s.volume_ml[1] - 2.5).abs() < 1e-12);
    assert!((s.flow_ml_s[1] + 0.25).abs() < 1e-12);
    assert!(s.flow_ml_s[2].is_nan());
    assert!(s.force_true_n.iter().all(|f| f.is_nan()));
    assert_eq!(s.device_flags, device_flags::STALL);
    assert_eq!((s.time_s, s.host_time_ns, s.fresh), (12.5, Some(77), true));
}

#[test]
fn rtt_ring_median_and_p99() {
    let mut r = RttRing::new();
    assert!(r.median_p99_us().0.is_nan());
    for us in 1..=100 {
        r.push(us);
    }
    assert_eq!(r.median_p99_us(), (50.5, 99.0));
    for _ in 0..RTT_RING_LEN {
        r.push(7); // the old values are overwritten
    }
    assert_eq!(r.median_p99_us(), (7.0, 7.0));
    assert_eq!(percentile_nearest_rank(&[1, 2, 3], 99.0), 3.0);
    assert_eq!(percentile_nearest_rank(&[5], 0.0), 5.0);
    assert_eq!(median(&[1, 2, 9]), 2.0);
}

/// What the device of `sf.Emulator` reports by default (sfa_sim's serial-link tests check
/// that its emulator reports exactly this): pressure 800 kPa, volume 0..5 ml, 250 Hz,
/// 5 ml/s, watchdog 100 ms.
fn python_emulator_hello(channels: usize) -> HelloReply {
    HelloReply {
        protocol_version: PROTOCOL_VERSION,
        channels: channels as u8,
        sample_rate_hz: 250,
        watchdog_ms: 100,
        time_exp: unit_exp::TIME,
        pressure_exp: unit_exp::PRESSURE,
        volume_exp: unit_exp::VOLUME,
        flow_exp: unit_exp::FLOW,
        pressure_max_hpa: sfa_proto::kpa_to_hpa(800.0),
        volume_min_nl: 0,
        volume_max_nl: sfa_proto::ml_to_nl(5.0),
        flow_max_ul_s: sfa_proto::ml_s_to_ul_s(5.0),
        identity: Some(sfa_proto::DeviceIdentity {
            serial: *b"SOFTFORCEEMU",
            boot_id: 0x1234_5678,
        }),
        caps: None,
    }
}

/// A change to the paper's SFA config or to the device's HELLO reply.
type Edit = fn(&mut ControllerConfig, &mut HelloReply);

#[test]
fn config_beyond_the_device_names_the_field_and_both_values() {
    let port = "/dev/pts/3";
    let check = |edit: Edit| {
        let mut cfg = ControllerConfig::sfa_paper();
        let mut hello = python_emulator_hello(1);
        edit(&mut cfg, &mut hello);
        check_config_against_device(&cfg, &hello, port).unwrap_err()
    };
    let cases: [(Edit, &str, &[&str]); 6] = [
        (
            |_, h| h.volume_max_nl = 4_000_000,
            "volume_max_ml",
            &["5 ml", "volume_max 4 ml"],
        ),
        (
            |_, h| h.volume_min_nl = 500_000,
            "volume_min_ml",
            &["0 ml", "volume_min 0.5 ml"],
        ),
        (
            |_, h| h.pressure_max_hpa = 3000,
            "pressure_max_kpa",
            &["800 kPa", "pressure_max 300 kPa"],
        ),
        (
            |_, h| h.flow_max_ul_s = 2000,
            "flow_limit_ml_s",
            &["5 ml/s", "flow_max 2 ml/s"],
        ),
        (
            |c, _| c.law.rate_hz = 500.0,
            "rate_hz",
            &["500 Hz", "sample_rate 250 Hz"],
        ),
        (
            |_, h| h.channels = 3,
            "k_v",
            &["n = 1 actuators", "3 channels"],
        ),
    ];
    for (edit, field, words) in cases {
        let err = check(edit);
        println!("{err}");
        assert_eq!(err.field, field, "{err}");
        for w in words.iter().chain(&["HELLO_REPLY on /dev/pts/3"]) {
            assert!(err.rule.contains(w), "{err} should say {w:?}");
        }
    }
    // exactly the example of the design: field volume_max_ml, both values with units
    let err = check(|_, h| h.volume_max_nl = 4_000_000);
    assert_eq!(
        err.rule,
        "5 ml is beyond the device's volume_max 4 ml (HELLO_REPLY on /dev/pts/3)"
    );
    // within half a wire unit of a limit is within it (the device rounded it)
    let mut cfg = ControllerConfig::sfa_paper();
    cfg.limits.volume_max_ml = 5.000_000_4;
    assert_eq!(
        check_config_against_device(&cfg, &python_emulator_hello(1), port),
        Ok(())
    );
}

/// The reconnect rules of `identity::judge_rejoin`: same serial and boot resumes; same serial
/// and a new boot is a reboot; another serial is refused naming both; a version-2 device is a
/// reboot every time; a changed version or changed limits are refused.
#[test]
fn a_reconnect_is_judged_by_serial_and_boot_id() {
    use super::identity::{judge_rejoin, Rejoin};
    let port = "/dev/ttyACM0";
    let open = python_emulator_hello(1);
    let id = open.identity.unwrap();
    let with = |serial: [u8; 12], boot_id: u32| HelloReply {
        identity: Some(sfa_proto::DeviceIdentity { serial, boot_id }),
        watchdog_ms: 40, // the watchdog in force never matters
        ..open
    };
    assert_eq!(
        judge_rejoin(&open, &with(id.serial, id.boot_id), port).unwrap(),
        Rejoin::SameBoot
    );
    let rebooted = judge_rejoin(&open, &with(id.serial, 7), port).unwrap();
    assert_eq!(
        rebooted,
        Rejoin::Rebooted {
            was_boot_id: Some(0x1234_5678),
            now_boot_id: Some(7)
        }
    );
    assert!(rebooted
        .untrusted_reason()
        .unwrap()
        .contains("0x12345678 -> 0x00000007"));
    let other = *b"ANOTHERBOARD";
    let e = judge_rejoin(&open, &with(other, id.boot_id), port)
        .unwrap_err()
        .to_string();
    assert!(e.contains(port), "{e}");
    assert!(
        e.contains("414E4F54484552424F415244"),
        "names the new serial: {e}"
    );
    assert!(
        e.contains("534F4654464F524345454D55"),
        "names the session's serial: {e}"
    );
    let v2 = HelloReply {
        protocol_version: 2,
        identity: None,
        ..open
    };
    assert_eq!(
        judge_rejoin(&v2, &v2, port).unwrap(),
        Rejoin::Rebooted {
            was_boot_id: None,
            now_boot_id: None
        }
    );
    let e = judge_rejoin(&v2, &open, port).unwrap_err().to_string();
    assert!(e.contains("version 3 but version 2"), "{e}");
    let e = judge_rejoin(
        &open,
        &HelloReply {
            volume_max_nl: 1,
            ..open
        },
        port,
    )
    .unwrap_err();
    assert!(e.to_string().contains("a different device answered"), "{e}");
}

#[test]
fn serial_numbers_read_and_print_as_24_hex_digits() {
    use super::identity::{parse_serial_hex, serial_hex};
    let s = parse_serial_hex("2d003a00-11513330-38363437", "serial").unwrap();
    assert_eq!(serial_hex(&s), "2D003A001151333038363437");
    for bad in [
        "",
        "2D003A0011513330383634",
        "2D003A001151333038363437FF",
        "XX003A001151333038363437",
    ] {
        assert_eq!(
            parse_serial_hex(bad, "serial").unwrap_err().field,
            "serial",
            "{bad:?}"
        );
    }
}

#[test]
fn same_device_ignores_only_the_watchdog_in_force() {
    let a = python_emulator_hello(3);
    assert!(same_device(
        &a,
        &HelloReply {
            watchdog_ms: 500,
            ..a
        }
    ));
    assert!(!same_device(
        &a,
        &HelloReply {
            volume_max_nl: 1,
            ..a
        }
    ));
    assert!(!same_device(&a, &HelloReply { channels: 2, ..a }));
}

#[test]
fn options_and_channels_are_validated() {
    let bad = |f: fn(&mut SerialOptions)| {
        let mut o = SerialOptions::default();
        f(&mut o);
        o.validate().unwrap_err().field
    };
    assert_eq!(bad(|o| o.watchdog_ms = 0), "watchdog_ms");
    assert_eq!(bad(|o| o.watchdog_ms = 9), "watchdog_ms");
    assert_eq!(bad(|o| o.link_timeout_periods = 0), "link_timeout_periods");
    assert_eq!(bad(|o| o.read_timeout_ms = 0), "read_timeout_ms");
    assert_eq!(bad(|o| o.hello_timeout_ms = 0), "hello_timeout_ms");
    let err = SerialPlant::open("/dev/null", BAUD, 13, SerialOptions::default())
        .err()
        .unwrap();
    assert!(
        matches!(err, CoreError::Config(ref c) if c.field == "channels"),
        "{err}"
    );
    let err = SerialPlant::open("/nonexistent/tty", BAUD, 3, SerialOptions::default())
        .err()
        .unwrap();
    assert!(
        matches!(err, CoreError::Serial { ref port, .. } if port == "/nonexistent/tty"),
        "{err}"
    );
}

#[test]
fn device_limits_are_the_nearest_doubles_to_the_wire_values() {
    let hello = sfa_proto::HelloReply {
        protocol_version: 2,
        channels: 3,
        sample_rate_hz: 250,
        watchdog_ms: 100,
        time_exp: sfa_proto::unit_exp::TIME,
        pressure_exp: sfa_proto::unit_exp::PRESSURE,
        volume_exp: sfa_proto::unit_exp::VOLUME,
        flow_exp: sfa_proto::unit_exp::FLOW,
        pressure_max_hpa: 8003,
        volume_min_nl: 5,
        volume_max_nl: 4_999_996,
        flow_max_ul_s: 4991,
        identity: None,
        caps: None,
    };
    let limits = DeviceLimits::from_hello(&hello);
    assert_eq!(limits.pressure_max_kpa, 800.3); // 8003.0 * 0.1 is not
    assert_eq!(limits.volume_min_ml, 0.000005); // 5.0 * 1e-6 is not
    assert_eq!(limits.volume_max_ml, 4.999996);
    assert_eq!(limits.flow_max_ml_s, 4.991);
}
