//! The serial pump wire protocol, version 2: pure data, no I/O, no allocation.
//!
//! Version 2 keeps every frame layout of version 1; what changed is the device's watchdog
//! (armed only by SET_WATCHDOG, tripped until re-armed) and the two error codes that come with
//! it, NOT_ARMED and WATCHDOG_TRIPPED. The version byte of the HELLO reply is what tells them
//! apart.
//!
//! A frame on the wire is `COBS(payload) 0x00`, and a payload is
//! `type:u8 | seq:u8 | body | crc:u16`, all little-endian. The CRC is CRC-16/CCITT-FALSE over
//! `type | seq | body`. `docs/protocol.md` is the normative description (field tables, sizes,
//! hex examples); this module is its reference implementation and the tests keep the two equal.
//!
//! Invariants:
//! - a payload is at most [`MAX_PAYLOAD_LEN`] = 254 bytes, so COBS adds at most two bytes
//!   (exactly one for every frame this version defines, all of which are far shorter);
//! - [`encode`] only writes frames that [`FrameDecoder`] accepts, and decoding an encoded frame
//!   gives it back exactly (entries past `channels` are always zero);
//! - [`FrameDecoder`] never allocates and never panics: every 0x00 it sees ends exactly one
//!   chunk, which is counted as a frame, an error, or an empty chunk (ignored).

use crate::plant::MAX_CHANNELS;
use thiserror::Error;

/// The protocol version this module speaks (first byte of the HELLO reply).
pub const PROTOCOL_VERSION: u8 = 2;
/// Frame delimiter on the wire.
pub const DELIMITER: u8 = 0x00;
/// Bytes of `type | seq`.
pub const HEADER_LEN: usize = 2;
/// Bytes of the CRC trailer.
pub const CRC_LEN: usize = 2;
/// Longest payload (header + body + CRC) a frame may have.
pub const MAX_PAYLOAD_LEN: usize = 254;
/// Longest COBS-encoded payload (without the delimiter); also the decoder's buffer size.
pub const MAX_ENCODED_LEN: usize = MAX_PAYLOAD_LEN + 2;
/// Longest frame on the wire, delimiter included: size an encode buffer with this.
pub const MAX_WIRE_LEN: usize = MAX_ENCODED_LEN + 1;
/// Smallest device watchdog timeout a host may set (0 = off is not allowed).
pub const WATCHDOG_MIN_MS: u16 = 10;

/// Frame type codes (first payload byte). Host -> device below 0x80, device -> host from 0x80.
pub mod frame_type {
    pub const HELLO: u8 = 0x01;
    pub const SET_FLOW: u8 = 0x02;
    pub const SET_VOLUME: u8 = 0x03;
    pub const STOP: u8 = 0x04;
    pub const ZERO: u8 = 0x05;
    pub const SET_WATCHDOG: u8 = 0x06;
    pub const HELLO_REPLY: u8 = 0x81;
    pub const SAMPLE: u8 = 0x82;
    pub const ERROR: u8 = 0x83;
}

/// Decimal exponents of the protocol's units (unchanged since v1), relative to the project's
/// base units (s, kPa, ml, ml/s): one LSB is `10^exp` base units. The HELLO reply repeats them
/// so a client can verify them.
pub mod unit_exp {
    /// Device timestamps: microseconds.
    pub const TIME: i8 = -6;
    /// Pressure: 0.1 kPa = 1 hPa.
    pub const PRESSURE: i8 = -1;
    /// Volume: 1e-6 ml = 1 nl.
    pub const VOLUME: i8 = -6;
    /// Flow: 0.001 ml/s = 1 ul/s.
    pub const FLOW: i8 = -3;
}

// ---------------------------------------------------------------------------------------------
// Unit conversions (saturating; NaN becomes 0)
// ---------------------------------------------------------------------------------------------

/// Round `x` to the nearest integer and clamp it into `[lo, hi]`; NaN gives 0.
fn quantize(x: f64, lo: f64, hi: f64) -> f64 {
    if x.is_nan() {
        0.0
    } else {
        x.round().clamp(lo, hi)
    }
}

/// kPa -> wire pressure (hPa = 0.1 kPa), saturating.
pub fn kpa_to_hpa(pressure_kpa: f64) -> i16 {
    quantize(pressure_kpa * 10.0, i16::MIN as f64, i16::MAX as f64) as i16
}

/// Wire pressure (hPa) -> kPa.
pub fn hpa_to_kpa(pressure_hpa: i16) -> f64 {
    pressure_hpa as f64 * 0.1
}

/// ml -> wire volume (nl), saturating.
pub fn ml_to_nl(volume_ml: f64) -> i32 {
    quantize(volume_ml * 1e6, i32::MIN as f64, i32::MAX as f64) as i32
}

/// Wire volume (nl) -> ml.
pub fn nl_to_ml(volume_nl: i32) -> f64 {
    volume_nl as f64 * 1e-6
}

/// ml/s -> wire flow (ul/s), saturating.
pub fn ml_s_to_ul_s(flow_ml_s: f64) -> i16 {
    quantize(flow_ml_s * 1e3, i16::MIN as f64, i16::MAX as f64) as i16
}

/// Wire flow (ul/s) -> ml/s.
pub fn ul_s_to_ml_s(flow_ul_s: i16) -> f64 {
    flow_ul_s as f64 * 1e-3
}

// ---------------------------------------------------------------------------------------------
// CRC-16/CCITT-FALSE
// ---------------------------------------------------------------------------------------------

const fn crc16_table() -> [u16; 256] {
    let mut table = [0u16; 256];
    let mut i = 0;
    while i < 256 {
        let mut crc = (i as u16) << 8;
        let mut bit = 0;
        while bit < 8 {
            crc = if crc & 0x8000 != 0 {
                (crc << 1) ^ 0x1021
            } else {
                crc << 1
            };
            bit += 1;
        }
        table[i] = crc;
        i += 1;
    }
    table
}

static CRC16_TABLE: [u16; 256] = crc16_table();

/// CRC-16/CCITT-FALSE: poly 0x1021, init 0xFFFF, no reflection, no final xor.
/// Check value: `crc16(b"123456789") == 0x29B1`.
pub fn crc16(data: &[u8]) -> u16 {
    data.iter().fold(0xFFFF, |crc, &b| {
        (crc << 8) ^ CRC16_TABLE[usize::from((crc >> 8) as u8 ^ b)]
    })
}

// ---------------------------------------------------------------------------------------------
// COBS
// ---------------------------------------------------------------------------------------------

/// Worst-case COBS output length for `len` input bytes (no delimiter).
pub const fn cobs_max_len(len: usize) -> usize {
    len + len / 254 + 1
}

/// COBS-encode `src` into `dst` (no delimiter). Returns the encoded length, or None when `dst`
/// is shorter than `cobs_max_len(src.len())`. The output contains no 0x00.
pub fn cobs_encode(src: &[u8], dst: &mut [u8]) -> Option<usize> {
    if dst.len() < cobs_max_len(src.len()) {
        return None;
    }
    let mut code_at = 0; // where the current block's code byte goes
    let mut out = 1;
    let mut code: u8 = 1; // 1 + bytes in the current block
    for &b in src {
        if b == 0 {
            dst[code_at] = code;
            code_at = out;
            out += 1;
            code = 1;
        } else {
            dst[out] = b;
            out += 1;
            code += 1;
            if code == 0xFF {
                dst[code_at] = code;
                code_at = out;
                out += 1;
                code = 1;
            }
        }
    }
    dst[code_at] = code;
    Some(out)
}

/// COBS-decode `buf[..len]` in place (the decoded data is never longer than the encoded).
/// Returns the decoded length, or None when the encoding is malformed (a 0x00 inside, or a
/// block running past the end).
pub fn cobs_decode_in_place(buf: &mut [u8], len: usize) -> Option<usize> {
    let len = len.min(buf.len());
    let (mut read, mut write) = (0, 0);
    while read < len {
        let code = buf[read];
        if code == 0 {
            return None;
        }
        read += 1;
        let block_end = read + usize::from(code) - 1;
        if block_end > len {
            return None;
        }
        buf.copy_within(read..block_end, write);
        if buf[write..write + (block_end - read)].contains(&0) {
            return None;
        }
        write += block_end - read;
        read = block_end;
        if code != 0xFF && read < len {
            buf[write] = 0;
            write += 1;
        }
    }
    Some(write)
}

