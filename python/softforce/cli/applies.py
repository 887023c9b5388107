"""Which options apply where, in one table: an option typed where it does nothing (``--channels``
on a simulated robot, ``--hold-s`` on an experiment without steps) is a user error naming it,
not silently ignored. Only what was typed is checked, so a default never trips a rule."""

from __future__ import annotations

import argparse
from collections.abc import Callable
from pathlib import Path

from ..models import is_model
from .checks import SIM_PLANTS, UsageError

STEP_EXPERIMENTS = ("sfa-steps", "see-steps")
ORDERED = ("repeatability", "quasi-static")  # their --seed also orders the visits or poses

Rule = tuple[Callable[[argparse.Namespace], bool], str]


def _serial(args: argparse.Namespace) -> bool:
    plant = getattr(args, "plant", None)
    return plant not in (None, *SIM_PLANTS) and not is_model(plant)


def _builtin(args: argparse.Namespace) -> bool:
    return not is_model(getattr(args, "plant", None))


def _sim(args: argparse.Namespace) -> bool:
    return not _serial(args)


def _steps(args: argparse.Namespace) -> bool:
    return args.name in STEP_EXPERIMENTS


SERIAL: Rule = (_serial, "applies to a serial --plant (a port path), not to the simulated robot")
SIM: Rule = (_sim, "applies to the simulated robot, not to a port")
BUILTIN: Rule = (_builtin, "applies to the built-in simulator, not to a Python model")
NETFT: Rule = (_serial, "needs a serial --plant (the simulator has its own sensor)")
STEPS: Rule = (_steps, "applies to the step experiments (sfa-steps, see-steps)")
POINTS: Rule = (
    lambda a: a.name in ORDERED,
    "applies to repeatability (visits) and quasi-static (poses)",
)

RECORD: Rule = (lambda a: bool(a.record), "applies with --record (how its file is written)")
WITH_NETFT: Rule = (lambda a: a.netft is not None, "applies with --netft (the box it reads)")
EMULATED_NETFT: Rule = (
    lambda a: a.netft is not None,
    "applies with --netft (the emulated box it configures)",
)
_NETFT_BOX = {
    f"netft_{name}": [EMULATED_NETFT]
    for name in (
        "http_port",
        "host",
        "counts_per_force",
        "counts_per_torque",
        "force_unit",
        "torque_unit",
    )
}
_RECORDED = {"record_encoding": [RECORD], "record_compression": [RECORD]}


def _compensated(source: str) -> Rule:
    """--estimator compensated needs the tables of ``source`` (the --calibration file, or the
    sweep's --calibrate): with none, it would run the paper's estimator under another name."""
    dest = source.removeprefix("--").replace("-", "_")
    return (
        lambda a: a.estimator != "compensated" or bool(getattr(a, dest)),
        f"compensated takes its P(V), force and hysteresis tables from {source}: give it "
        "(without, it would run the paper's estimator)",
    )


_PORT = {
    "baudrate": [SERIAL],
    "channels": [SERIAL],
    "netft": [NETFT],
    "netft_http_port": [NETFT, WITH_NETFT],
    "link_timeout_periods": [SERIAL],
    "variation": [SIM, BUILTIN],
}

# command -> option (its dest) -> the rules it must meet, each (where it applies, what to say)
RULES: dict[str, dict[str, list[Rule]]] = {
    "calibrate": {**_PORT, **_RECORDED},
    "demo": {"estimator": [_compensated("--calibration")], **_RECORDED},
    "sweep": {"estimator": [_compensated("--calibrate")]},
    "experiment": {
        **_PORT,
        **_RECORDED,
        "estimator": [_compensated("--calibration")],
        "seed": [
            (
                lambda a: _sim(a) or a.name in ORDERED,
                "applies to the simulated robot (and to the order of repeatability's visits "
                "and quasi-static's poses); a port is the robot itself",
            )
        ],
        "repeats": [STEPS, (_sim, "draws simulated robots; a port is one robot")],
        "allow_faults": [
            (_sim, "applies to simulated robots: on real pumps every fault is a person's to clear")
        ],
        "csv": [STEPS],
        "hold_s": [STEPS],
        "points": [POINTS],
    },
    "emulate": {
        **_NETFT_BOX,
        "serial": [
            (
                lambda a: a.protocol_version >= 3,
                "a board's serial number is in protocol v3's HELLO; v2 has none",
            )
        ],
    },
    "ports": {
        "baudrate": [(lambda a: a.probe, "applies with --probe (listing opens no port)")],
        "timeout_s": [(lambda a: a.probe, "applies with --probe (listing opens no port)")],
    },
}

_UNSET = object()


def typed(parser: argparse.ArgumentParser, argv: list[str] | None) -> set[str]:
    """The dests of the options typed in ``argv``: ``argv`` parsed again by ``parser`` (a fresh
    one, modified here) with every option's default replaced by a marker. ``argv`` has parsed
    once already, so this cannot fail."""
    accumulating: set[str] = set()
    _mark_defaults(parser, accumulating)
    return {
        k
        for k, v in vars(parser.parse_args(argv)).items()
        if v is not _UNSET and not (v is None and k in accumulating)
    }


# actions that add to their default (append, count): marked None, which they start from
_ACCUMULATING = (argparse._AppendAction, argparse._CountAction, argparse._ExtendAction)


def _mark_defaults(parser: argparse.ArgumentParser, accumulating: set[str]) -> None:
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for sub in action.choices.values():
                _mark_defaults(sub, accumulating)
        elif action.option_strings and action.default is not argparse.SUPPRESS:
            if isinstance(action, _ACCUMULATING):
                action.default = None
                accumulating.add(action.dest)
            else:
                action.default = _UNSET


def check(args: argparse.Namespace, given: set[str]) -> None:
    """Refuse the first typed option that does not apply (UsageError naming it). A --plant that
    is neither a simulated robot nor a path is left to the command to refuse, so that it is
    not taken for a port here."""
    name = getattr(args, "plant", None)
    if name is not None and name not in SIM_PLANTS and not (Path(name).exists() or is_model(name)):
        return
    for dest, options in RULES.get(args.command, {}).items():
        if dest not in given:
            continue
        for applies, rule in options:
            if not applies(args):
                raise UsageError("--" + dest.replace("_", "-"), rule)
