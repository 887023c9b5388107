"""Recordings: every tick of a run in an MCAP file, and reading one back."""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from .errors import RecordingError, config_error
from .telemetry import FAULTS, MODES, dtype_for

TOPICS = ("/telemetry", "/mode", "/fault", "/command")


class Recording:
    """A recording in progress, from ``Controller.record(path)``. A context manager: leaving
    the block stops it. ``stop()`` writes every record made before the call, finishes the file
    (its summary and footer) and returns the counters; it is idempotent. The recording also
    ends, with a valid file, when the controller stops. A fault or an e-stop does not end it:
    the loop goes on ticking and the file goes on to hold what follows.

    ``Controller.record(path)`` starts a recording; the writer is the Rust thread
    ``sfa-recorder``, fed by the loop itself, so a busy Python thread or a GIL stall loses
    nothing. The file holds four JSON channels, each with a JSON Schema (fields in their units,
    from the core's one field table): ``/telemetry`` (every record), ``/mode`` and ``/fault``
    (each change, with its tick), ``/command`` (every command queued, with the tick it was
    queued at); and MCAP metadata: ``softforce.recording`` (the record layout, rate, clock),
    ``softforce`` (the package version), ``config`` (the configuration's TOML), whatever the
    caller adds (the CLI adds ``calibration`` and the command line), and, once finished,
    ``softforce.recording_end`` (records written, dropped). Foxglove, PlotJuggler and the
    ``mcap`` tools read it."""

    def __init__(self, core: Any, path: Path) -> None:
        self._core = core
        self.path = path

    def stop(self) -> dict[str, Any]:
        """Finish the file; returns records, dropped, events, payload_bytes, error. Raises
        ``RecordingError`` if an I/O error ended the recording early."""
        return dict(self._core.stop())

    def stats(self) -> dict[str, Any]:
        """The counters so far: records written, dropped (the loop had no room to hand a
        record over; real-time clock only), events (mode, fault, command messages),
        payload_bytes, error."""
        return dict(self._core.stats())

    @property
    def finished(self) -> bool:
        return bool(self._core.finished)

    def __enter__(self) -> Recording:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def __repr__(self) -> str:
        return f"Recording({str(self.path)!r}, {self.stats()['records']} records)"


def check_writable(path: str | Path) -> Path:
    """The path a recording can be created at: not a folder, in an existing folder where a
    file can really be created (tried, not guessed from mode bits, which root passes), and
    writable if it exists. Raises ``ConfigError`` naming ``path`` and the rule."""
    p = Path(path)
    folder = p.parent if str(p.parent) else Path(".")
    if p.is_dir():
        raise config_error("path", f"must be a file, not the folder {str(p)!r}")
    if not folder.is_dir():
        raise config_error("path", f"must be in an existing folder; {str(folder)!r} is not one")
    try:
        with tempfile.NamedTemporaryFile(dir=folder, prefix=".softforce-probe-"):
            pass
    except OSError as e:
        raise config_error(
            "path", f"must be in a writable folder; {str(folder)!r} is not ({e.strerror})"
        ) from None
    if p.exists() and not os.access(p, os.W_OK):
        raise config_error("path", f"must be writable; {str(p)!r} exists and is not")
    return p