// ---------------------------------------------------------------------------------------------
// Messages
// ---------------------------------------------------------------------------------------------

/// Per-channel values with their count. Invariant: `1 <= channels <= MAX_CHANNELS` in every
/// frame that encodes or decodes, and `values[channels..]` are zero.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PerChannel<T> {
    pub channels: u8,
    pub values: [T; MAX_CHANNELS],
}

impl<T: Copy + Default> PerChannel<T> {
    /// The first `values.len()` channels; None when there are 0 or more than MAX_CHANNELS.
    pub fn from_slice(values: &[T]) -> Option<Self> {
        if values.is_empty() || values.len() > MAX_CHANNELS {
            return None;
        }
        let mut out = [T::default(); MAX_CHANNELS];
        out[..values.len()].copy_from_slice(values);
        Some(Self {
            channels: values.len() as u8,
            values: out,
        })
    }

    /// The meaningful entries.
    pub fn as_slice(&self) -> &[T] {
        &self.values[..usize::from(self.channels).min(MAX_CHANNELS)]
    }
}

/// HELLO reply: what the device is and the units it speaks.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct HelloReply {
    pub protocol_version: u8,
    pub channels: u8,
    /// Rate at which the device streams SAMPLE frames (and at most applies commands).
    pub sample_rate_hz: u16,
    /// The device watchdog timeout currently in force.
    pub watchdog_ms: u16,
    pub time_exp: i8,
    pub pressure_exp: i8,
    pub volume_exp: i8,
    pub flow_exp: i8,
    /// Above this pressure the device stops inflating and sets OVER_PRESSURE.
    pub pressure_max_hpa: i16,
    /// Volume counter range the pumps stay inside (VOLUME_LIMIT at the edges).
    pub volume_min_nl: i32,
    pub volume_max_nl: i32,
    /// Largest |flow| the device accepts in SET_FLOW.
    pub flow_max_ul_s: i16,
}

impl HelloReply {
    /// True when the reply's unit exponents are the protocol's units ([`unit_exp`]).
    pub fn has_standard_units(&self) -> bool {
        self.time_exp == unit_exp::TIME
            && self.pressure_exp == unit_exp::PRESSURE
            && self.volume_exp == unit_exp::VOLUME
            && self.flow_exp == unit_exp::FLOW
    }
}

/// One device measurement, in wire units.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SampleFrame {
    /// Device clock, microseconds, wrapping at 2^32 (about 71.6 minutes).
    pub device_time_us: u32,
    /// Status and fault bits, `plant::device_flags`.
    pub flags: u16,
    /// Sequence number of the last host frame the device accepted.
    pub ack_seq: u8,
    /// Invariant: `1 <= channels <= MAX_CHANNELS`; arrays are zero past it.
    pub channels: u8,
    pub pressure_hpa: [i16; MAX_CHANNELS],
    pub volume_nl: [i32; MAX_CHANNELS],
    pub flow_ul_s: [i16; MAX_CHANNELS],
}

/// Error codes of the ERROR reply.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u8)]
pub enum ErrorCode {
    /// CRC mismatch.
    BadCrc = 1,
    /// Frame type unknown (or not one the device accepts).
    UnknownType = 2,
    /// Body length wrong for the frame type (or channel count inconsistent with it).
    BadLength = 3,
    /// A field is out of range (channel count, flow, volume, watchdog, version).
    BadValue = 4,
    /// Malformed COBS, payload shorter than header + CRC, or a frame over the length limit.
    BadFraming = 5,
    /// SET_FLOW / SET_VOLUME before any SET_WATCHDOG since power-up: the device was never
    /// armed by this host (it rebooted, or the host skipped the handshake).
    NotArmed = 6,
    /// SET_FLOW / SET_VOLUME after the watchdog tripped: refused until SET_WATCHDOG re-arms.
    WatchdogTripped = 7,
}

impl ErrorCode {
    pub fn from_u8(code: u8) -> Option<Self> {
        Some(match code {
            1 => Self::BadCrc,
            2 => Self::UnknownType,
            3 => Self::BadLength,
            4 => Self::BadValue,
            5 => Self::BadFraming,
            6 => Self::NotArmed,
            7 => Self::WatchdogTripped,
            _ => return None,
        })
    }
}

/// ERROR reply: the device refused a frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ErrorReply {
    pub code: ErrorCode,
    /// Sequence number of the refused frame (as received; 0 when unreadable).
    pub offending_seq: u8,
    /// Frame type of the refused frame (as received; 0 when unreadable).
    pub offending_type: u8,
}

/// Every message of the protocol (the same set in v1 and v2).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Message {
    // host -> device
    Hello,
    SetFlow { flow_ul_s: PerChannel<i16> },
    SetVolume { volume_nl: PerChannel<i32> },
    Stop,
    Zero,
    SetWatchdog { timeout_ms: u16 },
    // device -> host
    HelloReply(HelloReply),
    Sample(SampleFrame),
    Error(ErrorReply),
}

impl Message {
    pub fn frame_type(&self) -> u8 {
        use frame_type::*;
        match self {
            Message::Hello => HELLO,
            Message::SetFlow { .. } => SET_FLOW,
            Message::SetVolume { .. } => SET_VOLUME,
            Message::Stop => STOP,
            Message::Zero => ZERO,
            Message::SetWatchdog { .. } => SET_WATCHDOG,
            Message::HelloReply(_) => HELLO_REPLY,
            Message::Sample(_) => SAMPLE,
            Message::Error(_) => ERROR,
        }
    }

    /// True for the frames a host sends (type < 0x80).
    pub fn is_host_to_device(&self) -> bool {
        self.frame_type() < 0x80
    }
}

/// A decoded (or to-be-encoded) frame: the sender's sequence number and the message.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Frame {
    pub seq: u8,
    pub message: Message,
}

impl Frame {
    pub fn new(seq: u8, message: Message) -> Self {
        Self { seq, message }
    }
}

// ---------------------------------------------------------------------------------------------
// Sizes
// ---------------------------------------------------------------------------------------------

/// Body length of HELLO reply (v1 and v2).
pub const HELLO_REPLY_BODY_LEN: usize = 22;
/// Bytes per channel in a SAMPLE body.
pub const SAMPLE_BYTES_PER_CHANNEL: usize = 8;
/// SAMPLE body bytes before the channel records.
pub const SAMPLE_FIXED_BODY_LEN: usize = 8;

/// On-wire length (COBS + delimiter) of a frame whose payload is `payload_len` bytes.
pub const fn wire_len_for_payload(payload_len: usize) -> usize {
    cobs_max_len(payload_len) + 1
}

/// On-wire bytes of a SET_FLOW frame for `channels` channels.
pub const fn set_flow_wire_len(channels: usize) -> usize {
    wire_len_for_payload(HEADER_LEN + 1 + 2 * channels + CRC_LEN)
}

/// On-wire bytes of a SAMPLE frame for `channels` channels.
pub const fn sample_wire_len(channels: usize) -> usize {
    wire_len_for_payload(
        HEADER_LEN + SAMPLE_FIXED_BODY_LEN + SAMPLE_BYTES_PER_CHANNEL * channels + CRC_LEN,
    )
}

fn body_len(message: &Message) -> usize {
    match message {
        Message::Hello | Message::Stop | Message::Zero => 0,
        Message::SetFlow { flow_ul_s } => 1 + 2 * usize::from(flow_ul_s.channels),
        Message::SetVolume { volume_nl } => 1 + 4 * usize::from(volume_nl.channels),
        Message::SetWatchdog { .. } => 2,
        Message::HelloReply(_) => HELLO_REPLY_BODY_LEN,
        Message::Sample(s) => {
            SAMPLE_FIXED_BODY_LEN + SAMPLE_BYTES_PER_CHANNEL * usize::from(s.channels)
        }
        Message::Error(_) => 3,
    }
}

/// On-wire length of `frame` (COBS overhead and delimiter included).
pub fn wire_len(frame: &Frame) -> usize {
    wire_len_for_payload(HEADER_LEN + body_len(&frame.message) + CRC_LEN)
}

// ---------------------------------------------------------------------------------------------
// Encoding
// ---------------------------------------------------------------------------------------------

/// Why a frame could not be encoded.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Error)]
pub enum EncodeError {
    #[error("output buffer of {available} bytes is too small for a {needed}-byte frame")]
    BufferTooSmall { needed: usize, available: usize },
    #[error("{field} is out of range for protocol v{PROTOCOL_VERSION}")]
    BadValue { field: &'static str },
}

/// Little-endian writer into a fixed buffer; sizes are checked before it is used.
struct Writer<'a> {
    buf: &'a mut [u8],
    pos: usize,
}

