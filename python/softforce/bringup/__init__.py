"""Bring-up: from "plugged in" to "ready to calibrate" on real pumps (docs/bringup.md).

Four procedures on an open ``SerialPlant``, before a ``Controller`` takes it: ``home`` (define
each pump's zero volume), ``prime`` (flush the entrapped air out, and estimate how much is
left), ``tare`` (each transducer's zero offset, stored in the calibration) and ``refill`` (top
the syringes up from the reservoir); ``run_procedures`` runs them in order. The pumps move
through ``SerialPlant.drive`` (Rust, ``sfa_core`` ``plant/serial/bringup.rs``): the device's own
rate, off the control loop, since homing must go below the counter's ``volume_min`` and the tare
must see the raw reading.

Every procedure is safe in the same way: any fault (a device fault flag, the link lost, a
device that refuses a command, a timeout) ends it with the pumps stopped (zero flow, then STOP)
and a report saying what was done and why it stopped; none raises for a fault. Ctrl-C inside a
procedure stops the pumps the same way and raises ``BringupInterrupted`` (a
``KeyboardInterrupt``) carrying the partial report. Each takes ``progress`` (a callback given
one line per step, as calibration's) and, where a person must act, ``confirm`` (a callback
given the instruction, returning True to go on).

One module per job: ``procedures`` (the four and ``run_procedures``), ``reports`` (what they
report), ``fits`` (the air law behind the priming estimate), ``device`` (the protocol's
capability and status bits, the drive) and ``tare_file`` (the ``[tare]`` section of the
calibration TOML).
"""

from ._helpers import Progress
from .device import AT_HOME, HOME_SWITCH, HOST_CLOCKED, RESERVOIR_VALVE, VALVE_OPEN, enabled
from .fits import ATMOSPHERIC_KPA, air_from_compliance, fit_washout, line_compliance
from .procedures import (
    MANUAL_HOME,
    MANUAL_REFILL,
    MANUAL_TARE,
    STEPS,
    Confirm,
    home,
    prime,
    refill,
    run_procedures,
    tare,
)
from .reports import (
    BringupInterrupted,
    HomeReport,
    PrimeCycle,
    PrimeReport,
    RefillReport,
    TareReport,
)
from .tare_file import read_tare, save_tare

__all__ = [
    "ATMOSPHERIC_KPA",
    "AT_HOME",
    "BringupInterrupted",
    "Confirm",
    "HOME_SWITCH",
    "HOST_CLOCKED",
    "HomeReport",
    "MANUAL_HOME",
    "MANUAL_REFILL",
    "MANUAL_TARE",
    "PrimeCycle",
    "PrimeReport",
    "Progress",
    "RESERVOIR_VALVE",
    "RefillReport",
    "STEPS",
    "TareReport",
    "VALVE_OPEN",
    "air_from_compliance",
    "enabled",
    "fit_washout",
    "home",
    "line_compliance",
    "prime",
    "read_tare",
    "refill",
    "run_procedures",
    "save_tare",
    "tare",
]
