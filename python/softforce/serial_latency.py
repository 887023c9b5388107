"""USB-serial latency settings of a port, and whether they cost the control loop a period."""

# This module only reads; it never changes a setting.

from __future__ import annotations

import fcntl
import os
import struct
from dataclasses import dataclass

# <asm-generic/ioctls.h> and <linux/tty_flags.h>
TIOCGSERIAL = 0x541E
ASYNC_LOW_LATENCY = 1 << 13
# struct serial_struct: type, line, port, irq, flags (int each), ... (72 bytes on x86_64)
SERIAL_STRUCT_LEN = 72
SERIAL_FLAGS_OFFSET = 16
# Unix98 pty slaves (/dev/pts/N) have device majors 136..143 (Documentation/admin-guide/devices)
PTY_SLAVE_MAJORS = range(136, 144)


@dataclass(frozen=True)
class PortLatency:
    """What `port_latency` found for one port."""

    port: str
    # "pty", "usb-serial" (a latency_timer in sysfs), "serial" (a tty without one), "unknown"
    kind: str
    latency_timer_ms: int | None
    low_latency: bool | None  # ASYNC_LOW_LATENCY; None where TIOCGSERIAL does not apply
    period_ms: float
    warnings: tuple[str, ...] = ()

    def line(self) -> str:
        """One line for `softforce ports` and diagnostics."""
        if self.kind == "pty":
            text = "pty: latency_timer and ASYNC_LOW_LATENCY do not apply"
        else:
            timer = "n/a" if self.latency_timer_ms is None else f"{self.latency_timer_ms} ms"
            low = {None: "n/a", True: "on", False: "off"}[self.low_latency]
            text = f"latency_timer {timer}, ASYNC_LOW_LATENCY {low}"
        return text + "".join(f"; WARNING: {w}" for w in self.warnings)


def is_pty(path: str) -> bool:
    """True for a Unix98 pseudo-terminal slave (by its device number, not its name)."""
    try:
        st = os.stat(path)
    except OSError:
        return False
    return bool(st.st_rdev) and os.major(st.st_rdev) in PTY_SLAVE_MAJORS


def read_latency_timer_ms(tty_name: str, sysfs: str = "/sys") -> int | None:
    """The FTDI-style latency timer of `tty_name` (e.g. "ttyUSB0") in ms, None if the driver
    has none. A file that does not hold a whole number raises ValueError naming it."""
    path = os.path.join(sysfs, "bus", "usb-serial", "devices", tty_name, "latency_timer")
    try:
        with open(path) as f:
            text = f.read().strip()
    except FileNotFoundError:
        return None
    try:
        return int(text)
    except ValueError:
        raise ValueError(
            f"{path}: latency_timer must be a whole number of ms, got {text!r}"
        ) from None


def read_low_latency(path: str) -> bool | None:
    """ASYNC_LOW_LATENCY of the tty at `path` via TIOCGSERIAL; None where the ioctl does not
    apply (a pty, a file, a driver without it) or the port cannot be opened."""
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NOCTTY | os.O_NONBLOCK)
    except OSError:
        return None
    try:
        buf = fcntl.ioctl(fd, TIOCGSERIAL, bytes(SERIAL_STRUCT_LEN))
    except OSError:  # ENOTTY on a pty or a file, EINVAL on a driver without it
        return None
    finally:
        os.close(fd)
    (flags,) = struct.unpack_from("<i", buf, SERIAL_FLAGS_OFFSET)
    return bool(flags & ASYNC_LOW_LATENCY)


def decide(
    port: str, latency_timer_ms: int | None, low_latency: bool | None, period_ms: float
) -> tuple[str, ...]:
    """The warnings for these settings at a loop period of `period_ms`: a latency timer of a
    period or more holds a SAMPLE in the adapter for that long."""
    if latency_timer_ms is None or latency_timer_ms < period_ms:
        return ()
    name = os.path.basename(os.path.realpath(port))
    low = "" if low_latency is None else f", ASYNC_LOW_LATENCY {'on' if low_latency else 'off'}"
    return (
        f"{port}: latency_timer {latency_timer_ms} ms >= the loop period {period_ms:g} ms"
        f"{low}: a sample can wait a whole period in the adapter (stale ticks); set it to 1 ms: "
        f"echo 1 > /sys/bus/usb-serial/devices/{name}/latency_timer, or "
        f"setserial {port} low_latency",
    )


def port_latency(port: str, rate_hz: float = 250.0, *, sysfs: str = "/sys") -> PortLatency:
    """The latency settings of `port` and the warnings they earn at `rate_hz`.

    A USB-serial adapter does not hand received bytes to the host as they come. An FTDI chip
    holds them until its buffer fills or its *latency timer* expires (16 ms by default, sysfs
    ``/sys/bus/usb-serial/devices/<tty>/latency_timer``); the kernel's ``ASYNC_LOW_LATENCY``
    flag (``TIOCGSERIAL`` / ``TIOCSSERIAL``, ``setserial <port> low_latency``) asks the driver
    for the lowest it has (the ftdi_sio driver then sets the timer to 1 ms). A latency timer of
    a whole loop period or more means a SAMPLE can sit in the adapter for a period: every such
    tick is stale.

    On a pseudo-terminal (the emulator's ports) neither applies: there is no adapter, and the
    report says so."""
    if not rate_hz > 0:
        raise ValueError(f"rate_hz must be > 0, got {rate_hz!r}")
    period_ms = 1000.0 / rate_hz
    real = os.path.realpath(port)
    if is_pty(real):
        return PortLatency(port, "pty", None, None, period_ms)
    timer = read_latency_timer_ms(os.path.basename(real), sysfs)
    low = read_low_latency(real)
    if timer is not None:
        kind = "usb-serial"
    elif low is not None:
        kind = "serial"
    else:
        kind = "unknown"
    return PortLatency(port, kind, timer, low, period_ms, decide(port, timer, low, period_ms))