impl Writer<'_> {
    fn bytes(&mut self, b: &[u8]) {
        self.buf[self.pos..self.pos + b.len()].copy_from_slice(b);
        self.pos += b.len();
    }
    fn u8(&mut self, v: u8) {
        self.bytes(&[v]);
    }
    fn i8(&mut self, v: i8) {
        self.bytes(&v.to_le_bytes());
    }
    fn u16(&mut self, v: u16) {
        self.bytes(&v.to_le_bytes());
    }
    fn i16(&mut self, v: i16) {
        self.bytes(&v.to_le_bytes());
    }
    fn u32(&mut self, v: u32) {
        self.bytes(&v.to_le_bytes());
    }
    fn i32(&mut self, v: i32) {
        self.bytes(&v.to_le_bytes());
    }
}

fn check_channels(channels: u8) -> Result<usize, EncodeError> {
    let n = usize::from(channels);
    if (1..=MAX_CHANNELS).contains(&n) {
        Ok(n)
    } else {
        Err(EncodeError::BadValue { field: "channels" })
    }
}

/// Refuse what the decoder would refuse, so `decode(encode(f)) == f` for every encoded `f`.
fn validate_for_encode(message: &Message) -> Result<(), EncodeError> {
    match message {
        Message::SetFlow { flow_ul_s } => check_channels(flow_ul_s.channels).map(|_| ()),
        Message::SetVolume { volume_nl } => check_channels(volume_nl.channels).map(|_| ()),
        Message::SetWatchdog { timeout_ms } if *timeout_ms < WATCHDOG_MIN_MS => {
            Err(EncodeError::BadValue {
                field: "timeout_ms",
            })
        }
        Message::HelloReply(h) => {
            if h.protocol_version != PROTOCOL_VERSION {
                return Err(EncodeError::BadValue {
                    field: "protocol_version",
                });
            }
            check_channels(h.channels)?;
            if h.watchdog_ms < WATCHDOG_MIN_MS {
                return Err(EncodeError::BadValue {
                    field: "watchdog_ms",
                });
            }
            Ok(())
        }
        Message::Sample(s) => check_channels(s.channels).map(|_| ()),
        _ => Ok(()),
    }
}

fn write_body(message: &Message, w: &mut Writer<'_>) {
    match message {
        Message::Hello | Message::Stop | Message::Zero => {}
        Message::SetFlow { flow_ul_s } => {
            w.u8(flow_ul_s.channels);
            flow_ul_s.as_slice().iter().for_each(|&q| w.i16(q));
        }
        Message::SetVolume { volume_nl } => {
            w.u8(volume_nl.channels);
            volume_nl.as_slice().iter().for_each(|&v| w.i32(v));
        }
        Message::SetWatchdog { timeout_ms } => w.u16(*timeout_ms),
        Message::HelloReply(h) => {
            w.u8(h.protocol_version);
            w.u8(h.channels);
            w.u16(h.sample_rate_hz);
            w.u16(h.watchdog_ms);
            w.i8(h.time_exp);
            w.i8(h.pressure_exp);
            w.i8(h.volume_exp);
            w.i8(h.flow_exp);
            w.i16(h.pressure_max_hpa);
            w.i32(h.volume_min_nl);
            w.i32(h.volume_max_nl);
            w.i16(h.flow_max_ul_s);
        }
        Message::Sample(s) => {
            w.u32(s.device_time_us);
            w.u16(s.flags);
            w.u8(s.ack_seq);
            w.u8(s.channels);
            for i in 0..usize::from(s.channels) {
                w.i16(s.pressure_hpa[i]);
                w.i32(s.volume_nl[i]);
                w.i16(s.flow_ul_s[i]);
            }
        }
        Message::Error(e) => {
            w.u8(e.code as u8);
            w.u8(e.offending_seq);
            w.u8(e.offending_type);
        }
    }
}

/// Encode `frame` into `out` as `COBS(payload) 0x00`; returns the bytes written.
pub fn encode(frame: &Frame, out: &mut [u8]) -> Result<usize, EncodeError> {
    validate_for_encode(&frame.message)?;
    let needed = wire_len(frame);
    if out.len() < needed {
        return Err(EncodeError::BufferTooSmall {
            needed,
            available: out.len(),
        });
    }
    let mut payload = [0u8; MAX_PAYLOAD_LEN];
    let mut w = Writer {
        buf: &mut payload,
        pos: 0,
    };
    w.u8(frame.message.frame_type());
    w.u8(frame.seq);
    write_body(&frame.message, &mut w);
    let crc = crc16(&w.buf[..w.pos]);
    w.u16(crc);
    let payload_len = w.pos;
    // The size check above covers the COBS output and the delimiter.
    let n = cobs_encode(&payload[..payload_len], out).ok_or(EncodeError::BufferTooSmall {
        needed,
        available: out.len(),
    })?;
    out[n] = DELIMITER;
    Ok(n + 1)
}

/// Encode HELLO (host asks the device who it is; also starts the SAMPLE stream).
pub fn encode_hello(seq: u8, out: &mut [u8]) -> Result<usize, EncodeError> {
    encode(&Frame::new(seq, Message::Hello), out)
}

/// Encode SET_FLOW with one flow per channel (ul/s = 0.001 ml/s).
pub fn encode_set_flow(seq: u8, flow_ul_s: &[i16], out: &mut [u8]) -> Result<usize, EncodeError> {
    let flow_ul_s =
        PerChannel::from_slice(flow_ul_s).ok_or(EncodeError::BadValue { field: "channels" })?;
    encode(&Frame::new(seq, Message::SetFlow { flow_ul_s }), out)
}

/// Encode SET_VOLUME with one volume target per channel (nl).
pub fn encode_set_volume(seq: u8, volume_nl: &[i32], out: &mut [u8]) -> Result<usize, EncodeError> {
    let volume_nl =
        PerChannel::from_slice(volume_nl).ok_or(EncodeError::BadValue { field: "channels" })?;
    encode(&Frame::new(seq, Message::SetVolume { volume_nl }), out)
}

/// Encode STOP (all pumps to zero flow, volume targets cancelled).
pub fn encode_stop(seq: u8, out: &mut [u8]) -> Result<usize, EncodeError> {
    encode(&Frame::new(seq, Message::Stop), out)
}

/// Encode ZERO (all volume counters to zero).
pub fn encode_zero(seq: u8, out: &mut [u8]) -> Result<usize, EncodeError> {
    encode(&Frame::new(seq, Message::Zero), out)
}

/// Encode SET_WATCHDOG (timeout_ms >= WATCHDOG_MIN_MS).
pub fn encode_set_watchdog(seq: u8, timeout_ms: u16, out: &mut [u8]) -> Result<usize, EncodeError> {
    encode(&Frame::new(seq, Message::SetWatchdog { timeout_ms }), out)
}

/// Encode a HELLO reply.
pub fn encode_hello_reply(
    seq: u8,
    hello: &HelloReply,
    out: &mut [u8],
) -> Result<usize, EncodeError> {
    encode(&Frame::new(seq, Message::HelloReply(*hello)), out)
}

/// Encode a SAMPLE.
pub fn encode_sample(seq: u8, sample: &SampleFrame, out: &mut [u8]) -> Result<usize, EncodeError> {
    encode(&Frame::new(seq, Message::Sample(*sample)), out)
}

/// Encode an ERROR reply.
pub fn encode_error(seq: u8, error: &ErrorReply, out: &mut [u8]) -> Result<usize, EncodeError> {
    encode(&Frame::new(seq, Message::Error(*error)), out)
}

// ---------------------------------------------------------------------------------------------
// Decoding
// ---------------------------------------------------------------------------------------------

