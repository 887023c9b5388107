"""The exceptions softforce raises.

``ConfigError`` is a ``ValueError``: bad configuration values and bad arguments (a setpoint of the
wrong length, a volume outside the limits). It carries ``.field`` (the name as you spell it) and
``.rule`` (what it must satisfy). ``ControllerError`` covers what the controller cannot do now
(not started, already stopped, no simulator on real hardware); ``RealtimeError`` is raised when
``require_realtime=True`` and the OS refused real-time scheduling; ``SerialError`` when a serial
link cannot be opened or does not answer the handshake.
"""

from ._core import ConfigError, ControllerError, RealtimeError, SerialError, SoftforceError

__all__ = ["ConfigError", "ControllerError", "RealtimeError", "SerialError", "SoftforceError"]
