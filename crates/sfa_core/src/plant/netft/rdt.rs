//! ATI Net F/T "Raw Data Transfer" (RDT): the wire format, as pure functions (no I/O).

// The client (`client`) and the device emulator (`sfa_sim::emulator::rdt`) both use these,
// so the two sides of the tests share the layout but not the logic around it.

/// The sensor's RDT port.
///
/// The wire format: UDP, port 49152 on the sensor, every field big-endian:
/// - a request is 8 bytes: `u16 command_header` (always 0x1234), `u16 command`, `u32
///   sample_count` (0 = until told to stop);
/// - each answer is one 36-byte record: `u32 rdt_sequence` (one per UDP packet), `u32
///   ft_sequence` (the sensor's internal sample counter), `u32 status` (0 = healthy), then
///   `i32` Fx, Fy, Fz, Tx, Ty, Tz in counts. Force (N) = counts / counts_per_force, torque
///   (N m) = counts / counts_per_torque (on a real box `cfgcpf` / `cfgcpt` of netftapi2.xml).
pub const RDT_PORT: u16 = 49152;
/// First field of every request.
pub const COMMAND_HEADER: u16 = 0x1234;
/// Bytes of a request.
pub const REQUEST_LEN: usize = 8;
/// Bytes of one record.
pub const RECORD_LEN: usize = 36;
/// Counts per N and per N m when the configuration does not say (ATI's common default).
pub const DEFAULT_COUNTS: f64 = 1_000_000.0;

/// The RDT commands this client and the emulator know.
pub mod command {
    /// Stop streaming.
    pub const STOP: u16 = 0x0000;
    /// Start high-speed real-time streaming (`sample_count` records, 0 = until STOP).
    pub const START_REALTIME: u16 = 0x0002;
    /// Set the software bias: the load now reads as zero from here on.
    pub const SET_SOFTWARE_BIAS: u16 = 0x0042;
}

/// A request to the sensor.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RdtRequest {
    pub command: u16,
    pub sample_count: u32,
}

/// One record, as sent (counts).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct RdtRecord {
    pub rdt_sequence: u32,
    pub ft_sequence: u32,
    pub status: u32,
    /// Fx, Fy, Fz, Tx, Ty, Tz in counts.
    pub counts: [i32; 6],
}

/// The 8 bytes of `request`.
pub fn encode_request(request: RdtRequest) -> [u8; REQUEST_LEN] {
    let mut out = [0u8; REQUEST_LEN];
    out[0..2].copy_from_slice(&COMMAND_HEADER.to_be_bytes());
    out[2..4].copy_from_slice(&request.command.to_be_bytes());
    out[4..8].copy_from_slice(&request.sample_count.to_be_bytes());
    out
}

/// A request from its bytes; None unless it is 8 bytes starting with the command header.
pub fn parse_request(bytes: &[u8]) -> Option<RdtRequest> {
    let bytes: &[u8; REQUEST_LEN] = bytes.try_into().ok()?;
    if u16::from_be_bytes([bytes[0], bytes[1]]) != COMMAND_HEADER {
        return None;
    }
    Some(RdtRequest {
        command: u16::from_be_bytes([bytes[2], bytes[3]]),
        sample_count: u32::from_be_bytes([bytes[4], bytes[5], bytes[6], bytes[7]]),
    })
}

/// The 36 bytes of `record`.
pub fn encode_record(record: &RdtRecord) -> [u8; RECORD_LEN] {
    let mut out = [0u8; RECORD_LEN];
    out[0..4].copy_from_slice(&record.rdt_sequence.to_be_bytes());
    out[4..8].copy_from_slice(&record.ft_sequence.to_be_bytes());
    out[8..12].copy_from_slice(&record.status.to_be_bytes());
    for (i, c) in record.counts.iter().enumerate() {
        out[12 + 4 * i..16 + 4 * i].copy_from_slice(&c.to_be_bytes());
    }
    out
}

/// A record from its 36 bytes (every bit pattern is a record: nothing to reject here; the
/// length is checked by whoever received the datagram).
pub fn parse_record(bytes: &[u8; RECORD_LEN]) -> RdtRecord {
    let word = |i: usize| {
        [
            bytes[4 * i],
            bytes[4 * i + 1],
            bytes[4 * i + 2],
            bytes[4 * i + 3],
        ]
    };
    let mut counts = [0i32; 6];
    for (k, c) in counts.iter_mut().enumerate() {
        *c = i32::from_be_bytes(word(3 + k));
    }
    RdtRecord {
        rdt_sequence: u32::from_be_bytes(word(0)),
        ft_sequence: u32::from_be_bytes(word(1)),
        status: u32::from_be_bytes(word(2)),
        counts,
    }
}