/// Why a delimited chunk is not a valid frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Error)]
pub enum DecodeError {
    #[error("frame longer than {MAX_ENCODED_LEN} encoded bytes; dropped up to the next delimiter")]
    TooLong,
    #[error("malformed COBS encoding")]
    Cobs,
    #[error("payload of {len} bytes is shorter than header + CRC (4 bytes)")]
    TooShort { len: usize },
    #[error("CRC mismatch (frame type {frame_type:#04x}, seq {seq} as received)")]
    BadCrc { frame_type: u8, seq: u8 },
    #[error("unknown frame type {frame_type:#04x} (seq {seq})")]
    UnknownType { frame_type: u8, seq: u8 },
    #[error(
        "frame type {frame_type:#04x} (seq {seq}): body of {body_len} bytes has the wrong length"
    )]
    BadLength {
        frame_type: u8,
        seq: u8,
        body_len: usize,
    },
    #[error("frame type {frame_type:#04x} (seq {seq}): {field} out of range")]
    BadValue {
        frame_type: u8,
        seq: u8,
        field: &'static str,
    },
    #[error("HELLO reply (seq {seq}) speaks protocol version {version}; this side speaks {PROTOCOL_VERSION}")]
    UnsupportedVersion { seq: u8, version: u8 },
}

impl DecodeError {
    /// The code an ERROR reply carries for this error.
    pub fn code(&self) -> ErrorCode {
        match self {
            Self::TooLong | Self::Cobs | Self::TooShort { .. } => ErrorCode::BadFraming,
            Self::BadCrc { .. } => ErrorCode::BadCrc,
            Self::UnknownType { .. } => ErrorCode::UnknownType,
            Self::BadLength { .. } => ErrorCode::BadLength,
            Self::BadValue { .. } | Self::UnsupportedVersion { .. } => ErrorCode::BadValue,
        }
    }

    /// (frame type, seq) of the offending frame as received, when it got that far.
    pub fn header(&self) -> Option<(u8, u8)> {
        match *self {
            Self::TooLong | Self::Cobs | Self::TooShort { .. } => None,
            Self::BadCrc { frame_type, seq }
            | Self::UnknownType { frame_type, seq }
            | Self::BadLength {
                frame_type, seq, ..
            }
            | Self::BadValue {
                frame_type, seq, ..
            } => Some((frame_type, seq)),
            Self::UnsupportedVersion { seq, .. } => Some((frame_type::HELLO_REPLY, seq)),
        }
    }

    /// The ERROR reply a device sends back for this error.
    pub fn to_reply(&self) -> ErrorReply {
        let (offending_type, offending_seq) = self.header().unwrap_or((0, 0));
        ErrorReply {
            code: self.code(),
            offending_seq,
            offending_type,
        }
    }
}

/// Little-endian reader over a body whose length was checked before.
struct Reader<'a> {
    buf: &'a [u8],
    pos: usize,
}

impl Reader<'_> {
    fn take<const N: usize>(&mut self) -> [u8; N] {
        let mut out = [0u8; N];
        out.copy_from_slice(&self.buf[self.pos..self.pos + N]);
        self.pos += N;
        out
    }
    fn u8(&mut self) -> u8 {
        self.take::<1>()[0]
    }
    fn i8(&mut self) -> i8 {
        i8::from_le_bytes(self.take())
    }
    fn u16(&mut self) -> u16 {
        u16::from_le_bytes(self.take())
    }
    fn i16(&mut self) -> i16 {
        i16::from_le_bytes(self.take())
    }
    fn u32(&mut self) -> u32 {
        u32::from_le_bytes(self.take())
    }
    fn i32(&mut self) -> i32 {
        i32::from_le_bytes(self.take())
    }
}

/// Parse a payload (COBS already removed): header, CRC, type, length, values.
pub fn decode_payload(payload: &[u8]) -> Result<Frame, DecodeError> {
    use frame_type::*;
    if payload.len() < HEADER_LEN + CRC_LEN {
        return Err(DecodeError::TooShort { len: payload.len() });
    }
    let (ty, seq) = (payload[0], payload[1]);
    let crc_at = payload.len() - CRC_LEN;
    let crc_rx = u16::from_le_bytes([payload[crc_at], payload[crc_at + 1]]);
    if crc16(&payload[..crc_at]) != crc_rx {
        return Err(DecodeError::BadCrc {
            frame_type: ty,
            seq,
        });
    }
    let body = &payload[HEADER_LEN..crc_at];
    let bad_length = DecodeError::BadLength {
        frame_type: ty,
        seq,
        body_len: body.len(),
    };
    let bad_value = |field| DecodeError::BadValue {
        frame_type: ty,
        seq,
        field,
    };
    let exact = |len: usize| {
        if body.len() == len {
            Ok(())
        } else {
            Err(bad_length)
        }
    };
    let mut r = Reader { buf: body, pos: 0 };
    let message = match ty {
        HELLO => exact(0).map(|_| Message::Hello)?,
        STOP => exact(0).map(|_| Message::Stop)?,
        ZERO => exact(0).map(|_| Message::Zero)?,
        SET_FLOW => {
            let n = channel_count(body, 2, bad_length, bad_value)?;
            r.u8();
            let mut flow_ul_s = PerChannel {
                channels: n as u8,
                values: [0i16; MAX_CHANNELS],
            };
            flow_ul_s.values[..n].iter_mut().for_each(|q| *q = r.i16());
            Message::SetFlow { flow_ul_s }
        }
        SET_VOLUME => {
            let n = channel_count(body, 4, bad_length, bad_value)?;
            r.u8();
            let mut volume_nl = PerChannel {
                channels: n as u8,
                values: [0i32; MAX_CHANNELS],
            };
            volume_nl.values[..n].iter_mut().for_each(|v| *v = r.i32());
            Message::SetVolume { volume_nl }
        }
        SET_WATCHDOG => {
            exact(2)?;
            let timeout_ms = r.u16();
            if timeout_ms < WATCHDOG_MIN_MS {
                return Err(bad_value("timeout_ms"));
            }
            Message::SetWatchdog { timeout_ms }
        }
        HELLO_REPLY => Message::HelloReply(decode_hello_reply(body, seq, bad_length, bad_value)?),
        SAMPLE => Message::Sample(decode_sample(body, bad_length, bad_value)?),
        ERROR => {
            exact(3)?;
            let code = ErrorCode::from_u8(r.u8()).ok_or(bad_value("code"))?;
            Message::Error(ErrorReply {
                code,
                offending_seq: r.u8(),
                offending_type: r.u8(),
            })
        }
        _ => {
            return Err(DecodeError::UnknownType {
                frame_type: ty,
                seq,
            })
        }
    };
    Ok(Frame { seq, message })
}

