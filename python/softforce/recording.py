"""Recordings: every tick of a run in an MCAP file, and reading one back."""

from __future__ import annotations

import json
import os
import struct
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from . import _core
from .errors import RecordingError, config_error
from .files import finish
from .telemetry import FAULTS, MODES, dtype_for
from .telemetry_proto import Decoder

TOPICS = ("/telemetry", "/mode", "/fault", "/command")
# How /telemetry is encoded and how the chunks are compressed (the first of each: the default),
# as sfa_core's recorder names them.
ENCODINGS = tuple(_core.RECORD_ENCODINGS)
COMPRESSIONS = tuple(_core.RECORD_COMPRESSIONS)


def check_format(encoding: Any, compression: Any) -> tuple[str, str]:
    """``(encoding, compression)`` if each is one the recorder writes, else ``ConfigError``
    naming ``encoding`` or ``compression`` and the choices."""
    for field, value, choices in (
        ("encoding", encoding, ENCODINGS),
        ("compression", compression, COMPRESSIONS),
    ):
        if not isinstance(value, str) or value not in choices:
            raise config_error(field, f"must be one of {', '.join(choices)}; got {value!r}")
    return encoding, compression


class Recording:
    """A recording in progress, from ``Controller.record(path)``. A context manager: leaving
    the block stops it. ``stop()`` writes every record made before the call, finishes the file
    (its summary and footer) and returns the counters; it is idempotent. The recording also
    ends, with a valid file, when the controller stops. A fault or an e-stop does not end it:
    the loop goes on ticking and the file goes on to hold what follows.

    ``Controller.record(path)`` starts a recording; the writer is the Rust thread
    ``sfa-recorder``, fed by the loop itself, so a busy Python thread or a GIL stall loses
    nothing. The file holds four channels: ``/telemetry`` (every record; protobuf
    ``softforce.Telemetry`` by default, its FileDescriptorSet the schema, or JSON with a JSON
    Schema: ``encoding``), ``/mode`` and ``/fault`` (each change, with its tick), ``/command``
    (every command queued, with the tick it was queued at), these three JSON with a JSON Schema
    (fields in their units, from the core's one field table); chunks compressed with zstd by
    default (``compression``); each message's log time wall-clock Unix time, the loop's origin
    (``origin_unix_ns``) + its ``t_s``; and MCAP metadata: ``softforce.recording`` (the record
    layout, rate, clock, ``encoding``, ``compression``, ``origin_unix_ns``),
    ``softforce`` (the package version), ``config`` (the configuration's TOML), whatever the
    caller adds (the CLI adds ``calibration`` and the command line), and, once finished,
    ``softforce.recording_end`` (records written, dropped, and ``ended_by``: ``SIGINT``,
    ``SIGTERM``, ``estop``, ``fault:<name>`` or ``loop_end``, see ``set_ended_by``).
    Foxglove, PlotJuggler and the ``mcap`` tools read it."""

    def __init__(self, core: Any, path: Path, temp: Path | None = None) -> None:
        self._core = core
        self.path = path
        self._temp = temp  # the file written until stop() renames it to path (atomic=True)

    def stop(self) -> dict[str, Any]:
        """Finish the file; returns records, dropped, events, payload_bytes, error. Raises
        ``RecordingError`` if an I/O error ended the recording early (a recording made with
        ``atomic=True`` is then left at its temporary name, which the error names, and
        ``path`` is untouched)."""
        stats = dict(self._core.stop())
        if self._temp is not None:
            temp, self._temp = self._temp, None
            finish(temp, self.path)
        return stats

    def set_ended_by(self, cause: str) -> None:
        """Say what ended the run when the records cannot (a signal's name: ``"SIGINT"``,
        ``"SIGTERM"``); the finished file's ``ended_by`` is then ``cause``. Without it,
        ``ended_by`` is ``estop`` or ``fault:<name>`` for the fault latched at the last
        record, else ``loop_end`` (or ``stop``: stopped while the loop ran on; ``error``: an
        I/O error ended it)."""
        self._core.set_ended_by(str(cause))

    def stats(self) -> dict[str, Any]:
        """The counters so far: records written, dropped (the loop had no room to hand a
        record over; real-time clock only), events (mode, fault, command messages),
        payload_bytes, error."""
        return dict(self._core.stats())

    @property
    def finished(self) -> bool:
        """The recording has ended and its file is at ``path`` (an ``atomic`` one once
        ``stop()`` renamed it)."""
        return bool(self._core.finished) and self._temp is None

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
    recorder finishes a chunk every 4 s, so that is to within 4 s of the kill).

    ``read(path)`` gives back ``(telemetry, metadata)``: the same numpy structured array
    ``Controller.telemetry()`` gives (same dtype; from a JSON file the same values bit for bit,
    JSON's null read back as NaN), and the metadata with the events. Every
    encoding and compression reads, and so do files made before either existed (JSON,
    uncompressed, log time = ``t_s``). A protobuf file's measurements and estimates are
    fixed-point integers in the file, each at the resolution its ``protobuf_fixed_point``
    metadata states (``docs/recording.md``): read back in the record's units, within half that
    resolution of ``telemetry()`` (``t_s`` and the integers exactly). ``metadata["encoding"]`` and
    ``metadata["compression"]`` say which the file has (from its channel and its chunks)."""
    meta: dict[str, Any] = {}
    events: dict[str, list[dict[str, Any]]] = {"/mode": [], "/fault": [], "/command": []}
    records: list[dict[str, Any]] = []
    for topic, body in _messages(path, meta):
        if topic == "/telemetry":
            records.append(body)
        elif topic in events:
            events[topic].append(body)
    truncated = meta.pop("truncated")
    encoding, compression = meta.pop("encoding"), meta.pop("compression")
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
    meta["encoding"], meta["compression"] = encoding, compression
    meta["modes"] = events["/mode"]
    meta["faults"] = events["/fault"]
    meta["commands"] = events["/command"]
    return out, meta


def _messages(path: str | Path, meta: dict[str, Any]) -> Iterator[tuple[str | None, Any]]:
    """Every message of the recording at ``path`` as ``(topic, decoded body)``, one at a
    time in one linear pass over the records (the file's order, the ticks' order), so that a
    file whose writer was killed, without its summary and footer, reads up to where it ends.
    A JSON message is decoded as JSON, a protobuf ``/telemetry`` one into the same dict
    (``telemetry_proto``); chunks are inflated whatever their compression. The metadata
    records go into ``meta`` as they come; at the end ``meta["truncated"]`` says whether the
    file ended in an unfinished chunk, ``meta["encoding"]`` is the ``/telemetry`` channel's
    message encoding and ``meta["compression"]`` the chunks' (``"none"``; several, joined by
    ``+``). A file that is not MCAP at all (too short for the magic, another format) raises
    ``RecordingError``."""
    from mcap.exceptions import McapError
    from mcap.records import Channel, Chunk, Message, Metadata
    from mcap.stream_reader import StreamReader

    channels: dict[int, Channel] = {}
    compressions: list[str] = []
    decoder: Decoder | None = None
    truncated = False
    with open(path, "rb") as f:
        # No record is longer than the file: a length beyond it (the placeholder a writer
        # killed mid-chunk leaves, all ones) ends the read as truncated, with nothing allocated.
        limit = os.fstat(f.fileno()).st_size
        try:
            for outer in StreamReader(f, emit_chunks=True, record_size_limit=limit).records:
                if isinstance(outer, Chunk):
                    name = outer.compression or "none"
                    if name not in compressions:
                        compressions.append(name)
                    inner = _chunk_records(outer)
                else:
                    inner = [outer]
                for record in inner:
                    if isinstance(record, Message):
                        channel = channels.get(record.channel_id)
                        if channel is not None and channel.message_encoding == "protobuf":
                            decoder = decoder or _decoder(path, meta)
                            yield channel.topic, decoder.decode(record.data)
                        else:
                            topic = channel.topic if channel is not None else None
                            yield topic, json.loads(record.data)
                    elif isinstance(record, Channel):
                        channels[record.id] = record
                    elif isinstance(record, Metadata):
                        meta[record.name] = dict(record.metadata)
        except (McapError, EOFError, ValueError, OverflowError, struct.error) as e:
            # OverflowError: a chunk whose record length was patched but whose data length is
            # still the placeholder (the writer seeks back to fill them in, one at a time)
            if not meta:
                raise RecordingError(
                    f"recording {path}: not an MCAP file ({e or type(e).__name__})"
                ) from None
            truncated = True  # the unfinished chunk a killed writer left at the end
    meta["truncated"] = truncated
    telemetry = [c for c in channels.values() if c.topic == "/telemetry"]
    meta["encoding"] = telemetry[0].message_encoding if telemetry else None
    meta["compression"] = "+".join(compressions) or "none"


def _chunk_records(chunk: Any) -> Iterator[Any]:
    """The channel, schema and message records of an MCAP ``chunk``, inflated (zstd, lz4 or
    none) and read one at a time: the memory is the chunk's, however many messages it holds
    (mcap's ``breakup_chunk`` would make a list of them all)."""
    from mcap.opcode import Opcode
    from mcap.records import Channel, Message, Schema
    from mcap.stream_reader import get_chunk_data_stream

    stream, length = get_chunk_data_stream(chunk)
    while stream.count < length:
        opcode, size = stream.read1(), stream.read8()
        if opcode == Opcode.MESSAGE:
            yield Message.read(stream, size)
        elif opcode == Opcode.CHANNEL:
            yield Channel.read(stream)
        elif opcode == Opcode.SCHEMA:
            yield Schema.read(stream)
        else:
            stream.read(size)


def _decoder(path: str | Path, meta: dict[str, Any]) -> Decoder:
    """The protobuf decoder for this file's layout (its metadata comes before its messages)."""
    layout = meta.get("softforce.recording")
    if layout is None:
        raise RecordingError(f"recording {path}: no softforce.recording metadata (not ours?)")
    fixed = layout.get("protobuf_fixed_point")
    fixed_point = None if fixed is None else {k: float(v) for k, v in json.loads(fixed).items()}
    return Decoder([tuple(f) for f in json.loads(layout["fields"])], fixed_point)


class _ForceErrors:
    """|force - setpoint| per axis over the ticks in force mode without a fault, for
    ``summarise``: ``summary``'s mean, rms and max without keeping the ticks. Ticks are added
    one by one and summed a batch at a time (count, sum, sum of squares, max), so the memory
    is one batch's whatever the recording's length."""

    BATCH = 4096

    def __init__(self) -> None:
        self.ticks = 0
        self.batch: list[tuple[Any, Any, Any]] = []
        self.sums: dict[str, np.ndarray] = {}
        self.squares: dict[str, np.ndarray] = {}
        self.maxima: dict[str, np.ndarray] = {}
        self.true_finite = True

    def add(self, setpoint: Any, estimate: Any, true: Any) -> None:
        self.batch.append((setpoint, estimate, true))
        if len(self.batch) >= self.BATCH:
            self._flush()

    def _flush(self) -> None:
        if not self.batch:
            return
        # None (JSON's stand-in for NaN) becomes NaN in a float array
        setpoint, estimate, true = (
            np.asarray(c, dtype=float) for c in zip(*self.batch, strict=True)
        )
        self.ticks += len(self.batch)
        self.batch = []
        self.true_finite &= bool(np.all(np.isfinite(true)))
        for k, e in (("estimate", np.abs(estimate - setpoint)), ("true", np.abs(true - setpoint))):
            sums, squares, maxima = e.sum(axis=0), (e**2).sum(axis=0), e.max(axis=0)
            if k in self.sums:
                sums, squares = sums + self.sums[k], squares + self.squares[k]
                maxima = np.maximum(maxima, self.maxima[k])
            self.sums[k], self.squares[k], self.maxima[k] = sums, squares, maxima

    def result(self) -> dict[str, dict[str, list[float]]] | None:
        """The errors' mean, rms and max per kind and axis; None without a tick in force."""
        self._flush()
        if not self.ticks:
            return None
        kinds = ["estimate", "true"] if self.true_finite else ["estimate"]
        return {
            k: {
                "mean": (self.sums[k] / self.ticks).tolist(),
                "rms": np.sqrt(self.squares[k] / self.ticks).tolist(),
                "max": self.maxima[k].tolist(),
            }
            for k in kinds
        }


def summarise(path: str | Path) -> dict[str, Any]:
    """``summary(*read(path))``, read in one pass in bounded memory: each tick is added to
    running sums as it is read and then dropped, so a recording of any length takes the memory
    of its events (modes, faults, commands) and one tick. What ``softforce replay`` prints.
    The means and rms may differ from ``summary``'s in the last bits (summed in another
    order)."""
    meta: dict[str, Any] = {}
    events: dict[str, list[dict[str, Any]]] = {"/mode": [], "/fault": [], "/command": []}
    force_code = next(code for code, name in MODES.items() if name == "force")
    errors = _ForceErrors()
    records, first, last = 0, None, None
    for topic, body in _messages(path, meta):
        if topic == "/telemetry":
            records += 1
            first = first or (body["tick"], body["t_s"])
            last = (body["tick"], body["t_s"])
            if body["mode"] == force_code and body["fault"] == 0:
                errors.add(body["force_setpoint_n"], body["force_n"], body["force_true_n"])
        elif topic in events:
            events[topic].append(body)
    if "softforce.recording" not in meta:
        raise RecordingError(f"recording {path}: no softforce.recording metadata (not ours?)")
    meta["modes"], meta["faults"], meta["commands"] = (
        events["/mode"],
        events["/fault"],
        events["/command"],
    )
    out: dict[str, Any] = {"records": records, **_events_summary(meta)}
    if records:
        assert first is not None and last is not None
        out["first_tick"], out["last_tick"] = int(first[0]), int(last[0])
        out["duration_s"] = float(last[1] - first[1])
        out["ticks_missing"] = int(last[0] - first[0] + 1 - records)
    force_error_n = errors.result()
    if force_error_n is not None:
        out["force_ticks"] = errors.ticks
        out["force_error_n"] = force_error_n
    return out


def summary(tel: np.ndarray, meta: dict[str, Any]) -> dict[str, Any]:
    """What ``softforce replay`` prints: duration, ticks, the faults and modes with their
    ticks, and, over the ticks in force mode, the error of the estimate and (where the file has
    a reference sensor) of the true force against the setpoint, per axis (N)."""
    out: dict[str, Any] = {"records": int(len(tel)), **_events_summary(meta)}
    if len(tel):
        out["first_tick"] = int(tel["tick"][0])
        out["last_tick"] = int(tel["tick"][-1])
        out["duration_s"] = float(tel["t_s"][-1] - tel["t_s"][0])
        out["ticks_missing"] = int(tel["tick"][-1] - tel["tick"][0] + 1 - len(tel))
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


def _events_summary(meta: dict[str, Any]) -> dict[str, Any]:
    """The part of ``summary`` that comes from the metadata and the events, not the ticks."""
    rec = meta.get("softforce.recording", {})
    end = meta.get("softforce.recording_end")
    out: dict[str, Any] = {
        "rate_hz": float(rec.get("rate_hz", "nan")),
        "clock": rec.get("clock"),
        "finished": end is not None,
        "truncated": bool(meta.get("truncated")),
        "dropped": int(end["dropped"]) if end else None,
        "ended_by": end.get("ended_by") if end else None,
        "version": meta.get("softforce", {}).get("version"),
        "encoding": meta.get("encoding"),
        "compression": meta.get("compression"),
        # wall-clock Unix time at t_s = 0 (None: a file made before log time was wall time)
        "origin_unix_ns": int(rec["origin_unix_ns"]) if "origin_unix_ns" in rec else None,
    }
    out["faults"] = [
        {"tick": e["tick"], "t_s": e["t_s"], "fault": e["name"]} for e in meta.get("faults", [])
    ]
    out["modes"] = [
        {"tick": e["tick"], "t_s": e["t_s"], "mode": e["name"]} for e in meta.get("modes", [])
    ]
    out["commands"] = len(meta.get("commands", []))
    return out


__all__ = [
    "FAULTS",
    "Recording",
    "RecordingError",
    "COMPRESSIONS",
    "ENCODINGS",
    "check_format",
    "check_writable",
    "read",
    "summarise",
    "summary",
]
