"""A calibration's stages: what each measured, kept as it completes so that an interrupted
calibration loses only the stage it was in, and resumed without repeating what was done.

``Stages`` is the record a running ``calibrate`` fills (raw data by stage, the fits made so
far, the robot seconds each stage took). ``StageFolder`` keeps that record on disk, beside the
calibration TOML (``c.toml.partial/``, one ``.npz`` per stage, each written atomically), with
the identity of the robot and the configuration it was measured on, so a resume on another
robot or with another configuration is refused instead of mixing two robots' data."""

from __future__ import annotations

import hashlib
import json
import os
import shutil
from collections.abc import Callable
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np

from .fits import ClampedPushes, FlowRun, LoadSteps, VolumeSweep

#: The stages in the order ``calibrate`` runs them, each with what it measures. Stage 4 of
#: docs/calibration.md is two of them (its sweep, then its both-sided load steps).
STAGES: dict[str, str] = {
    "sweep": "volume sweep (stage 1)",
    "flow_runs": "constant-flow runs (stage 2)",
    "load_steps": "load steps (stage 3)",
    "compensation_sweep": "compensation sweep (stage 4)",
    "compensation_steps": "both-sided load steps (stage 4)",
    "clamped_pushes": "holds and pushes against a clamp (stage 5)",
}

#: What each fit needs measured before it can run.
FIT_INPUTS: dict[str, tuple[str, ...]] = {
    "stiffness": ("sweep",),
    "damping": ("sweep", "flow_runs"),
    "force": ("load_steps",),
    "compensation": ("sweep", "load_steps", "compensation_sweep", "compensation_steps"),
    "play": tuple(STAGES),
}

IDENTITY_FILE = "identity.json"
STATUS_FILE = "status.json"


@dataclass
class Stages:
    """What a calibration has done so far. ``data`` holds each finished stage's raw data
    (``VolumeSweep``, a list of ``FlowRun``, ``LoadSteps``, ``ClampedPushes`` or None where
    there was no reference sensor); prefilled, those stages are not measured again. ``fits``
    holds each fit once it is made; ``measured`` the stages this run measured;
    ``robot_s`` the robot seconds each of them took. ``on_stage(name, data)`` is called as
    each stage completes (the CLI saves it there)."""

    data: dict[str, Any] = field(default_factory=dict)
    fits: dict[str, Any] = field(default_factory=dict)
    measured: list[str] = field(default_factory=list)
    robot_s: dict[str, float] = field(default_factory=dict)
    on_stage: Callable[[str, Any], None] | None = None
    context: dict[str, Any] = field(default_factory=dict)

    def add(self, name: str, value: Any, robot_s: float) -> None:
        self.data[name] = value
        self.measured.append(name)
        self.robot_s[name] = float(robot_s)
        if self.on_stage is not None:
            self.on_stage(name, value)

    def done(self) -> list[str]:
        return [s for s in STAGES if s in self.data]

    def not_done(self, planned: tuple[str, ...] = tuple(STAGES)) -> list[str]:
        return [s for s in planned if s not in self.data]


class StageFolder:
    """``folder``: the stages of one calibration on disk. ``save`` writes a stage's data
    (to a temporary file, then renamed over: an interrupt mid-write leaves the previous state,
    never half a file); ``load`` reads every stage saved; ``identity`` is what they were
    measured on."""

    def __init__(self, folder: Path) -> None:
        self.folder = Path(folder)

    def exists(self) -> bool:
        return self.folder.is_dir()

    def start(self, identity: dict[str, Any]) -> None:
        """Create the folder (empty of stages) with ``identity``."""
        self.folder.mkdir(parents=True, exist_ok=True)
        write_atomic(self.folder / IDENTITY_FILE, _json(identity).encode())

    def identity(self) -> dict[str, Any]:
        return json.loads((self.folder / IDENTITY_FILE).read_text())

    def save(self, name: str, value: Any) -> Path:
        path = self.folder / f"{name}.npz"
        with _temporary(path) as tmp:
            with open(tmp, "wb") as f:
                np.savez(f, **encode(value))
                f.flush()
                os.fsync(f.fileno())
            os.replace(tmp, path)
        return path

    def load(self) -> dict[str, Any]:
        """Every stage saved, by name, in the protocol's order."""
        out = {}
        for name in STAGES:
            path = self.folder / f"{name}.npz"
            if path.exists():
                with np.load(path, allow_pickle=False) as arrays:
                    out[name] = decode(name, dict(arrays))
        return out

    def write_status(self, status: dict[str, Any]) -> Path:
        path = self.folder / STATUS_FILE
        write_atomic(path, _json(status).encode())
        return path

    def remove(self) -> None:
        shutil.rmtree(self.folder, ignore_errors=True)


