"""The live view: the running loop in Foxglove, over the Foxglove SDK's WebSocket server."""

from __future__ import annotations

from typing import Any

DEFAULT_PORT = 8765
DEFAULT_RATE_HZ = 50.0
# Topics, JSON with a JSON Schema each (fields in their units, from the core's one field table);
# every message carries the loop's ``tick`` and ``t_s``, and its log time is the wall clock:
#
# - ``/force``: ``force_n`` (estimate), ``force_setpoint_n`` (demand), ``force_true_n``
#   (the simulator's true force; NaN, sent as null, on hardware), per Cartesian axis, N;
# - ``/actuators``: ``pressure_kpa``, ``volume_ml``, ``flow_ml_s``, ``flow_cmd_ml_s`` per
#   actuator;
# - ``/mode``, ``/fault``: ``tick``, ``t_s``, ``code``, ``name``, on change (and once more to
#   each client that subscribes).
TOPICS = ("/force", "/actuators", "/mode", "/fault")


class LiveView:
    """A live view being served, from ``Controller.serve_live``. A context manager: leaving the
    block stops it. ``stop()`` closes the server and its clients' connections and joins its
    thread; it is idempotent, and the controller's ``stop()`` does it too.

    ``Controller.serve_live(port=8765)`` (or ``--live`` on the CLI) starts a WebSocket server
    (``foxglove.websocket.v1``) on the Rust thread ``sfa-live``, fed by the loop itself through
    a slot it overwrites each tick: the view never slows the loop, and takes nothing from a
    recording or from ``telemetry()``. Open ``ws://127.0.0.1:8765`` in Foxglove (Open
    connection, Foxglove WebSocket) and import ``docs/foxglove-layout.json`` for the plots.

    At most ``rate_hz`` records a second of wall time are published, each newer than the last.
    On the real-time clock that is about every ``loop rate / rate_hz``-th tick. The virtual
    clock runs far faster than real time: the view shows the newest record at each wall-clock
    period, and most ticks are never shown (a recording is the lossless path). A fault latches,
    so ``/fault`` always shows it; a mode held for less than one period may not appear on
    ``/mode``."""

    def __init__(self, core: Any) -> None:
        self._core = core

    @property
    def port(self) -> int:
        """The port it listens on (the one picked when asked for 0)."""
        return int(self._core.port)

    @property
    def host(self) -> str:
        return str(self._core.host)

    @property
    def url(self) -> str:
        """What to open in Foxglove: ``ws://host:port``."""
        return str(self._core.url)

    @property
    def rate_hz(self) -> float:
        return float(self._core.rate_hz)

    @property
    def finished(self) -> bool:
        """The server has ended (stopped, or the controller stopped)."""
        return bool(self._core.finished)

    def stats(self) -> dict[str, Any]:
        """records (published on /force and /actuators each), events (/mode and /fault
        messages), idle_periods (no newer record at a period), torn_reads (a read torn by the
        loop's write on every retry), clients (connected now)."""
        return dict(self._core.stats())

    def stop(self) -> dict[str, Any]:
        """Close the server and join its thread; returns the final counters."""
        return dict(self._core.stop())

    def __enter__(self) -> LiveView:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def __repr__(self) -> str:
        return f"LiveView({self.url!r}, {self.rate_hz:g} Hz)"
