"""Reading and writing the package's JSON files: :func:`write_json` writes atomically (a reader never sees half a
file) and without ``NaN`` or ``Infinity`` (which are not JSON: a non-finite number is written as ``null``);
:func:`read_json` names the file in a :class:`DamagedFileError` when it is truncated, not JSON or lacks a key.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import tempfile
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from cnet_env.experiments.cli import config_kwargs
from cnet_env.sim.config import ConsensusConfig


class DamagedFileError(ValueError):
    """A file the command needs exists but cannot be read (truncated, not JSON, missing keys).

    :param path: the file
    :param problem: what is wrong with it
    """

    def __init__(self, path: str | os.PathLike[str], problem: str) -> None:
        self.path = Path(path)
        self.problem = problem
        super().__init__(f"{self.path}: {problem}")


def jsonable(value: Any) -> Any:
    """``value`` with every non-finite float replaced by ``None`` and numpy/paths/tuples made JSON types.

    :param value: nested dicts, lists, tuples, dataclass instances, numbers, strings, paths, numpy values
    :return: the same structure in JSON types
    """
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, (int, np.integer)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        return float(value) if math.isfinite(value) else None
    if value is None or isinstance(value, str):
        return value
    if isinstance(value, os.PathLike):
        return os.fspath(value)
    if isinstance(value, np.ndarray):
        return jsonable(value.tolist())
    if isinstance(value, ConsensusConfig):
        return jsonable(config_kwargs(value))
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return jsonable({f.name: getattr(value, f.name) for f in dataclasses.fields(value)})
    if isinstance(value, Mapping):
        return {str(key): jsonable(item) for key, item in value.items()}
    if isinstance(value, (list, tuple, set, frozenset)):
        return [jsonable(item) for item in value]
    raise TypeError(f"cannot write {type(value).__name__} {value!r} as JSON")


def dumps(value: Any, *, indent: int | None = 2) -> str:
    """JSON text of ``value`` through :func:`jsonable` (``null`` for NaN and ±inf; strict: ``allow_nan=False``).

    :param value: what to write
    :param indent: indentation (``None``: one line)
    :return: the JSON text
    """
    return json.dumps(jsonable(value), indent=indent, allow_nan=False, ensure_ascii=False)


def write_json(path: str | os.PathLike[str], value: Any, *, indent: int | None = 2) -> Path:
    """Write ``value`` as JSON (:func:`dumps`) to ``path`` atomically: a reader never sees half a file.

    The file gets the mode ``open()`` would give it (0666 less the umask: 0644 usually), not the 0600 of the
    temporary file it is written to first.

    :param path: the file (its folder must exist)
    :param value: what to write
    :param indent: indentation
    :return: the path
    """
    path = Path(path)
    text = dumps(value, indent=indent) + "\n"
    handle, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        umask = os.umask(0)  # reading the umask means setting it: put it straight back
        os.umask(umask)
        os.fchmod(handle, 0o666 & ~umask)
        with os.fdopen(handle, "w", encoding="utf-8") as out:
            out.write(text)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def read_json(path: str | os.PathLike[str], *, keys: Sequence[str] = ()) -> Any:
    """Read a JSON file, or raise an error that names it.

    :param path: the file
    :param keys: keys the top-level object must have
    :return: the parsed value
    :raises FileNotFoundError: if the file does not exist
    :raises DamagedFileError: if it is not valid JSON (e.g. truncated) or lacks one of ``keys``
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise FileNotFoundError(f"{path}: no such file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise DamagedFileError(path, f"cannot be read ({exc})") from exc
    try:
        data = json.loads(text)
    except json.JSONDecodeError as exc:
        raise DamagedFileError(path, f"is not valid JSON, the file is damaged or truncated ({exc})") from exc
    missing = [key for key in keys if not isinstance(data, dict) or key not in data]
    if missing:
        raise DamagedFileError(path, f"lacks the key(s) {missing}, the file is damaged or not of this kind")
    return data