/// Force (N) and torque (N m) from a record's counts.
pub fn to_si(counts: &[i32; 6], counts_per_force: f64, counts_per_torque: f64) -> [f64; 6] {
    let mut out = [0.0; 6];
    for (i, (o, c)) in out.iter_mut().zip(counts).enumerate() {
        let per = if i < 3 {
            counts_per_force
        } else {
            counts_per_torque
        };
        *o = f64::from(*c) / per;
    }
    out
}

/// Counts from force (N) and torque (N m), rounded to the nearest count and saturated to
/// i32 (the emulator's side of `to_si`; a NaN becomes 0).
pub fn from_si(ft: &[f64; 6], counts_per_force: f64, counts_per_torque: f64) -> [i32; 6] {
    let mut out = [0i32; 6];
    for (i, (o, v)) in out.iter_mut().zip(ft).enumerate() {
        let per = if i < 3 {
            counts_per_force
        } else {
            counts_per_torque
        };
        // `as` saturates and maps NaN to 0
        *o = (v * per).round() as i32;
    }
    out
}

/// How far `seq` is ahead of `last` on the wrapping u32 sequence: > 0 newer, <= 0 late or a
/// duplicate (RFC 1982 serial-number arithmetic: a difference of less than 2^31 is ahead).
pub fn seq_ahead(seq: u32, last: u32) -> i64 {
    i64::from(seq.wrapping_sub(last) as i32)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_request_is_eight_big_endian_bytes() {
        let start = RdtRequest {
            command: command::START_REALTIME,
            sample_count: 0,
        };
        // the start command every ATI example sends
        assert_eq!(encode_request(start), [0x12, 0x34, 0, 2, 0, 0, 0, 0]);
        let bias = RdtRequest {
            command: command::SET_SOFTWARE_BIAS,
            sample_count: 0x0102_0304,
        };
        assert_eq!(encode_request(bias), [0x12, 0x34, 0, 0x42, 1, 2, 3, 4]);
        assert_eq!(parse_request(&encode_request(bias)), Some(bias));
        assert_eq!(parse_request(&[0x12, 0x35, 0, 2, 0, 0, 0, 0]), None);
        assert_eq!(parse_request(&[0x12, 0x34, 0, 2, 0, 0, 0]), None);
    }

    #[test]
    fn a_record_parses_field_by_field() {
        let mut bytes = [0u8; RECORD_LEN];
        bytes[0..4].copy_from_slice(&[0, 0, 1, 0]); // rdt_sequence 256
        bytes[4..8].copy_from_slice(&[0, 1, 0, 0]); // ft_sequence 65536
        bytes[8..12].copy_from_slice(&[0x80, 0, 0, 1]); // status
        bytes[12..16].copy_from_slice(&[0xff, 0xff, 0xff, 0xfe]); // Fx -2
        bytes[20..24].copy_from_slice(&[0, 0x1e, 0x84, 0x80]); // Fz 2_000_000
        bytes[32..36].copy_from_slice(&[0x7f, 0xff, 0xff, 0xff]); // Tz i32::MAX
        let r = parse_record(&bytes);
        assert_eq!(r.rdt_sequence, 256);
        assert_eq!(r.ft_sequence, 65536);
        assert_eq!(r.status, 0x8000_0001);
        assert_eq!(r.counts, [-2, 0, 2_000_000, 0, 0, i32::MAX]);
        assert_eq!(encode_record(&r), bytes);
    }

    #[test]
    fn counts_scale_by_force_and_torque_separately() {
        let si = to_si(&[2_000_000, -500_000, 1, 3000, 0, -1], 1e6, 1e3);
        assert_eq!(si, [2.0, -0.5, 1e-6, 3.0, 0.0, -1e-3]);
        assert_eq!(
            from_si(&si, 1e6, 1e3),
            [2_000_000, -500_000, 1, 3000, 0, -1]
        );
        assert_eq!(
            from_si(&[f64::NAN, 1e300, -1e300, 0.0, 0.0, 0.0], 1.0, 1.0)[..3],
            [0, i32::MAX, i32::MIN]
        );
    }

    #[test]
    fn sequence_comparison_wraps() {
        assert_eq!(seq_ahead(5, 4), 1);
        assert_eq!(seq_ahead(4, 5), -1);
        assert_eq!(seq_ahead(4, 4), 0);
        assert_eq!(seq_ahead(2, u32::MAX), 3); // across the wrap
        assert_eq!(seq_ahead(u32::MAX, 2), -3);
    }
}
