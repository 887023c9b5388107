"""Bring-up: from "plugged in" to "ready to calibrate" on real pumps (docs/bringup.md)."""

# One module per job: ``procedures`` (the four and ``run_procedures``), ``reports`` (what they
# report), ``fits`` (the air law behind the priming estimate), ``device`` (the protocol's
# capability and status bits, the drive) and ``tare_file`` (the ``[tare]`` section of the
# calibration TOML).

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
