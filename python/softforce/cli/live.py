"""``--live [PORT]`` on the commands that drive a robot (demo, experiment, calibrate): the port
tried before any work, a live view (``Controller.serve_live``) started on each controller on
that port, and the URL to open printed once."""

from __future__ import annotations

import argparse
import errno
import socket
from typing import Any

from ..errors import ConfigError
from ..live import DEFAULT_PORT
from .checks import UsageError

HOST = "127.0.0.1"
HELP = (
    f"serve the run live to Foxglove on ws://{HOST}:PORT (default {DEFAULT_PORT}): force, "
    "demand and true force, pressure, volume, flow, mode and faults at 50 Hz of wall time; "
    "open it in Foxglove with docs/foxglove-layout.json (see docs/live.md)"
)


def port(text: str) -> int:
    """A TCP port: an integer in [1, 65535]."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a port in [1, 65535]; got {text!r}") from None
    if not 1 <= value <= 65535:
        raise argparse.ArgumentTypeError(f"must be a port in [1, 65535]; got {value}")
    return value


def add_option(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--live", metavar="PORT", nargs="?", const=DEFAULT_PORT, type=port, default=None, help=HELP
    )


def check(value: int | None) -> int | None:
    """The --live port, or None; tried by binding it (as the server will, address reuse on)
    before any work, so a port in use is a usage error naming --live rather than a failure
    after the robot has started."""
    if value is None:
        return None
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind((HOST, value))
        except OSError as e:
            if e.errno == errno.EADDRINUSE:
                raise UsageError(
                    "--live", f"port {value} on {HOST} is already in use; pick another port"
                ) from None
            raise UsageError("--live", f"cannot listen on {HOST}:{value}: {e.strerror}") from None
    return value


def start(ctl: Any, args: Any, say: Any = print) -> Any:
    """Serve ``ctl`` live on ``args.live`` (None: no live view); the URL is said once per
    command. The view stops with the controller."""
    value = getattr(args, "live", None)
    if value is None:
        return None
    try:
        view = ctl.serve_live(port=value, host=HOST)
    except ConfigError as e:  # taken by another program since check(): still the option's
        raise UsageError("--live", e.rule) from None
    if not getattr(args, "_live_said", False):
        say(f"live view: open {view.url} in Foxglove (layout: docs/foxglove-layout.json)")
        args._live_said = True
    return view
