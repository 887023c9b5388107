"""The device side of bring-up: the protocol's capability and status bits, and the drive
(``SerialPlant.drive``) as arrays, ending in ``BringupInterrupted`` on Ctrl-C."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from .. import _core
from ..serial import SerialPlant
from .reports import interrupted

# The bits are sfa_proto's (``capability``, ``device_flags``; docs/protocol.md sections 6 and 7,
# revision 2), read from ``softforce._core`` (``CAPABILITY_BITS``, ``DEVICE_FLAG_BITS``).
_CAPABILITY = dict(_core.CAPABILITY_BITS)
_DEVICE_FLAGS = dict(_core.DEVICE_FLAG_BITS)
# Capability bits (docs/protocol.md section 6).
HOST_CLOCKED = _CAPABILITY["HOST_CLOCKED"]
RESERVOIR_VALVE = _CAPABILITY["RESERVOIR_VALVE"]
HOME_SWITCH = _CAPABILITY["HOME_SWITCH"]
# Status flags in SAMPLE (section 7), revision 2.
AT_HOME = _DEVICE_FLAGS["AT_HOME"]
VALVE_OPEN = _DEVICE_FLAGS["VALVE_OPEN"]


def enabled(plant: SerialPlant, capability: int) -> bool:
    """True when the device enabled ``capability`` for this session."""
    return bool(plant.capabilities()[1] & capability)


@dataclass
class DriveRun:
    """A drive's samples as arrays (k samples x n channels) and how it ended."""

    time_s: np.ndarray
    pressure_kpa: np.ndarray
    volume_ml: np.ndarray
    flags: np.ndarray
    end: str
    reason: str

    @property
    def ok(self) -> bool:
        return self.end == "done"

    @classmethod
    def failed(cls, end: str, reason: str) -> DriveRun:
        """A run that ended before it moved (a refused device step, the time already up)."""
        empty = np.zeros((0, 0))
        return cls(np.zeros(0), empty, empty, np.zeros(0, dtype=np.int64), end, reason)


def drive(
    plant: SerialPlant,
    flow_ml_s: Any,
    until: str,
    timeout_s: float,
    volume_ml: Any = None,
    report: Any = None,
) -> DriveRun:
    """``plant.drive`` with one flow (and target volume) for every channel, or one each; Ctrl-C
    becomes ``BringupInterrupted(report)`` when a ``report`` is given.

    The pumps move through ``SerialPlant.drive`` (Rust, ``sfa_core``
    ``plant/serial/bringup.rs``): the device's own rate, off the control loop, since homing must
    go below the counter's ``volume_min`` and the tare must see the raw reading."""
    n = plant.channels
    flows = np.broadcast_to(np.asarray(flow_ml_s, dtype=float), (n,))
    vol = None if volume_ml is None else np.broadcast_to(np.asarray(volume_ml, float), (n,))
    try:
        r = plant.drive(flows.tolist(), until, timeout_s, None if vol is None else vol.tolist())
    except KeyboardInterrupt as stop:  # the drive stopped the pumps before it raised
        if report is None:
            raise
        raise interrupted(report, stop) from stop
    return DriveRun(
        np.asarray(r["time_s"]),
        np.asarray(r["pressure_kpa"]).reshape(-1, n),
        np.asarray(r["volume_ml"]).reshape(-1, n),
        np.asarray(r["device_flags"], dtype=np.int64),
        r["end"],
        r["reason"],
    )


def latest_volume(plant: SerialPlant) -> np.ndarray:
    """The counters now: a 0.1 s rest, its last sample."""
    run = drive(plant, 0.0, "elapsed", 0.1)
    return run.volume_ml[-1] if len(run.volume_ml) else np.full(plant.channels, np.nan)


def device_step(report: Any, what: str, call: Callable[[], None]) -> bool:
    """A device command (ZERO, SET_VALVE): False with the reason in the report if refused."""
    try:
        call()
    except Exception as e:  # SerialError / ConfigError: the device or the link said no
        report.ok, report.reason = False, f"{what} failed: {e}"
        return False
    return True
