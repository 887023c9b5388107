"""How long a calibration takes, in one place: the robot time of ``calibrate``'s protocol,
computed stage by stage from its holds, and the wall time measured on the simulator. The
help text renders from here, the progress bar's total and ETA are these robot seconds, and
tests check that the README and docs/calibration.md quote these numbers and that the
simulator's clock agrees with the computation."""

from __future__ import annotations

import numpy as np

#: Wall seconds of ``softforce calibrate --plant sim-ROBOT --out c.toml`` (the default
#: protocol, 30 poses), measured with ``time``: (on an idle core, on a 2-core machine busy
#: with other work). The fits of stage 5 are most of it (the simulated protocol itself runs in
#: about 2 s).
SIM_WALL_S: dict[str, tuple[int, int]] = {"sfa": (5, 16), "see": (8, 29)}

# the protocol's holds (s), as ``calibrate`` and its procedures default them
SWEEP_APPROACH_S, SWEEP_SETTLE_S = 1.0, 30.0
FLOWS_ML_S = tuple(np.arange(1, 11) * 0.5)
FLOW_RANGE_ML, FLOW_SETTLE_S, FLOW_REST_S = (2.5, 4.5), 5.0, 0.5
STEP_APPROACH_S, STEP_SETTLE_S = 1.0, 3.0
LOAD_POSES = 7  # default_load_poses: 1.0 to 4.0 ml in 0.5 ml steps
COMPENSATION_POINTS, COMPENSATION_EXTRA_POSES = 16, 3  # and 0.5, 4.5 and 5 ml
CLAMP_LEVELS, CLAMP_APPROACH_S, CLAMP_SETTLE_S, CLAMP_PUSHES, CLAMP_HOLD_S = 3, 1.0, 20.0, 5, 2.0


def protocol_seconds(n: int, m: int, points: int = 30) -> dict[str, float]:
    """Robot seconds of each stage of ``calibrate`` (keys of ``stages.STAGES``) for n actuators
    and m axes with ``points`` sweep poses, when no load step is skipped for the pressure limit
    (a skipped step is 3 s shorter) and not counting the time a person takes at each prompt
    (on pumps the robot holds while they hang a load)."""
    loads = 3 if m == 1 else 6
    pose = 2 * (SWEEP_APPROACH_S + SWEEP_SETTLE_S)  # approached from below and from above
    span = FLOW_RANGE_ML[1] - FLOW_RANGE_ML[0]
    flows = sum(FLOW_SETTLE_S + 2 * (span / q + FLOW_REST_S) for q in FLOWS_ML_S) + FLOW_SETTLE_S
    step = STEP_APPROACH_S + 2 * STEP_SETTLE_S  # approach, unloaded, loaded
    hold = STEP_APPROACH_S + STEP_SETTLE_S
    both_sided = 2 * hold + STEP_SETTLE_S + 2 * hold  # unloaded twice, the load, loaded twice
    patterns = 1 + (n if n > 1 else 0)  # every actuator together, then each alone
    level = CLAMP_APPROACH_S + CLAMP_SETTLE_S + patterns * CLAMP_PUSHES * CLAMP_HOLD_S
    return {
        "sweep": points * pose,
        "flow_runs": float(flows),
        "load_steps": LOAD_POSES * loads * step,
        "compensation_sweep": COMPENSATION_POINTS * pose,
        "compensation_steps": (LOAD_POSES + COMPENSATION_EXTRA_POSES) * loads * both_sided,
        "clamped_pushes": CLAMP_LEVELS * level,
    }


def robot_seconds(robot: str, points: int = 30) -> float:
    """The whole protocol's robot seconds on the paper's SFA ("sfa") or SEE ("see")."""
    n, m = (1, 1) if robot == "sfa" else (3, 3)
    return sum(protocol_seconds(n, m, points).values())


def robot_minutes(robot: str) -> int:
    return round(robot_seconds(robot) / 60)


def help_text() -> str:
    """The durations sentence of ``softforce calibrate --help``."""
    sfa, see = SIM_WALL_S["sfa"], SIM_WALL_S["see"]
    return (
        f"On pumps the protocol is {robot_minutes('sfa')} minutes of robot time (SEE "
        f"{robot_minutes('see')}), plus the time a person takes to hang each load; simulated "
        f"it takes {sfa[0]}-{sfa[1]} s of wall time (SEE {see[0]}-{see[1]} s)."
    )
