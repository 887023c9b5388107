"""softforce: intrinsic force sensing and control for hydraulic soft robots.

Senses the contact force from pump volume and line pressure alone (no force sensor at the tip)
and closes a 250 Hz force loop in Rust, after Lindenroth et al., "Towards intrinsic force sensing
and control in parallel soft robots".

    import softforce as sf
    cfg = sf.ControllerConfig.see_paper()
    with sf.Controller(cfg, sf.SimPlant.see(seed=1)) as ctl:
        ctl.set_volume([3.0, 3.0, 3.0]); ctl.run_for(2.0)
        ctl.sim.clamp(); ctl.set_force([0.0, 0.0, 5.0]); ctl.run_for(5.0)
        tel = ctl.telemetry()
"""

from . import calibration, live, recording
from ._core import __version__
from .config import ControllerConfig
from .controller import Controller, SimEnvironment
from .errors import (
    ConfigError,
    ControllerError,
    RealtimeError,
    RecordingError,
    SensorError,
    SerialError,
    SoftforceError,
    StoppedError,
)
from .netft import NetFT
from .plant import SimPlant
from .serial import Emulator, SerialPlant, list_ports
from .signals import estop_on_signals
from .trajectory import Trajectory

__all__ = [
    "ConfigError",
    "Controller",
    "ControllerConfig",
    "ControllerError",
    "Emulator",
    "NetFT",
    "RealtimeError",
    "RecordingError",
    "SensorError",
    "SerialError",
    "SerialPlant",
    "SimEnvironment",
    "SimPlant",
    "SoftforceError",
    "StoppedError",
    "Trajectory",
    "__version__",
    "calibration",
    "estop_on_signals",
    "list_ports",
    "live",
    "recording",
]
