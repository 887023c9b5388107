"""User errors: the one rule (one line on stderr naming the option and the rule, exit status 2)
and the checks that run before any work starts: numbers, plant names, extras (the paths:
``outputs``)."""

from __future__ import annotations

import argparse
import importlib.util
from pathlib import Path
from typing import Any

ROBOT_CHANNELS = {"sfa": 1, "see": 3}  # the paper's robots, by their pumps

EXIT_OK = 0
EXIT_FAULTS = 1  # a fault latched (without --allow-faults), or the work could not be finished
EXIT_USAGE = 2  # a user error, before any work (argparse's convention)

SIM_PLANTS = {"sim-see": "see", "sim-sfa": "sfa"}


class UsageError(Exception):
    """A mistake in the command line: ``option`` and the rule it broke."""

    def __init__(self, option: str, rule: str) -> None:
        super().__init__(f"{option}: {rule}")
        self.option = option
        self.rule = rule


class Parser(argparse.ArgumentParser):
    """argparse, but a mistake is one line on stderr (no usage block), exit status 2, and an
    option is only ever its whole name: argparse's prefix matching would take ``--hold 3`` for
    ``--hold-s 3``, and a prefix that is whole today can mean another option tomorrow."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        kwargs.setdefault("allow_abbrev", False)
        super().__init__(*args, **kwargs)

    def error(self, message: str) -> None:  # type: ignore[override]
        self.exit(EXIT_USAGE, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def unknown_argument(parser: argparse.ArgumentParser, command: str, arg: str) -> str:
    """What to say of ``arg``, which ``command`` does not take: the command's own name and help
    (argparse's top level would say ``softforce --help``), and its closest option, if any."""
    import difflib

    (commands,) = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
    options = list(commands.choices[command]._option_string_actions)
    if not arg.startswith("-"):
        return (
            f"{arg!r}: softforce {command} takes no such argument (see softforce {command} --help)"
        )
    name = arg.split("=")[0]
    # a prefix names the options it could be (options are never abbreviated: Parser)
    close = [o for o in options if o.startswith(name)] or difflib.get_close_matches(
        name, options, n=1, cutoff=0.8
    )
    hint = f"; did you mean {' or '.join(sorted(close)[:3])}?" if close else ""
    return f"{arg}: not an option of softforce {command}{hint} (see softforce {command} --help)"


# ----------------------------------------------------------------- argparse types (numbers)


def seed(text: str) -> int:
    """A simulator noise seed: an integer in [0, 2^64)."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be an integer in [0, 2^64); got {text!r}") from None
    if not 0 <= value < 2**64:
        raise argparse.ArgumentTypeError(f"must be an integer in [0, 2^64); got {value}")
    return value


def fraction(text: str) -> float:
    """A variation fraction, by the simulator's own rule (``SimParams::drawn``)."""
    from ..errors import ConfigError
    from ..plant import SimPlant

    value = _float(text)
    try:
        SimPlant("sfa", seed=0, variation=value)  # the one place the rule is written
    except ConfigError as e:
        raise argparse.ArgumentTypeError(e.rule) from None
    return value


def seconds(text: str) -> float:
    """A finite duration > 0 (s)."""
    value = _float(text)
    if not value > 0.0:
        raise argparse.ArgumentTypeError(f"must be a number of seconds > 0; got {value:g}")
    return value


#: The longest force step the CLI holds (s): a step table keeps every record of its run in
#: memory, about 0.1 MB per simulated second of the SEE (`demo --hold-s 60`: 148 MB peak, 54
#: MB of it the process), so 300 s per step is about 0.5 GB for the demo's 16 steps.
#: `softforce demo --hold-s 1e9` used to run until the machine ran out of memory.
HOLD_MAX_S = 300.0


def hold_seconds(text: str) -> float:
    """How long a force step is held: a duration > 0 and at most ``HOLD_MAX_S`` (s)."""
    value = seconds(text)
    if value > HOLD_MAX_S:
        raise argparse.ArgumentTypeError(
            f"must be at most {HOLD_MAX_S:g} s (every record of the run is kept in memory); "
            f"got {value:g}"
        )
    return value


def count(at_least: int, at_most: int | None = None):
    """An integer >= ``at_least`` (and <= ``at_most`` when given)."""
    rule = (
        f"an integer >= {at_least}" if at_most is None else f"an integer in {at_least}..{at_most}"
    )

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be {rule}; got {text!r}") from None
        if value < at_least or (at_most is not None and value > at_most):
            raise argparse.ArgumentTypeError(f"must be {rule}; got {value}")
        return value

    return parse


def add_baudrate(p: argparse.ArgumentParser, help: str) -> None:
    """``--baudrate BAUD``: an integer >= 1, 115200 unless given; ``help`` says for what."""
    p.add_argument("--baudrate", type=count(1), default=115200, metavar="BAUD", help=help)


def _float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a number; got {text!r}") from None
    if value != value or value in (float("inf"), float("-inf")):
        raise argparse.ArgumentTypeError(f"must be a finite number; got {text}")
    return value


# ------------------------------------------------------------------------------ plant names


def port_number(text: str) -> int:
    """A UDP port for argparse: 0..65535 (0: any free one)."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a port number 0..65535; got {text!r}") from None
    if not 0 <= value <= 65535:
        raise argparse.ArgumentTypeError(f"must be a port number 0..65535; got {value}")
    return value


def plant(name: str, *, ports: bool) -> tuple[str | None, str | None]:
    """``(kind, port)`` for a ``--plant`` value: ("see", None) for sim-see, (None, path) for a
    serial port path that exists (where ``ports`` allows one)."""
    if name in SIM_PLANTS:
        return SIM_PLANTS[name], None
    hint = f" (did you mean sim-{name}?)" if name in ("see", "sfa") else ""
    if not ports:
        raise UsageError("--plant", f"must be sim-see or sim-sfa; got {name!r}{hint}")
    if name.startswith("python:"):  # the commands that take a model check it (python_model)
        raise UsageError("--plant", f"a Python model is not taken here; got {name!r}")
    if not Path(name).exists():
        raise UsageError(
            "--plant",
            f"{name!r} is not sim-see, sim-sfa, python:PATH.py:ClassName or an existing serial "
            f"port path{hint}",
        )
    return None, name


def python_model(name: str, seed: int, what: str, *, reference: bool = False) -> tuple[str, object]:
    """``(kind, spec)`` for ``--plant python:PATH.py:ClassName`` (``softforce.models``): the
    class loaded and one robot built with ``seed``, so a model that cannot be built, whose
    first ``read()`` is malformed or that lacks ``clamp()``, ``release()`` or
    ``set_load()`` (``what`` needs them) is refused before any work, and with ``reference``
    one whose ``read()`` gives no ``force_true_n`` (``what`` measures against it). ``kind`` is
    the paper's configuration for its actuators: "sfa" (1) or "see" (3)."""
    from ..errors import ConfigError
    from ..models import parse

    try:
        spec = parse(name)
        plant = spec.build(seed)
        plant.require(what)
    except ConfigError as e:
        field = getattr(e, "field", None)
        raise UsageError("--plant", e.rule if field in ("plant", "model") else str(e)) from None
    except Exception as e:  # the model's own constructor or read() raised
        raise UsageError("--plant", f"building {name} raised {type(e).__name__}: {e}") from None
    if reference and plant.axes == 0:
        raise UsageError(
            "--plant",
            f"{what} measures against the reference force sensor: {name}'s read() gives no "
            "force_true_n",
        )
    kinds = {n: robot for robot, n in ROBOT_CHANNELS.items()}
    if plant.channels not in kinds:
        raise UsageError(
            "--plant",
            f"{name} has {plant.channels} actuators; the paper's configurations are for 1 (the "
            "SFA) or 3 (the SEE)",
        )
    return kinds[plant.channels], spec


# ---------------------------------------------------------------------------------- extras


def extra(option: str, module: str, what: str, name: str) -> None:
    """``option`` needs ``module``, from the optional extra ``name``: importable now, or a
    user error saying how to install it (found without importing it)."""
    if importlib.util.find_spec(module) is None:
        raise UsageError(
            option, f'{what} needs {module}, an optional extra: pip install ".[{name}]"'
        )
