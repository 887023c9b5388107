"""Calibration: fit K_V, P_0, D_V, a and H from what the robot itself measures
(paper, Sec. II-III)."""

# Units: pressure kPa, volume ml, flow ml/s, force N, time s. n actuators, m Cartesian force axes.

# Two layers. **Fits**, pure functions of numpy arrays: ``fit_stiffness``, ``fit_damping``,
# ``fit_transmission``, ``fit_mapping`` and ``h_from_geometry``. Each returns a small dataclass
# with the estimate, its residuals and the fit quality (``rms_*``, ``r2``, ``samples``).
# Degenerate data (too few samples, all volumes equal, rank-deficient) raises ``ConfigError``
# naming the argument and the rule it broke. The procedures: see ``calibrate``.
from .fits import (
    CompensationFit,
    DampingFit,
    FlowRun,
    ForceFit,
    LoadSteps,
    MappingFit,
    StiffnessFit,
    TransmissionFit,
    fit_compensation,
    fit_damping,
    fit_force,
    fit_mapping,
    fit_stiffness,
    fit_transmission,
    h_from_geometry,
)
from .model import Calibration
from .procedures import (
    CalibrationWarning,
    Progress,
    VolumeSweep,
    calibrate,
    default_load_poses,
    default_loads,
    flow_runs,
    load_steps,
    make_fits,
    partial_calibration,
    volume_sweep,
)
from .stages import STAGES, StageFolder, Stages, stage_identity

__all__ = [
    "Calibration",
    "CalibrationWarning",
    "CompensationFit",
    "DampingFit",
    "FlowRun",
    "ForceFit",
    "LoadSteps",
    "MappingFit",
    "STAGES",
    "StageFolder",
    "Stages",
    "Progress",
    "StiffnessFit",
    "TransmissionFit",
    "VolumeSweep",
    "calibrate",
    "default_load_poses",
    "default_loads",
    "fit_compensation",
    "fit_damping",
    "fit_force",
    "fit_mapping",
    "fit_stiffness",
    "fit_transmission",
    "flow_runs",
    "h_from_geometry",
    "load_steps",
    "make_fits",
    "partial_calibration",
    "stage_identity",
    "volume_sweep",
]
