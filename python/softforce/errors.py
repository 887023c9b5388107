"""The exceptions softforce raises."""

# ``ConfigError`` is a ``ValueError``: bad configuration values and bad arguments (a setpoint of
# the wrong length, a volume outside the limits). It carries ``.field`` (the name as you spell
# it) and ``.rule`` (what it must satisfy). ``ControllerError`` covers what the controller cannot
# do now (not started, already stopped, no simulator on real hardware); ``RealtimeError`` is
# raised when ``require_realtime=True`` and the OS refused real-time scheduling; ``StoppedError``
# (a ``ControllerError``) when ``run_for`` ended early because ``stop()`` was called from another
# thread; ``SerialError`` when a serial link cannot be opened, does not answer the handshake, or
# does not answer a reconnect; ``RecordingError`` when a recording's file cannot be written;
# ``SensorError`` when the reference force/torque sensor (``NetFT``) cannot be bound or sends
# nothing at start.
import difflib

from ._core import (
    ConfigError,
    ControllerError,
    RealtimeError,
    RecordingError,
    SensorError,
    SerialError,
    SoftforceError,
    StoppedError,
)

__all__ = [
    "ConfigError",
    "ControllerError",
    "RealtimeError",
    "RecordingError",
    "SensorError",
    "SerialError",
    "SoftforceError",
    "StoppedError",
    "config_error",
    "unknown_key",
]


def config_error(field: str, rule: str) -> ConfigError:
    """The ``ConfigError`` for ``field`` (as the caller spells it) breaking ``rule``.

    ``config_error(field, rule)`` builds the ``ConfigError`` that every check in the package
    raises."""
    err = ConfigError(f"{field}: {rule}")
    err.field = field
    err.rule = rule
    return err


def unknown_key(key: str, known: list[str] | tuple[str, ...], where: str) -> ConfigError:
    """The ``ConfigError`` for a ``key`` that ``where`` (a file or a section of one) does not
    read, naming the closest known key: a typo is refused, not silently dropped."""
    close = difflib.get_close_matches(key, list(known), n=1)
    hint = f"did you mean {close[0]}?" if close else "known: " + ", ".join(known)
    return config_error(key, f"unknown key in {where}; {hint}")