/// Channel count of a `count:u8 | count x value` body: length first, then range.
fn channel_count(
    body: &[u8],
    value_len: usize,
    bad_length: DecodeError,
    bad_value: impl Fn(&'static str) -> DecodeError,
) -> Result<usize, DecodeError> {
    let n = usize::from(*body.first().ok_or(bad_length)?);
    if body.len() != 1 + n * value_len {
        return Err(bad_length);
    }
    if !(1..=MAX_CHANNELS).contains(&n) {
        return Err(bad_value("channels"));
    }
    Ok(n)
}

fn decode_hello_reply(
    body: &[u8],
    seq: u8,
    bad_length: DecodeError,
    bad_value: impl Fn(&'static str) -> DecodeError,
) -> Result<HelloReply, DecodeError> {
    // The version byte comes first in every version, so a host can name a device of any other
    // version (older or newer) without reading the rest.
    let version = *body.first().ok_or(bad_length)?;
    if version != PROTOCOL_VERSION {
        return Err(DecodeError::UnsupportedVersion { seq, version });
    }
    if body.len() != HELLO_REPLY_BODY_LEN {
        return Err(bad_length);
    }
    let mut r = Reader { buf: body, pos: 0 };
    let h = HelloReply {
        protocol_version: r.u8(),
        channels: r.u8(),
        sample_rate_hz: r.u16(),
        watchdog_ms: r.u16(),
        time_exp: r.i8(),
        pressure_exp: r.i8(),
        volume_exp: r.i8(),
        flow_exp: r.i8(),
        pressure_max_hpa: r.i16(),
        volume_min_nl: r.i32(),
        volume_max_nl: r.i32(),
        flow_max_ul_s: r.i16(),
    };
    if !(1..=MAX_CHANNELS).contains(&usize::from(h.channels)) {
        return Err(bad_value("channels"));
    }
    if h.watchdog_ms < WATCHDOG_MIN_MS {
        return Err(bad_value("watchdog_ms"));
    }
    Ok(h)
}

fn decode_sample(
    body: &[u8],
    bad_length: DecodeError,
    bad_value: impl Fn(&'static str) -> DecodeError,
) -> Result<SampleFrame, DecodeError> {
    if body.len() < SAMPLE_FIXED_BODY_LEN {
        return Err(bad_length);
    }
    let n = usize::from(body[7]);
    if body.len() != SAMPLE_FIXED_BODY_LEN + SAMPLE_BYTES_PER_CHANNEL * n {
        return Err(bad_length);
    }
    if !(1..=MAX_CHANNELS).contains(&n) {
        return Err(bad_value("channels"));
    }
    let mut r = Reader { buf: body, pos: 0 };
    let mut s = SampleFrame {
        device_time_us: r.u32(),
        flags: r.u16(),
        ack_seq: r.u8(),
        channels: r.u8(),
        pressure_hpa: [0; MAX_CHANNELS],
        volume_nl: [0; MAX_CHANNELS],
        flow_ul_s: [0; MAX_CHANNELS],
    };
    for i in 0..n {
        s.pressure_hpa[i] = r.i16();
        s.volume_nl[i] = r.i32();
        s.flow_ul_s[i] = r.i16();
    }
    Ok(s)
}

/// Counters of a [`FrameDecoder`]. Invariant: `frames + errors + empty` equals the number of
/// delimiters pushed.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct DecoderStats {
    /// Valid frames returned.
    pub frames: u64,
    /// Chunks that were not valid frames (each returned as an error).
    pub errors: u64,
    /// Empty chunks (two delimiters in a row): ignored, as senders may send a spare 0x00.
    pub empty: u64,
}

/// Streaming frame decoder with a fixed buffer: bytes in, frames or errors out.
///
/// Bytes accumulate until a 0x00; the chunk is then COBS-decoded in place and parsed. A chunk
/// longer than [`MAX_ENCODED_LEN`] is dropped (its bytes are discarded as they come) and
/// reported as [`DecodeError::TooLong`] at its delimiter, so the decoder resyncs on the next
/// frame.
#[derive(Debug, Clone)]
pub struct FrameDecoder {
    buf: [u8; MAX_ENCODED_LEN],
    len: usize,
    overflowed: bool,
    stats: DecoderStats,
}

impl Default for FrameDecoder {
    fn default() -> Self {
        Self::new()
    }
}

impl FrameDecoder {
    pub fn new() -> Self {
        Self {
            buf: [0; MAX_ENCODED_LEN],
            len: 0,
            overflowed: false,
            stats: DecoderStats::default(),
        }
    }

    /// Push one byte; at a delimiter, returns the frame or error it ended (None for an empty
    /// chunk or a byte inside a frame).
    pub fn push(&mut self, byte: u8) -> Option<Result<Frame, DecodeError>> {
        if byte != DELIMITER {
            if self.len < self.buf.len() {
                self.buf[self.len] = byte;
                self.len += 1;
            } else {
                self.overflowed = true;
            }
            return None;
        }
        let result = self.finish_chunk();
        match result {
            None => self.stats.empty += 1,
            Some(Ok(_)) => self.stats.frames += 1,
            Some(Err(_)) => self.stats.errors += 1,
        }
        result
    }

    /// Push many bytes, calling `on_result` for every frame or error they complete.
    pub fn push_bytes(
        &mut self,
        bytes: &[u8],
        mut on_result: impl FnMut(Result<Frame, DecodeError>),
    ) {
        for &b in bytes {
            if let Some(r) = self.push(b) {
                on_result(r);
            }
        }
    }

    /// Discard a partial frame (e.g. after reopening a port). Counters are kept.
    pub fn reset(&mut self) {
        self.len = 0;
        self.overflowed = false;
    }

    /// Bytes of the frame in progress (not yet delimited).
    pub fn pending_len(&self) -> usize {
        self.len
    }

    pub fn stats(&self) -> DecoderStats {
        self.stats
    }

    fn finish_chunk(&mut self) -> Option<Result<Frame, DecodeError>> {
        let (len, overflowed) = (self.len, self.overflowed);
        self.reset();
        if overflowed {
            return Some(Err(DecodeError::TooLong));
        }
        if len == 0 {
            return None;
        }
        let Some(payload_len) = cobs_decode_in_place(&mut self.buf, len) else {
            return Some(Err(DecodeError::Cobs));
        };
        Some(decode_payload(&self.buf[..payload_len]))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::plant::device_flags;
    use crate::rng::Rng;
    use proptest::prelude::*;

    fn enc(frame: &Frame) -> Vec<u8> {
        let mut out = [0u8; MAX_WIRE_LEN];
        let n = encode(frame, &mut out).expect("encodes");
        out[..n].to_vec()
    }

    fn decode_all(bytes: &[u8]) -> (Vec<Result<Frame, DecodeError>>, DecoderStats) {
        let mut d = FrameDecoder::new();
        let mut out = Vec::new();
        d.push_bytes(bytes, |r| out.push(r));
        (out, d.stats())
    }

    fn hex(bytes: &[u8]) -> String {
        bytes
            .iter()
            .map(|b| format!("{b:02X}"))
            .collect::<Vec<_>>()
            .join(" ")
    }

    // ---- the example frames (also the hex examples of docs/protocol.md) ----

    fn example_hello_reply() -> HelloReply {
        HelloReply {
            protocol_version: PROTOCOL_VERSION,
            channels: 3,
            sample_rate_hz: 250,
            watchdog_ms: 100,
            time_exp: unit_exp::TIME,
            pressure_exp: unit_exp::PRESSURE,
            volume_exp: unit_exp::VOLUME,
            flow_exp: unit_exp::FLOW,
            pressure_max_hpa: 3000,
            volume_min_nl: 0,
            volume_max_nl: 25_000_000,
            flow_max_ul_s: 5000,
        }
    }

    fn example_sample() -> SampleFrame {
        let mut s = SampleFrame {
            device_time_us: 4_000_000,
            flags: device_flags::VOLUME_LIMIT as u16,
            ack_seq: 41,
            channels: 3,
            pressure_hpa: [0; MAX_CHANNELS],
            volume_nl: [0; MAX_CHANNELS],
            flow_ul_s: [0; MAX_CHANNELS],
        };
        s.pressure_hpa[..3].copy_from_slice(&[1321, 1459, 1325]); // 132.1, 145.9, 132.5 kPa
        s.volume_nl[..3].copy_from_slice(&[3_000_000, 3_000_000, 3_000_000]); // 3 ml
        s.flow_ul_s[..3].copy_from_slice(&[500, -250, 0]); // 0.5, -0.25, 0 ml/s
        s
    }

    fn examples() -> Vec<(&'static str, Frame)> {
        let flows = PerChannel::from_slice(&[500i16, -250, 0]).unwrap();
        let vols = PerChannel::from_slice(&[3_000_000i32, 2_500_000, 4_000_000]).unwrap();
        vec![
            ("HELLO", Frame::new(0, Message::Hello)),
            (
                "SET_FLOW",
                Frame::new(42, Message::SetFlow { flow_ul_s: flows }),
            ),
            (
                "SET_VOLUME",
                Frame::new(43, Message::SetVolume { volume_nl: vols }),
            ),
            ("STOP", Frame::new(44, Message::Stop)),
            ("ZERO", Frame::new(45, Message::Zero)),
            (
                "SET_WATCHDOG",
                Frame::new(1, Message::SetWatchdog { timeout_ms: 100 }),
            ),
            (
                "HELLO_REPLY",
                Frame::new(0, Message::HelloReply(example_hello_reply())),
            ),
            ("SAMPLE", Frame::new(17, Message::Sample(example_sample()))),
            (
                "ERROR",
                Frame::new(
                    18,
                    Message::Error(ErrorReply {
                        code: ErrorCode::BadCrc,
                        offending_seq: 42,
                        offending_type: frame_type::SET_FLOW,
                    }),
                ),
            ),
        ]
    }

    /// Golden wire bytes: any change here is a protocol change (bump the version, update the
    /// docs). These exact lines are pasted in docs/protocol.md.
    const GOLDEN: &[(&str, &str)] = &[
        ("HELLO", "02 01 03 3E 2E 00"),
        ("SET_FLOW", "08 02 2A 03 F4 01 06 FF 01 03 35 39 00"),
        (
            "SET_VOLUME",
            "07 03 2B 03 C0 C6 2D 04 A0 25 26 01 03 09 3D 03 11 A7 00",
        ),
        ("STOP", "05 04 2C 25 34 00"),
        ("ZERO", "05 05 2D 35 17 00"),
        ("SET_WATCHDOG", "04 06 01 64 03 87 53 00"),
        (
            "HELLO_REPLY",
            "02 81 04 02 03 FA 02 64 07 FA FF FA FD B8 0B 01 01 01 09 40 78 7D 01 88 13 81 51 00",
        ),
        (
            "SAMPLE",
            "03 82 11 03 09 3D 02 01 08 29 03 29 05 C0 C6 2D 08 F4 01 B3 05 C0 C6 2D 08 06 FF 2D \
             05 C0 C6 2D 01 01 03 FD 09 00",
        ),
        ("ERROR", "08 83 12 01 2A 02 9E D5 00"),
    ];

    #[test]
    fn print_hex_examples() {
        // `cargo test print_hex_examples -- --nocapture` prints the lines of docs/protocol.md.
        for (name, frame) in examples() {
            let bytes = enc(&frame);
            let mut payload = bytes[..bytes.len() - 1].to_vec();
            let n = cobs_decode_in_place(&mut payload, bytes.len() - 1).unwrap();
            println!("{name} payload ({n} B): {}", hex(&payload[..n]));
            println!("{name} wire ({} B): {}", bytes.len(), hex(&bytes));
        }
    }

    #[test]
    fn golden_wire_bytes() {
        for ((name, frame), (gname, ghex)) in examples().iter().zip(GOLDEN) {
            assert_eq!(name, gname);
            assert_eq!(&hex(&enc(frame)), ghex, "{name}");
        }
    }

    #[test]
    fn docs_contain_golden_bytes() {
        // The doc lives in the main repository (docs/protocol.md, two levels above the crate).
        let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../docs/protocol.md");
        let Ok(doc) = std::fs::read_to_string(&path) else {
            eprintln!("{} not found: check skipped", path.display());
            return;
        };
        for (name, ghex) in GOLDEN {
            assert!(
                doc.contains(ghex),
                "docs/protocol.md lacks the {name} example `{ghex}`"
            );
        }
    }

    #[test]
    fn crc_check_value() {
        assert_eq!(crc16(b"123456789"), 0x29B1);
        assert_eq!(crc16(b""), 0xFFFF);
    }

    #[test]
    fn cobs_known_vectors() {
        let cases: &[(&[u8], &[u8])] = &[
            (&[0x00], &[0x01, 0x01]),
            (&[0x00, 0x00], &[0x01, 0x01, 0x01]),
            (&[0x11, 0x22, 0x00, 0x33], &[0x03, 0x11, 0x22, 0x02, 0x33]),
            (&[0x11, 0x22, 0x33, 0x44], &[0x05, 0x11, 0x22, 0x33, 0x44]),
            (&[0x11, 0x00, 0x00, 0x00], &[0x02, 0x11, 0x01, 0x01, 0x01]),
        ];
        for (raw, coded) in cases {
            let mut out = [0u8; 16];
            let n = cobs_encode(raw, &mut out).unwrap();
            assert_eq!(&out[..n], *coded);
            let n = cobs_decode_in_place(&mut out, n).unwrap();
            assert_eq!(&out[..n], *raw);
        }
        // 254 non-zero bytes: one full block.
        let raw: Vec<u8> = (1..=254).map(|i| i as u8).collect();
        let mut out = [0u8; 300];
        let n = cobs_encode(&raw, &mut out).unwrap();
        assert_eq!(out[0], 0xFF);
        assert!(!out[..n].contains(&0));
        let n = cobs_decode_in_place(&mut out, n).unwrap();
        assert_eq!(&out[..n], &raw[..]);
    }

    #[test]
    fn round_trip_every_frame_type() {
        for (name, frame) in examples() {
            let bytes = enc(&frame);
            assert_eq!(bytes.len(), wire_len(&frame), "{name}");
            assert_eq!(*bytes.last().unwrap(), 0);
            assert!(!bytes[..bytes.len() - 1].contains(&0), "{name}");
            let (out, stats) = decode_all(&bytes);
            assert_eq!(out, vec![Ok(frame)], "{name}");
            assert_eq!(stats.frames, 1);
        }
    }

    #[test]
    fn typed_encoders_match_generic() {
        let mut a = [0u8; MAX_WIRE_LEN];
        let mut b = [0u8; MAX_WIRE_LEN];
        let n = encode_set_flow(7, &[1, -2, 3], &mut a).unwrap();
        let flow_ul_s = PerChannel::from_slice(&[1i16, -2, 3]).unwrap();
        let m = encode(&Frame::new(7, Message::SetFlow { flow_ul_s }), &mut b).unwrap();
        assert_eq!(a[..n], b[..m]);
        assert!(encode_hello(1, &mut a).is_ok());
        assert!(encode_stop(1, &mut a).is_ok());
        assert!(encode_zero(1, &mut a).is_ok());
        assert!(encode_set_volume(1, &[5], &mut a).is_ok());
        assert!(encode_set_watchdog(1, 10, &mut a).is_ok());
        assert!(encode_hello_reply(1, &example_hello_reply(), &mut a).is_ok());
        assert!(encode_sample(1, &example_sample(), &mut a).is_ok());
        let e = ErrorReply {
            code: ErrorCode::BadValue,
            offending_seq: 1,
            offending_type: 2,
        };
        assert!(encode_error(1, &e, &mut a).is_ok());
    }

    #[test]
    fn encode_refuses_what_decode_would_refuse() {
        let mut out = [0u8; MAX_WIRE_LEN];
        assert_eq!(
            encode_set_watchdog(0, 9, &mut out),
            Err(EncodeError::BadValue {
                field: "timeout_ms"
            })
        );
        assert_eq!(
            encode_set_watchdog(0, 0, &mut out),
            Err(EncodeError::BadValue {
                field: "timeout_ms"
            })
        );
        assert!(encode_set_flow(0, &[], &mut out).is_err());
        assert!(encode_set_flow(0, &[0; MAX_CHANNELS + 1], &mut out).is_err());
        for other_version in [1, PROTOCOL_VERSION + 1] {
            let mut h = example_hello_reply();
            h.protocol_version = other_version;
            assert!(encode_hello_reply(0, &h, &mut out).is_err());
        }
        let mut small = [0u8; 5];
        assert_eq!(
            encode_set_flow(0, &[1, 2, 3], &mut small),
            Err(EncodeError::BufferTooSmall {
                needed: 13,
                available: 5
            })
        );
    }

    /// Build a payload by hand (header + body + CRC) and COBS-frame it: for malformed frames.
    fn raw_frame(ty: u8, seq: u8, body: &[u8]) -> Vec<u8> {
        let mut payload = vec![ty, seq];
        payload.extend_from_slice(body);
        let crc = crc16(&payload);
        payload.extend_from_slice(&crc.to_le_bytes());
        let mut out = vec![0u8; cobs_max_len(payload.len()) + 1];
        let n = cobs_encode(&payload, &mut out).unwrap();
        out.truncate(n);
        out.push(0);
        out
    }

    #[test]
    fn decode_errors_are_specific() {
        use frame_type::*;
        let one = |bytes: Vec<u8>| decode_all(&bytes).0.remove(0);
        assert_eq!(
            one(raw_frame(0x7E, 3, &[])),
            Err(DecodeError::UnknownType {
                frame_type: 0x7E,
                seq: 3
            })
        );
        assert_eq!(
            one(raw_frame(STOP, 3, &[1])),
            Err(DecodeError::BadLength {
                frame_type: STOP,
                seq: 3,
                body_len: 1
            })
        );
        assert_eq!(
            one(raw_frame(SET_FLOW, 4, &[3, 0, 0, 0, 0])),
            Err(DecodeError::BadLength {
                frame_type: SET_FLOW,
                seq: 4,
                body_len: 5
            })
        );
        assert_eq!(
            one(raw_frame(SET_FLOW, 4, &[0])),
            Err(DecodeError::BadValue {
                frame_type: SET_FLOW,
                seq: 4,
                field: "channels"
            })
        );
        let too_many = [vec![13u8], vec![0u8; 26]].concat();
        assert_eq!(
            one(raw_frame(SET_FLOW, 4, &too_many)),
            Err(DecodeError::BadValue {
                frame_type: SET_FLOW,
                seq: 4,
                field: "channels"
            })
        );
        assert_eq!(
            one(raw_frame(SET_WATCHDOG, 5, &0u16.to_le_bytes())),
            Err(DecodeError::BadValue {
                frame_type: SET_WATCHDOG,
                seq: 5,
                field: "timeout_ms"
            })
        );
        assert_eq!(
            one(raw_frame(ERROR, 5, &[99, 0, 0])),
            Err(DecodeError::BadValue {
                frame_type: ERROR,
                seq: 5,
                field: "code"
            })
        );
        // a v1 device and a newer one are both named by their version, whatever follows
        for version in [1, PROTOCOL_VERSION + 1] {
            assert_eq!(
                one(raw_frame(HELLO_REPLY, 6, &[version, 3, 4])),
                Err(DecodeError::UnsupportedVersion { seq: 6, version })
            );
        }
        let mut bad_crc = raw_frame(HELLO, 7, &[]);
        bad_crc[3] ^= 0x01; // a CRC byte (not a COBS code byte for this frame)
        assert_eq!(
            one(bad_crc),
            Err(DecodeError::BadCrc {
                frame_type: HELLO,
                seq: 7
            })
        );
        assert_eq!(
            one(vec![0x02, 0x01, 0x00]),
            Err(DecodeError::TooShort { len: 1 })
        );
        assert_eq!(one(vec![0x05, 0x01, 0x00]), Err(DecodeError::Cobs));
    }

    #[test]
    fn error_codes_one_to_seven_round_trip_and_others_are_bad_values() {
        use frame_type::ERROR;
        for code in 1..=7u8 {
            let e = ErrorReply {
                code: ErrorCode::from_u8(code).expect("a v2 code"),
                offending_seq: 3,
                offending_type: frame_type::SET_FLOW,
            };
            assert_eq!(e.code as u8, code);
            let frame = Frame::new(9, Message::Error(e));
            assert_eq!(decode_all(&enc(&frame)).0, vec![Ok(frame)]);
        }
        assert_eq!(ErrorCode::from_u8(6), Some(ErrorCode::NotArmed));
        assert_eq!(ErrorCode::from_u8(7), Some(ErrorCode::WatchdogTripped));
        for unknown in [0u8, 8, 255] {
            assert_eq!(
                decode_all(&raw_frame(ERROR, 5, &[unknown, 0, 0])).0,
                vec![Err(DecodeError::BadValue {
                    frame_type: ERROR,
                    seq: 5,
                    field: "code"
                })]
            );
        }
    }

    #[test]
    fn error_reply_for_each_decode_error() {
        let e = DecodeError::BadCrc {
            frame_type: 2,
            seq: 9,
        };
        assert_eq!(
            e.to_reply(),
            ErrorReply {
                code: ErrorCode::BadCrc,
                offending_seq: 9,
                offending_type: 2
            }
        );
        assert_eq!(DecodeError::TooLong.to_reply().code, ErrorCode::BadFraming);
        assert_eq!(DecodeError::TooLong.to_reply().offending_seq, 0);
    }

    #[test]
    fn overlong_frame_is_dropped_and_decoder_resyncs() {
        let mut stream = vec![0x42u8; 1000];
        stream.push(0);
        let good = Frame::new(9, Message::Stop);
        stream.extend(enc(&good));
        let (out, stats) = decode_all(&stream);
        assert_eq!(out, vec![Err(DecodeError::TooLong), Ok(good)]);
        assert_eq!(stats.errors, 1);
        assert_eq!(stats.frames, 1);
    }

    #[test]
    fn empty_chunks_are_ignored_but_counted() {
        let good = Frame::new(1, Message::Hello);
        let stream = [vec![0, 0], enc(&good), vec![0]].concat();
        let (out, stats) = decode_all(&stream);
        assert_eq!(out, vec![Ok(good)]);
        assert_eq!(stats.empty, 3);
    }

    #[test]
    fn sizes_fit_the_115200_baud_budget() {
        // 115200 baud 8N1 = 11520 bytes/s; at 250 Hz that is 46.08 bytes per 4 ms period.
        let budget = 115_200.0 / 10.0 / 250.0;
        assert_eq!(set_flow_wire_len(3), 13);
        assert_eq!(sample_wire_len(3), 38);
        assert!(sample_wire_len(3) <= 40);
        assert!((set_flow_wire_len(3) as f64) < budget);
        assert!((sample_wire_len(3) as f64) < budget);
        // largest frame of the protocol fits the decoder
        assert!(sample_wire_len(MAX_CHANNELS) - 1 <= MAX_ENCODED_LEN);
        for (name, frame) in examples() {
            let expected = match name {
                "HELLO" | "STOP" | "ZERO" => 6,
                "SET_FLOW" => 13,
                "SET_VOLUME" => 19,
                "SET_WATCHDOG" => 8,
                "HELLO_REPLY" => 28,
                "SAMPLE" => 38,
                "ERROR" => 9,
                _ => unreachable!(),
            };
            assert_eq!(wire_len(&frame), expected, "{name}");
        }
    }

    #[test]
    fn unit_conversions_round_and_saturate() {
        assert_eq!(kpa_to_hpa(132.14), 1321);
        assert_eq!(kpa_to_hpa(1e9), i16::MAX);
        assert_eq!(kpa_to_hpa(f64::NAN), 0);
        assert_eq!(ml_to_nl(3.0), 3_000_000);
        assert_eq!(ml_to_nl(-1e12), i32::MIN);
        assert_eq!(ml_s_to_ul_s(0.5), 500);
        assert_eq!(ml_s_to_ul_s(-0.0004), 0);
        assert!((hpa_to_kpa(1321) - 132.1).abs() < 1e-9);
        assert!((nl_to_ml(2_500_000) - 2.5).abs() < 1e-12);
        assert!((ul_s_to_ml_s(-250) + 0.25).abs() < 1e-12);
    }

    // ---- property tests ----

    fn per_channel<T: Copy + Default + std::fmt::Debug>(
        value: impl Strategy<Value = T>,
    ) -> impl Strategy<Value = PerChannel<T>> {
        prop::collection::vec(value, 1..=MAX_CHANNELS)
            .prop_map(|v| PerChannel::from_slice(&v).unwrap())
    }

    fn arb_sample() -> impl Strategy<Value = SampleFrame> {
        (
            any::<u32>(),
            any::<u16>(),
            any::<u8>(),
            prop::collection::vec((any::<i16>(), any::<i32>(), any::<i16>()), 1..=MAX_CHANNELS),
        )
            .prop_map(|(t, flags, ack, ch)| {
                let mut s = SampleFrame {
                    device_time_us: t,
                    flags,
                    ack_seq: ack,
                    channels: ch.len() as u8,
                    pressure_hpa: [0; MAX_CHANNELS],
                    volume_nl: [0; MAX_CHANNELS],
                    flow_ul_s: [0; MAX_CHANNELS],
                };
                for (i, (p, v, q)) in ch.into_iter().enumerate() {
                    s.pressure_hpa[i] = p;
                    s.volume_nl[i] = v;
                    s.flow_ul_s[i] = q;
                }
                s
            })
    }

    fn arb_hello_reply() -> impl Strategy<Value = HelloReply> {
        (
            1u8..=MAX_CHANNELS as u8,
            any::<u16>(),
            WATCHDOG_MIN_MS..,
            any::<[i8; 4]>(),
            any::<i16>(),
            any::<(i32, i32)>(),
            any::<i16>(),
        )
            .prop_map(
                |(channels, rate, wd, exps, pmax, (vmin, vmax), qmax)| HelloReply {
                    protocol_version: PROTOCOL_VERSION,
                    channels,
                    sample_rate_hz: rate,
                    watchdog_ms: wd,
                    time_exp: exps[0],
                    pressure_exp: exps[1],
                    volume_exp: exps[2],
                    flow_exp: exps[3],
                    pressure_max_hpa: pmax,
                    volume_min_nl: vmin,
                    volume_max_nl: vmax,
                    flow_max_ul_s: qmax,
                },
            )
    }

    fn arb_message() -> impl Strategy<Value = Message> {
        prop_oneof![
            Just(Message::Hello),
            per_channel(any::<i16>()).prop_map(|flow_ul_s| Message::SetFlow { flow_ul_s }),
            per_channel(any::<i32>()).prop_map(|volume_nl| Message::SetVolume { volume_nl }),
            Just(Message::Stop),
            Just(Message::Zero),
            (WATCHDOG_MIN_MS..).prop_map(|timeout_ms| Message::SetWatchdog { timeout_ms }),
            arb_hello_reply().prop_map(Message::HelloReply),
            arb_sample().prop_map(Message::Sample),
            (1u8..=7, any::<u8>(), any::<u8>()).prop_map(|(c, s, t)| Message::Error(ErrorReply {
                code: ErrorCode::from_u8(c).unwrap(),
                offending_seq: s,
                offending_type: t,
            })),
        ]
    }

    fn arb_frame() -> impl Strategy<Value = Frame> {
        (any::<u8>(), arb_message()).prop_map(|(seq, message)| Frame { seq, message })
    }

    /// Positions of COBS code bytes in an encoded frame (without its delimiter).
    fn code_positions(encoded: &[u8]) -> Vec<usize> {
        let mut pos = Vec::new();
        let mut i = 0;
        while i < encoded.len() {
            pos.push(i);
            i += usize::from(encoded[i]);
        }
        pos
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(512))]

        #[test]
        fn any_frame_round_trips(frame in arb_frame()) {
            let bytes = enc(&frame);
            prop_assert_eq!(bytes.len(), wire_len(&frame));
            let (out, _) = decode_all(&bytes);
            prop_assert_eq!(out, vec![Ok(frame)]);
        }

        #[test]
        fn arbitrary_bytes_never_panic_and_are_accounted(
            bytes in prop::collection::vec(any::<u8>(), 0..3000)
        ) {
            let mut d = FrameDecoder::new();
            let mut results = 0u64;
            d.push_bytes(&bytes, |_| results += 1);
            let s = d.stats();
            let delimiters = bytes.iter().filter(|&&b| b == 0).count() as u64;
            prop_assert_eq!(s.frames + s.errors + s.empty, delimiters);
            prop_assert_eq!(s.frames + s.errors, results);
            prop_assert!(d.pending_len() <= MAX_ENCODED_LEN);
        }

        /// A single-bit flip in a data byte (not a COBS code byte, not turning it into the
        /// delimiter) is a single-bit error of the payload, which CRC-16 always detects: the
        /// frame must be reported as an error and the next frame must decode exactly.
        #[test]
        fn single_bit_flips_are_always_caught(
            frame in arb_frame(), next in arb_frame(), pick in any::<prop::sample::Index>(), bit in 0u8..8
        ) {
            let mut bytes = enc(&frame);
            let codes = code_positions(&bytes[..bytes.len() - 1]);
            let data: Vec<usize> = (0..bytes.len() - 1)
                .filter(|i| !codes.contains(i) && bytes[*i] ^ (1 << bit) != 0)
                .collect();
            prop_assume!(!data.is_empty());
            let i = data[pick.index(data.len())];
            bytes[i] ^= 1 << bit;
            bytes.extend(enc(&next));
            let (out, stats) = decode_all(&bytes);
            prop_assert_eq!(out.len(), 2);
            prop_assert!(out[0].is_err(), "mis-decoded: {:?}", out[0]);
            prop_assert_eq!(&out[1], &Ok(next));
            prop_assert_eq!(stats.errors, 1);
        }

        /// Random corruption (bit flips, dropped bytes, inserted bytes) anywhere in a stream:
        /// never a panic, every delimiter accounted for, and every frame whose bytes and both
        /// bounding delimiters were untouched decodes exactly, in order.
        #[test]
        fn random_corruption_spares_untouched_frames(
            frames in prop::collection::vec(arb_frame(), 1..8),
            edits in prop::collection::vec((any::<prop::sample::Index>(), 0u8..3, any::<u8>()), 0..4),
        ) {
            let encoded: Vec<Vec<u8>> = frames.iter().map(enc).collect();
            // owner[i] = index of the frame byte i belongs to (its delimiter included)
            let mut stream = Vec::new();
            let mut owner = Vec::new();
            for (k, e) in encoded.iter().enumerate() {
                stream.extend_from_slice(e);
                owner.extend(std::iter::repeat_n(k, e.len()));
            }
            let mut touched = vec![false; frames.len()];
            // apply edits from the back so earlier indices stay valid
            let mut positions: Vec<_> = edits
                .iter()
                .map(|(idx, kind, val)| (idx.index(stream.len()), *kind, *val))
                .collect();
            positions.sort_by_key(|p| std::cmp::Reverse(p.0));
            positions.dedup_by_key(|p| p.0);
            for (i, kind, val) in positions {
                let k = owner[i];
                touched[k] = true;
                // a delimiter edit also merges into / splits the next frame
                if stream[i] == 0 && k + 1 < frames.len() {
                    touched[k + 1] = true;
                }
                match kind {
                    0 => stream[i] ^= 1 << (val % 8),
                    1 => { stream.remove(i); }
                    _ => stream.insert(i, val),
                }
            }
            let (out, stats) = decode_all(&stream);
            let delimiters = stream.iter().filter(|&&b| b == 0).count() as u64;
            prop_assert_eq!(stats.frames + stats.errors + stats.empty, delimiters);
            let decoded: Vec<Frame> = out.iter().filter_map(|r| r.ok()).collect();
            let untouched: Vec<Frame> = frames
                .iter()
                .zip(&touched)
                .filter(|(_, t)| !**t)
                .map(|(f, _)| *f)
                .collect();
            // untouched frames appear, in order, among the decoded ones
            let mut it = decoded.iter();
            for f in &untouched {
                prop_assert!(it.any(|d| d == f), "untouched frame {:?} lost", f);
            }
        }
    }

    /// Every single-bit flip of every byte (COBS code bytes and the delimiter included) of the
    /// example frames: exhaustive and deterministic. A code-byte flip is not a single-bit
    /// payload error, so CRC-16 does not guarantee this in general; for these frames it holds.
    #[test]
    fn exhaustive_bit_flips_of_examples_never_mis_decode() {
        let tail = enc(&Frame::new(200, Message::Stop));
        for (name, frame) in examples() {
            let clean = enc(&frame);
            for i in 0..clean.len() {
                for bit in 0..8 {
                    let mut bytes = clean.clone();
                    bytes[i] ^= 1 << bit;
                    bytes.extend_from_slice(&tail);
                    let (out, _) = decode_all(&bytes);
                    for r in out.iter().flatten() {
                        assert!(
                            r.seq == 200 && r.message == Message::Stop,
                            "{name}: flip byte {i} bit {bit} mis-decoded as {r:?}"
                        );
                    }
                }
            }
        }
    }

    /// Monte Carlo over heavily corrupted frames, deterministic seed: a corrupted chunk that
    /// still decodes must be rare (CRC-16 passes a random chunk with probability 2^-16, and
    /// the length and value checks reject most of those too).
    #[test]
    fn corrupted_frames_rarely_pass_as_valid() {
        let mut rng = Rng::new(0x5eed);
        let trials = 40_000;
        let mut mis_decoded = 0u32;
        let mut corrupted_chunks = 0u32;
        for _ in 0..trials {
            let channels = 1 + (rng.next_u64() % MAX_CHANNELS as u64) as usize;
            let mut s = example_sample();
            s.channels = channels as u8;
            for i in 0..channels {
                s.pressure_hpa[i] = rng.next_u64() as i16;
                s.volume_nl[i] = rng.next_u64() as i32;
                s.flow_ul_s[i] = rng.next_u64() as i16;
            }
            for i in channels..MAX_CHANNELS {
                s.pressure_hpa[i] = 0;
                s.volume_nl[i] = 0;
                s.flow_ul_s[i] = 0;
            }
            let frame = Frame::new(rng.next_u64() as u8, Message::Sample(s));
            let mut bytes = enc(&frame);
            bytes.pop(); // corrupt the body only; re-add the delimiter below
            let edits = 2 + rng.next_u64() % 6;
            for _ in 0..edits {
                let i = (rng.next_u64() as usize) % bytes.len().max(1);
                match rng.next_u64() % 3 {
                    0 => bytes[i] ^= 1 << (rng.next_u64() % 8),
                    1 if bytes.len() > 1 => {
                        bytes.remove(i);
                    }
                    _ => bytes.insert(i, rng.next_u64() as u8),
                }
            }
            bytes.push(0);
            let (out, _) = decode_all(&bytes);
            corrupted_chunks += out.len() as u32;
            mis_decoded += out
                .iter()
                .filter(|r| matches!(r, Ok(f) if *f != frame))
                .count() as u32;
        }
        let bound = 4.0 * corrupted_chunks as f64 / 65536.0 + 3.0;
        println!(
            "corrupted chunks {corrupted_chunks}, mis-decoded {mis_decoded}, bound {bound:.1}"
        );
        assert!((mis_decoded as f64) <= bound);
    }
}
