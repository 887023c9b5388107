//! Encoding: a frame into a caller's buffer, COBS and delimiter included.

use core::fmt;

use crate::cobs::cobs_encode;
use crate::crc::crc16;
use crate::frame::{wire_len, ErrorReply, Frame, HelloReply, Message, PerChannel, SampleFrame};
use crate::{
    DELIMITER, MAX_CHANNELS, MAX_PAYLOAD_LEN, MIN_PROTOCOL_VERSION, PROTOCOL_VERSION,
    WATCHDOG_MIN_MS,
};

/// Why a frame could not be encoded.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum EncodeError {
    BufferTooSmall { needed: usize, available: usize },
    BadValue { field: &'static str },
}

// Display by hand rather than by `thiserror`: this crate has no dependencies, so no feature of
// one can pull `std` into a firmware build.
impl fmt::Display for EncodeError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::BufferTooSmall { needed, available } => write!(
                f,
                "output buffer of {available} bytes is too small for a {needed}-byte frame"
            ),
            Self::BadValue { field } => {
                write!(
                    f,
                    "{field} is out of range for protocol v{PROTOCOL_VERSION}"
                )
            }
        }
    }
}

impl core::error::Error for EncodeError {}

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
            if !(MIN_PROTOCOL_VERSION..=PROTOCOL_VERSION).contains(&h.protocol_version) {
                return Err(EncodeError::BadValue {
                    field: "protocol_version",
                });
            }
            // version 3 always says who it is; version 2 has no field for it
            if h.identity.is_some() != (h.protocol_version >= 3) {
                return Err(EncodeError::BadValue { field: "identity" });
            }
            check_channels(h.channels)?;
            if h.caps.is_some_and(|c| c.enabled & !c.supported != 0) {
                return Err(EncodeError::BadValue {
                    field: "caps_enabled",
                });
            }
            if h.watchdog_ms < WATCHDOG_MIN_MS {
                return Err(EncodeError::BadValue {
                    field: "watchdog_ms",
                });
            }
            Ok(())
        }
        Message::Sample(s) => check_channels(s.channels).map(|_| ()),
        Message::SetValve { open_mask } if *open_mask >> MAX_CHANNELS != 0 => {
            Err(EncodeError::BadValue { field: "open_mask" })
        }
        _ => Ok(()),
    }
}

fn write_body(message: &Message, w: &mut Writer<'_>) {
    match message {
        Message::Hello | Message::Stop | Message::Zero => {}
        Message::HelloExt { caps_request } => w.u16(*caps_request),
        Message::SetFlow { flow_ul_s } => {
            w.u8(flow_ul_s.channels);
            flow_ul_s.as_slice().iter().for_each(|&q| w.i16(q));
        }
        Message::SetVolume { volume_nl } => {
            w.u8(volume_nl.channels);
            volume_nl.as_slice().iter().for_each(|&v| w.i32(v));
        }
        Message::SetWatchdog { timeout_ms } => w.u16(*timeout_ms),
        Message::SetValve { open_mask } => w.u16(*open_mask),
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
            if let Some(id) = h.identity {
                w.bytes(&id.serial);
                w.u32(id.boot_id);
            }
            if let Some(caps) = h.caps {
                w.u16(caps.supported);
                w.u16(caps.enabled);
            }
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

/// Encode an extended HELLO asking for the capabilities `caps_request` (revision 1).
pub fn encode_hello_ext(seq: u8, caps_request: u16, out: &mut [u8]) -> Result<usize, EncodeError> {
    encode(&Frame::new(seq, Message::HelloExt { caps_request }), out)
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

/// Encode SET_VALVE (revision 2): bit i of `open_mask` opens channel i's reservoir valve.
pub fn encode_set_valve(seq: u8, open_mask: u16, out: &mut [u8]) -> Result<usize, EncodeError> {
    encode(&Frame::new(seq, Message::SetValve { open_mask }), out)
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
