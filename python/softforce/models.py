"""A robot model of your own named on the command line or in a sweep:
``python:PATH.py:ClassName``, loaded from its file and built once per robot (seed)."""

from __future__ import annotations

import hashlib
import importlib.util
import inspect
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from .errors import config_error
from .plant import PythonPlant

PREFIX = "python:"

#: The models loaded so far, by file and its content: a sweep's worker builds many robots
#: from one file, and a file edited since it was loaded is loaded again (a notebook's
#: process outlives many edits).
_CLASSES: dict[tuple[str, str, str], type] = {}


@dataclass(frozen=True)
class ModelSpec:
    """``python:PATH.py:ClassName``: the class ``ClassName`` of the Python file ``PATH.py``.
    Plain strings, so it pickles to a sweep's worker processes."""

    path: str
    class_name: str

    @property
    def text(self) -> str:
        return f"{PREFIX}{self.path}:{self.class_name}"

    def resolved(self) -> ModelSpec:
        """The same model with its path made absolute against this process's working
        directory: the spec to hand to another process, which may run elsewhere (a Dask
        worker's directory is its own, where a relative path names no file)."""
        return ModelSpec(str(Path(self.path).resolve()), self.class_name)

    def file_sha256(self) -> str:
        """The SHA-256 of the model's file as it is now (hex): which robot it describes. Not
        of the modules it imports."""
        try:
            return hashlib.sha256(Path(self.path).read_bytes()).hexdigest()
        except OSError as e:
            raise config_error("plant", f"{self.path} cannot be read ({e.strerror})") from None

    def model_class(self) -> type:
        """The class, the file imported once per process and content (as a module of its own
        name)."""
        if not Path(self.path).is_file():
            raise config_error("plant", f"{self.path} is not a file (python:PATH.py:ClassName)")
        key = (str(Path(self.path).resolve()), self.file_sha256(), self.class_name)
        if key not in _CLASSES:
            _CLASSES[key] = _load(Path(self.path), self.class_name)
        return _CLASSES[key]

    def build(self, seed: int = 0) -> PythonPlant:
        """A fresh robot: ``ClassName(seed=seed)`` where its constructor takes ``seed``,
        else ``ClassName()``; as a ``PythonPlant`` (its first ``read()`` checked)."""
        cls = self.model_class()
        takes_seed = "seed" in inspect.signature(cls).parameters
        return PythonPlant(cls(seed=seed) if takes_seed else cls())


def is_model(text: str | None) -> bool:
    """Whether a ``--plant`` value names a Python model."""
    return text is not None and text.startswith(PREFIX)


def parse(text: str) -> ModelSpec:
    """The spec ``python:PATH.py:ClassName``; a ``ConfigError`` naming ``plant`` when it is
    not of that shape, the file is missing or has no such class (found without building
    one)."""
    spec = _split(text)
    spec.model_class()
    return spec


def absolute(text: str) -> str:
    """``python:PATH.py:ClassName`` with PATH made absolute here (``ModelSpec.resolved``),
    the file not read: what a sweep's engine gives its workers."""
    return _split(text).resolved().text


def _split(text: str) -> ModelSpec:
    rest = text.removeprefix(PREFIX)
    path, sep, name = rest.rpartition(":")
    if not (text.startswith(PREFIX) and sep and path and name.isidentifier()):
        raise config_error("plant", f"a Python model is python:PATH.py:ClassName; got {text!r}")
    return ModelSpec(path, name)


def _load(path: Path, class_name: str) -> type:
    module_name = f"softforce_model_{path.stem}"
    found = importlib.util.spec_from_file_location(module_name, path)
    if found is None or found.loader is None:
        raise config_error("plant", f"{path} cannot be imported as a Python file")
    module = importlib.util.module_from_spec(found)
    sys.modules[module_name] = module  # dataclasses and pickling look classes up here
    try:
        found.loader.exec_module(module)
    except Exception as e:
        del sys.modules[module_name]
        raise config_error("plant", f"importing {path} raised {type(e).__name__}: {e}") from e
    cls: Any = getattr(module, class_name, None)
    if not isinstance(cls, type):
        raise config_error("plant", f"{path} has no class {class_name}")
    return cls
