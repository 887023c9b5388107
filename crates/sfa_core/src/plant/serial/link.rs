//! Port I/O and the handshake: one open port, its decoder and sequence numbers.

use std::io;
use std::time::{Duration, Instant};

use serialport::{ClearBuffer, SerialPort};
use sfa_proto::{
    capability, frame_type, unit_exp, DecodeError, ErrorCode, Frame, FrameDecoder, HelloReply,
    Message, SampleFrame, MAX_WIRE_LEN, PROTOCOL_VERSION,
};

use super::error::serial_error;
use super::{Clocking, SerialOptions, HELLO_RETRY};
use crate::error::{ConfigError, CoreError};
use crate::plant::device_flags;
use crate::runtime::sched;

/// Write all of `bytes`, retrying timeouts until `limit` has passed. Each attempt waits at most
/// the port's own timeout.
pub fn write_all_within(
    port: &mut dyn SerialPort,
    bytes: &[u8],
    limit: Duration,
) -> io::Result<()> {
    let deadline = Instant::now() + limit;
    let mut done = 0;
    while done < bytes.len() {
        match port.write(&bytes[done..]) {
            Ok(0) => return Err(io::ErrorKind::WriteZero.into()),
            Ok(n) => done += n,
            Err(e) if is_transient(&e) => {
                if Instant::now() >= deadline {
                    return Err(io::ErrorKind::TimedOut.into());
                }
            }
            Err(e) => return Err(e),
        }
    }
    Ok(())
}

pub(super) fn is_transient(e: &io::Error) -> bool {
    matches!(
        e.kind(),
        io::ErrorKind::TimedOut | io::ErrorKind::Interrupted | io::ErrorKind::WouldBlock
    )
}

/// True when the session `hello` answered is host-clocked (the device switched HOST_CLOCKED on).
pub fn is_host_clocked(hello: &HelloReply) -> bool {
    hello
        .caps
        .is_some_and(|c| c.enabled & capability::HOST_CLOCKED != 0)
}

/// The port with its decoder and sequence counter: used by the handshake, then by the thread.
pub(super) struct Link {
    pub(super) port: Box<dyn SerialPort>,
    pub(super) port_name: String,
    pub(super) decoder: FrameDecoder,
    pub(super) tx_seq: u8,
    pub(super) rx: [u8; 256],
}

impl Link {
    pub(super) fn new(port: Box<dyn SerialPort>, port_name: &str) -> Self {
        Self {
            port,
            port_name: port_name.to_string(),
            decoder: FrameDecoder::new(),
            tx_seq: 0,
            rx: [0; 256],
        }
    }

    /// Open the port by name, with the I/O thread's read timeout.
    pub(super) fn open(
        port_name: &str,
        baudrate: u32,
        options: &SerialOptions,
    ) -> Result<Self, CoreError> {
        let port = serialport::new(port_name, baudrate)
            .timeout(options.read_timeout())
            .open()
            .map_err(|e| serial_error(port_name, e.to_string()))?;
        Ok(Self::new(port, port_name))
    }

    /// Discard what either direction holds (bytes of an earlier session) and any partial
    /// frame in the decoder.
    pub(super) fn clear(&mut self) {
        let _ = self.port.clear(ClearBuffer::All);
        self.decoder.reset();
    }

    /// Encode and write `message` with the next sequence number; returns that number.
    pub(super) fn send(&mut self, message: Message, limit: Duration) -> io::Result<u8> {
        let seq = self.tx_seq;
        self.tx_seq = self.tx_seq.wrapping_add(1);
        let mut buf = [0u8; MAX_WIRE_LEN];
        let n = sfa_proto::encode(&Frame::new(seq, message), &mut buf)
            .map_err(|e| io::Error::new(io::ErrorKind::InvalidInput, e))?;
        write_all_within(self.port.as_mut(), &buf[..n], limit)?;
        Ok(seq)
    }

    /// One read (waiting at most the port timeout); every completed chunk goes to `on_result`
    /// with the host time (CLOCK_MONOTONIC, ns) the read returned.
    pub(super) fn receive(
        &mut self,
        mut on_result: impl FnMut(Result<Frame, DecodeError>, u64),
    ) -> io::Result<()> {
        let n = match self.port.read(&mut self.rx) {
            Ok(0) => {
                return Err(io::Error::new(
                    io::ErrorKind::UnexpectedEof,
                    "port closed (EOF)",
                ))
            }
            Ok(n) => n,
            Err(e) if is_transient(&e) => 0,
            Err(e) => return Err(e),
        };
        let rx_ns = sched::now_ns();
        for &b in &self.rx[..n] {
            if let Some(r) = self.decoder.push(b) {
                on_result(r, rx_ns);
            }
        }
        Ok(())
    }

    pub(super) fn io_error(&self, what: &str, e: io::Error) -> CoreError {
        serial_error(&self.port_name, format!("{what}: {e}"))
    }