def partial_folder(out: Path) -> Path:
    """Where the stages of the calibration written to ``out`` are kept: ``out`` + ".partial"."""
    return out.with_name(out.name + ".partial")


def stage_identity(
    cfg: Any,
    *,
    points: int,
    sim: tuple[str, int, float] | None = None,
    plant: Any = None,
    reference_sensor: bool = False,
    model: tuple[str, int, str] | None = None,
) -> dict[str, Any]:
    """What stages are measured on, for a resume to match: the robot (``sim``, the simulated
    kind, seed and variation; or the serial ``plant``'s channel count and device serial
    numbers, and whether a reference sensor is used), the sweep's ``points`` and a SHA-256 of
    the configuration ``cfg`` (the paper's with any tare applied). ``model``: a Python
    model's ``python:PATH.py:ClassName``, seed and its file's SHA-256 instead (the same
    spec with the file edited, a parameter changed, is another robot)."""
    config = hashlib.sha256(json.dumps(cfg.to_dict(), sort_keys=True).encode()).hexdigest()
    if model is not None:
        text, seed, file_sha256 = model
        robot: dict[str, Any] = {"plant": text, "seed": seed, "model_sha256": file_sha256}
    elif sim is not None:
        kind, seed, variation = sim
        robot = {"plant": f"sim-{kind}", "seed": seed, "variation": variation}
    else:
        robot = {
            "plant": "serial",
            "channels": int(plant.channels),
            "serial_numbers": list(plant.serial_numbers),
            "reference_sensor": bool(reference_sensor),
        }
    return {**robot, "points": int(points), "config_sha256": config}


def differences(saved: dict[str, Any], now: dict[str, Any]) -> list[tuple[str, str]]:
    """The identity keys whose values differ: (key, "SAVED saved, NOW now")."""
    keys = list(dict.fromkeys([*saved, *now]))
    return [
        (k, f"{saved.get(k)!r} saved, {now.get(k)!r} now")
        for k in keys
        if saved.get(k) != now.get(k)
    ]


def write_atomic(path: Path, data: bytes) -> Path:
    """Write ``data`` to ``path`` through a temporary file in the same folder and a rename."""
    with _temporary(path) as tmp:
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    return path


class _temporary:
    """A temporary name beside ``path``, removed on the way out if it is still there (an
    interrupt between the write and the rename)."""

    def __init__(self, path: Path) -> None:
        self.tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")

    def __enter__(self) -> Path:
        return self.tmp

    def __exit__(self, *exc: object) -> None:
        self.tmp.unlink(missing_ok=True)


def _json(value: dict[str, Any]) -> str:
    return json.dumps(value, indent=2, sort_keys=True, default=_plain) + "\n"


def _plain(value: Any) -> Any:
    """numpy arrays and scalars as lists and numbers (what JSON holds)."""
    if isinstance(value, np.ndarray | np.generic):
        return value.tolist()
    raise TypeError(f"{type(value).__name__} is not JSON")


# ------------------------------------------------------------------ raw data <-> arrays

_TYPES: dict[str, Any] = {
    "sweep": VolumeSweep,
    "flow_runs": FlowRun,
    "load_steps": LoadSteps,
    "compensation_sweep": VolumeSweep,
    "compensation_steps": LoadSteps,
    "clamped_pushes": ClampedPushes,
}


def encode(value: Any) -> dict[str, np.ndarray]:
    """A stage's data as named arrays (exact: float64 kept bit for bit)."""
    if value is None:
        return {"_none": np.array(True)}
    if isinstance(value, list):
        arrays = {"_runs": np.array(len(value))}
        for i, item in enumerate(value):
            arrays.update({f"{i}.{k}": v for k, v in _fields(item).items()})
        return arrays
    return _fields(value)


def decode(name: str, arrays: dict[str, np.ndarray]) -> Any:
    """The stage ``name``'s data back from ``encode``'s arrays."""
    if "_none" in arrays:
        return None
    kind = _TYPES[name]
    if "_runs" in arrays:
        count = int(arrays["_runs"])
        return [
            _build(
                kind, {k.split(".", 1)[1]: v for k, v in arrays.items() if k.startswith(f"{i}.")}
            )
            for i in range(count)
        ]
    return _build(kind, arrays)


def _fields(item: Any) -> dict[str, np.ndarray]:
    return {
        f.name: np.asarray(getattr(item, f.name))
        for f in fields(item)
        if getattr(item, f.name) is not None
    }


def _build(kind: Any, arrays: dict[str, np.ndarray]) -> Any:
    values = {}
    for f in fields(kind):
        if f.name in arrays:
            v = arrays[f.name]
            values[f.name] = v.item() if v.ndim == 0 else v
    return kind(**values)