def read(path: str | Path) -> tuple[np.ndarray, dict[str, Any]]:
    """A recording's telemetry and metadata.

    Returns ``(telemetry, metadata)``: ``telemetry`` is a structured array with the dtype of
    ``Controller.telemetry()`` (built from the layout the file records), one row per record in
    tick order; ``metadata`` maps each MCAP metadata record's name to its dict of strings, plus
    ``"modes"``, ``"faults"`` and ``"commands"``: lists of the ``/mode``, ``/fault`` and
    ``/command`` messages as dicts (each with ``tick`` and ``t_s``), and ``"truncated"``: True
    for a file whose writer was killed before it finished, read as far as it goes (the
    recorder flushes about every second, so that is to within about a second of the kill).

    ``read(path)`` gives back ``(telemetry, metadata)``: the same numpy structured array
    ``Controller.telemetry()`` gives (same dtype, same values bit for bit; JSON has no NaN, so a
    NaN is written as null and read back as NaN), and the metadata with the events."""
    from mcap.exceptions import McapError
    from mcap.records import Channel, Message, Metadata
    from mcap.stream_reader import StreamReader

    meta: dict[str, Any] = {}
    events: dict[str, list[dict[str, Any]]] = {"/mode": [], "/fault": [], "/command": []}
    records: list[dict[str, Any]] = []
    topics: dict[int, str] = {}
    truncated = False
    # One linear pass over the records (in the file's order, which is the ticks' order), so a
    # file whose writer was killed, without its summary and footer, reads up to where it ends.
    with open(path, "rb") as f:
        try:
            for record in StreamReader(f).records:
                if isinstance(record, Message):
                    topic = topics.get(record.channel_id)
                    body = json.loads(record.data)
                    if topic == "/telemetry":
                        records.append(body)
                    elif topic in events:
                        events[topic].append(body)
                elif isinstance(record, Channel):
                    topics[record.id] = record.topic
                elif isinstance(record, Metadata):
                    meta[record.name] = dict(record.metadata)
        except (McapError, EOFError, ValueError) as e:
            if not meta:
                raise RecordingError(f"recording {path}: not an MCAP file ({e})") from None
            truncated = True  # the unfinished chunk a killed writer left at the end
    layout = meta.get("softforce.recording")
    if layout is None:
        raise RecordingError(f"recording {path}: no softforce.recording metadata (not ours?)")
    fields = [tuple(f) for f in json.loads(layout["fields"])]
    dtype = dtype_for(fields)
    out = np.zeros(len(records), dtype=dtype)
    for name, _offset, _length, kind in fields:
        column = [r[name] for r in records]
        if kind == "int":
            out[name] = np.asarray(column, dtype=np.int64).reshape(out[name].shape)
        else:
            # None (JSON's stand-in for NaN) becomes NaN in a float array
            out[name] = np.asarray(column, dtype=np.float64).reshape(out[name].shape)
    meta["truncated"] = truncated
    meta["modes"] = events["/mode"]
    meta["faults"] = events["/fault"]
    meta["commands"] = events["/command"]
    return out, meta


def summary(tel: np.ndarray, meta: dict[str, Any]) -> dict[str, Any]:
    """What ``softforce replay`` prints: duration, ticks, the faults and modes with their
    ticks, and, over the ticks in force mode, the error of the estimate and (where the file has
    a reference sensor) of the true force against the setpoint, per axis (N)."""
    rec = meta.get("softforce.recording", {})
    end = meta.get("softforce.recording_end")
    out: dict[str, Any] = {
        "records": int(len(tel)),
        "rate_hz": float(rec.get("rate_hz", "nan")),
        "clock": rec.get("clock"),
        "finished": end is not None,
        "truncated": bool(meta.get("truncated")),
        "dropped": int(end["dropped"]) if end else None,
        "version": meta.get("softforce", {}).get("version"),
    }
    if len(tel):
        out["first_tick"] = int(tel["tick"][0])
        out["last_tick"] = int(tel["tick"][-1])
        out["duration_s"] = float(tel["t_s"][-1] - tel["t_s"][0])
        out["ticks_missing"] = int(tel["tick"][-1] - tel["tick"][0] + 1 - len(tel))
    out["faults"] = [
        {"tick": e["tick"], "t_s": e["t_s"], "fault": e["name"]} for e in meta.get("faults", [])
    ]
    out["modes"] = [
        {"tick": e["tick"], "t_s": e["t_s"], "mode": e["name"]} for e in meta.get("modes", [])
    ]
    out["commands"] = len(meta.get("commands", []))
    force_code = next(code for code, name in MODES.items() if name == "force")
    in_force = tel[(tel["mode"] == force_code) & (tel["fault"] == 0)] if len(tel) else tel
    if len(in_force):
        setpoint = in_force["force_setpoint_n"]
        err = {"estimate": np.abs(in_force["force_n"] - setpoint)}
        if np.all(np.isfinite(in_force["force_true_n"])):
            err["true"] = np.abs(in_force["force_true_n"] - setpoint)
        out["force_ticks"] = int(len(in_force))
        out["force_error_n"] = {
            k: {
                "mean": e.mean(axis=0).tolist(),
                "rms": np.sqrt((e**2).mean(axis=0)).tolist(),
                "max": e.max(axis=0).tolist(),
            }
            for k, e in err.items()
        }
    return out


__all__ = ["FAULTS", "Recording", "RecordingError", "check_writable", "read", "summary"]