    /// Send HELLO (retrying) until the reply comes; check version, channels and units, and
    /// the clocking `options` ask for. The caller clears the port first.
    ///
    /// Unless `options.clocking` is `Free`, the HELLO is extended: it asks for HOST_CLOCKED.
    /// A device of revision 0 refuses that with ERROR BAD_LENGTH for a HELLO; the host then
    /// falls back to plain HELLOs (revision 0, free-running) for the rest of this handshake.
    pub(super) fn handshake(
        &mut self,
        channels: usize,
        options: &SerialOptions,
    ) -> Result<HelloReply, CoreError> {
        let limit = options.hello_timeout();
        let t0 = Instant::now();
        let mut last_hello: Option<Instant> = None;
        let mut reply: Option<Result<HelloReply, CoreError>> = None;
        let mut extended = options.clocking != Clocking::Free;
        let mut refused_extended = false;
        while reply.is_none() {
            if t0.elapsed() > limit {
                return Err(CoreError::Timeout {
                    what: format!("the HELLO reply on {}", self.port_name),
                    timeout_ms: options.hello_timeout_ms,
                });
            }
            if last_hello.is_none_or(|t| t.elapsed() >= HELLO_RETRY) {
                let hello = if extended {
                    // Revision 2: bring-up's capabilities are asked for too; they change
                    // nothing unless the host uses them (SET_VALVE) or reads their flags.
                    Message::HelloExt {
                        caps_request: capability::HOST_CLOCKED
                            | capability::RESERVOIR_VALVE
                            | capability::HOME_SWITCH,
                    }
                } else {
                    Message::Hello
                };
                // a leading delimiter ends whatever partial frame the device was holding
                write_all_within(self.port.as_mut(), &[sfa_proto::DELIMITER], limit)
                    .map_err(|e| self.io_error("writing HELLO", e))?;
                self.send(hello, limit)
                    .map_err(|e| self.io_error("writing HELLO", e))?;
                last_hello = Some(Instant::now());
            }
            let name = self.port_name.clone();
            let mut fall_back = false;
            self.receive(|r, _| match r {
                Ok(Frame {
                    message: Message::HelloReply(h),
                    ..
                }) => reply = Some(Ok(h)),
                Ok(Frame {
                    message: Message::Error(e),
                    ..
                }) if extended
                    && e.code == ErrorCode::BadLength
                    && e.offending_type == frame_type::HELLO =>
                {
                    fall_back = true // a revision-0 device: it knows only the plain HELLO
                }
                Err(DecodeError::UnsupportedVersion { version, .. }) => {
                    reply = Some(Err(serial_error(
                        &name,
                        format!(
                            "device speaks protocol version {version}; this host speaks version {PROTOCOL_VERSION}"
                        ),
                    )))
                }
                _ => {} // samples of an earlier session, noise
            })
            .map_err(|e| self.io_error("waiting for the HELLO reply", e))?;
            if fall_back && reply.is_none() {
                extended = false;
                refused_extended = true;
                last_hello = None; // the plain HELLO at once
            }
        }
        let hello = reply.expect("loop exits with a reply")?;
        self.check_hello(&hello, channels)?;
        if options.clocking == Clocking::Host && !is_host_clocked(&hello) {
            let why = match hello.caps {
                _ if refused_extended => "it speaks protocol v2 revision 0 (it refused the \
                     extended HELLO) and can only free-run"
                    .to_string(),
                None => "it answered without a capability block".to_string(),
                Some(c) => format!(
                    "it does not advertise HOST_CLOCKED (capabilities {:#06x})",
                    c.supported
                ),
            };
            return Err(ConfigError::new(
                "clocking",
                format!(
                    "is \"host\" but the device on {} cannot be host-clocked: {why}; use \
                     \"auto\" or \"free\"",
                    self.port_name
                ),
            )
            .into());
        }
        Ok(hello)
    }

    pub(super) fn check_hello(&self, h: &HelloReply, channels: usize) -> Result<(), CoreError> {
        if usize::from(h.channels) != channels {
            return Err(serial_error(
                &self.port_name,
                format!(
                    "device reports {} channels but {channels} were configured",
                    h.channels
                ),
            ));
        }
        if !h.has_standard_units() {
            return Err(serial_error(
                &self.port_name,
                format!(
                    "device reports unit exponents time/pressure/volume/flow = {}/{}/{}/{}; \
                     protocol v{PROTOCOL_VERSION} requires {}/{}/{}/{}",
                    h.time_exp,
                    h.pressure_exp,
                    h.volume_exp,
                    h.flow_exp,
                    unit_exp::TIME,
                    unit_exp::PRESSURE,
                    unit_exp::VOLUME,
                    unit_exp::FLOW
                ),
            ));
        }
        if h.sample_rate_hz == 0 || h.flow_max_ul_s <= 0 {
            return Err(serial_error(
                &self.port_name,
                format!(
                    "device reports sample_rate_hz {} and flow_max_ul_s {}; both must be > 0",
                    h.sample_rate_hz, h.flow_max_ul_s
                ),
            ));
        }
        Ok(())
    }

