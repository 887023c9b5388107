//! Who answered a reconnect (protocol v3, `docs/protocol.md` section 7 identity block): the
//! board `open` found, in the same boot or rebooted, or another board. Pure functions.

use sfa_proto::{HelloReply, SERIAL_NUMBER_LEN};

use super::limits::check_same_device;
use crate::error::{ConfigError, CoreError};

use super::error::serial_error;

/// A serial number as text: its 12 bytes in wire order, 24 upper-case hex digits.
pub fn serial_hex(serial: &[u8; SERIAL_NUMBER_LEN]) -> String {
    serial.iter().map(|b| format!("{b:02X}")).collect()
}

/// A serial number from 24 hex digits (either case; `:`/`-`/space separators allowed).
/// `field` names the option in the error.
pub fn parse_serial_hex(text: &str, field: &str) -> Result<[u8; SERIAL_NUMBER_LEN], ConfigError> {
    let digits: String = text
        .chars()
        .filter(|c| !matches!(c, ':' | '-' | ' '))
        .collect();
    let rule = || {
        ConfigError::new(
            field,
            format!(
                "must be {} hex digits (a 96-bit serial number); got {text:?}",
                2 * SERIAL_NUMBER_LEN
            ),
        )
    };
    if digits.len() != 2 * SERIAL_NUMBER_LEN || !digits.chars().all(|c| c.is_ascii_hexdigit()) {
        return Err(rule());
    }
    let mut out = [0u8; SERIAL_NUMBER_LEN];
    for (i, byte) in out.iter_mut().enumerate() {
        *byte = u8::from_str_radix(&digits[2 * i..2 * i + 2], 16).map_err(|_| rule())?;
    }
    Ok(out)
}

/// The device's identity for a message: "serial …, boot ID …" or that it has none.
pub fn identity_text(hello: &HelloReply) -> String {
    match hello.identity {
        Some(id) => format!(
            "serial {}, boot ID {:#010x}",
            serial_hex(&id.serial),
            id.boot_id
        ),
        None => format!("no identity (protocol version {})", hello.protocol_version),
    }
}

/// What a reconnect found, when it found the session's board.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Rejoin {
    /// Same serial, same boot ID: the device kept its state (its volume counters too).
    SameBoot,
    /// The device restarted since the session's handshake: its volume counters restarted at
    /// 0 at wherever the plungers were. The boot IDs are None for a version-2 device, which
    /// cannot tell (every reconnect to it is this).
    Rebooted {
        was_boot_id: Option<u32>,
        now_boot_id: Option<u32>,
    },
}

impl Rejoin {
    /// Why the volumes are untrusted after this rejoin (None for `SameBoot`).
    pub fn untrusted_reason(&self) -> Option<String> {
        match *self {
            Rejoin::SameBoot => None,
            Rejoin::Rebooted {
                was_boot_id: Some(was),
                now_boot_id: Some(now),
            } => Some(format!(
                "the device rebooted while the link was down (boot ID {was:#010x} -> \
                 {now:#010x}): its volume counters restarted at 0"
            )),
            Rejoin::Rebooted { .. } => Some(
                "a protocol version-2 device has no boot ID, so every reconnect counts as a \
                 reboot: its volume counters may have restarted at 0"
                    .to_string(),
            ),
        }
    }
}

/// Judge the device that answered a reconnect against the session's (`session`: the HELLO of
/// `open`, with the boot ID of the last reboot the host accepted). Err when it is not provably
/// the same board: another serial number (naming both), another protocol version, or other
/// limits; the caller keeps the fault latched and does not arm it.
///
/// Invariants:
/// - a reconnect resumes the session only when the device proves it is the same boot of the
///   same board: same serial number and same boot ID as the session has;
/// - a different serial number (or a device whose protocol version changed, so that it cannot
///   prove it is the same board) is refused before the watchdog is armed, so its pumps stay
///   unarmed and never move for this host;
/// - a version-2 device has no identity: every reconnect to it counts as a reboot, since it
///   cannot say whether its volume counters restarted.
pub fn judge_rejoin(
    session: &HelloReply,
    now: &HelloReply,
    port: &str,
) -> Result<Rejoin, CoreError> {
    if session.protocol_version != now.protocol_version {
        return Err(serial_error(
            port,
            format!(
                "the device now speaks protocol version {} but version {} at open: it cannot \
                 prove it is the same board (firmware changed?); refused, open a new SerialPlant",
                now.protocol_version, session.protocol_version
            ),
        ));
    }
    let rejoin = match (session.identity, now.identity) {
        (Some(was), Some(is)) if was.serial != is.serial => {
            return Err(serial_error(
                port,
                format!(
                    "another board answered: serial {} but the session's board is serial {} \
                     (ports swapped, or another board plugged in); refused, the fault stays",
                    serial_hex(&is.serial),
                    serial_hex(&was.serial)
                ),
            ));
        }
        (Some(was), Some(is)) if was.boot_id == is.boot_id => Rejoin::SameBoot,
        (was, is) => Rejoin::Rebooted {
            was_boot_id: was.map(|w| w.boot_id),
            now_boot_id: is.map(|i| i.boot_id),
        },
    };
    check_same_device(session, now, port)?;
    Ok(rejoin)
}