    /// Set (and so arm) the device watchdog and wait for a SAMPLE acknowledging it; returns
    /// that sample and when it arrived (host ns). A device that still reports its watchdog
    /// tripped in that sample is refused.
    ///
    /// SET_WATCHDOG is re-sent every `HELLO_RETRY` until one is acknowledged: host-clocked, the
    /// device answers each command with exactly one SAMPLE, and a single corrupted answer (a
    /// noisy line; the soak corrupts every 10th device frame) must not fail the whole
    /// reconnect. Setting the same watchdog again changes nothing, and a SAMPLE acknowledging
    /// any of the sends confirms it (the device answers in order).
    pub(super) fn confirm_watchdog(
        &mut self,
        options: &SerialOptions,
    ) -> Result<(SampleFrame, u64), CoreError> {
        let limit = options.hello_timeout();
        let timeout_ms = options.watchdog_ms;
        let first_seq = self.tx_seq;
        let mut last_seq = first_seq;
        let mut last_sent: Option<Instant> = None;
        let t0 = Instant::now();
        let mut outcome: Option<Result<(SampleFrame, u64), CoreError>> = None;
        while outcome.is_none() {
            if t0.elapsed() > limit {
                return Err(CoreError::Timeout {
                    what: format!("a SAMPLE acknowledging SET_WATCHDOG on {}", self.port_name),
                    timeout_ms: options.hello_timeout_ms,
                });
            }
            if last_sent.is_none_or(|t| t.elapsed() >= HELLO_RETRY) {
                last_seq = self
                    .send(Message::SetWatchdog { timeout_ms }, limit)
                    .map_err(|e| self.io_error("writing SET_WATCHDOG", e))?;
                last_sent = Some(Instant::now());
            }
            // one of ours: from the first SET_WATCHDOG of this call to the last one sent
            let ours = |seq: u8| seq.wrapping_sub(first_seq) <= last_seq.wrapping_sub(first_seq);
            let name = self.port_name.clone();
            self.receive(|r, rx_ns| match r {
                Ok(Frame {
                    message: Message::Sample(s),
                    ..
                }) if ours(s.ack_seq) && outcome.is_none() => {
                    outcome = Some(if u32::from(s.flags) & device_flags::WATCHDOG != 0 {
                        Err(serial_error(
                            &name,
                            "device still reports its watchdog tripped after SET_WATCHDOG",
                        ))
                    } else {
                        Ok((s, rx_ns))
                    })
                }
                // a refusal of the value, not a frame of ours the line corrupted (re-sent)
                Ok(Frame {
                    message: Message::Error(e),
                    ..
                }) if ours(e.offending_seq)
                    && !matches!(e.code, ErrorCode::BadCrc | ErrorCode::BadFraming)
                    && outcome.is_none() =>
                {
                    outcome = Some(Err(serial_error(
                        &name,
                        format!("device refused SET_WATCHDOG {timeout_ms} ms: {:?}", e.code),
                    )))
                }
                _ => {}
            })
            .map_err(|e| self.io_error("waiting for the watchdog to be confirmed", e))?;
        }
        outcome.expect("loop exits with an outcome")
    }
}

/// Ask the device on `port` who it is, and nothing else: open the port (exclusively, so a
/// port some other program holds is refused as busy), send a plain HELLO (re-sent every
/// 100 ms) until a HELLO_REPLY comes or `timeout` passes, close the port. A HELLO arms
/// nothing and moves nothing (`docs/protocol.md` section 6); it does start the device's
/// SAMPLE stream, which it keeps sending to a closed port until its next HELLO.
pub fn probe(port: &str, baudrate: u32, timeout: Duration) -> Result<HelloReply, CoreError> {
    let options = SerialOptions {
        hello_timeout_ms: u64::try_from(timeout.as_millis()).unwrap_or(u64::MAX),
        ..SerialOptions::default()
    };
    let mut link = Link::open(port, baudrate, &options)?;
    link.clear();
    let t0 = Instant::now();
    let mut last_hello: Option<Instant> = None;
    let mut reply: Option<Result<HelloReply, CoreError>> = None;
    while reply.is_none() {
        if t0.elapsed() > timeout {
            return Err(CoreError::Timeout {
                what: format!("a HELLO reply on {port}"),
                timeout_ms: options.hello_timeout_ms,
            });
        }
        if last_hello.is_none_or(|t| t.elapsed() >= HELLO_RETRY) {
            write_all_within(link.port.as_mut(), &[sfa_proto::DELIMITER], timeout)
                .and_then(|()| link.send(Message::Hello, timeout).map(|_| ()))
                .map_err(|e| link.io_error("writing HELLO", e))?;
            last_hello = Some(Instant::now());
        }
        link.receive(|r, _| match r {
            Ok(Frame {
                message: Message::HelloReply(h),
                ..
            }) => reply = Some(Ok(h)),
            Err(DecodeError::UnsupportedVersion { version, .. }) => {
                reply = Some(Err(serial_error(
                    port,
                    format!("device speaks protocol version {version}, unknown to this host"),
                )))
            }
            _ => {}
        })
        .map_err(|e| link.io_error("waiting for the HELLO reply", e))?;
    }
    reply.expect("loop exits with a reply")
}
