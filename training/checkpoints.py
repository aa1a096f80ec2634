"""The files of a run folder: snapshots (model, VecNormalize statistics, progress), checkpoints, and reading
them back with errors that name the damaged file.

A run folder (``training.train --output-dir``) holds ``config.json``, ``summary.json``, ``tb/``, ``final/`` and
``checkpoints/`` with ``step_<num_timesteps>/`` snapshots and ``latest.json`` naming the newest one. A snapshot
is written into a temporary sibling ``.tmp-<name>-…`` and renamed when complete, so an interruption leaves no
half-written snapshot under a final name, only a temporary folder that :func:`remove_partial_snapshots` clears
at the next start.
"""

from __future__ import annotations

import json
import os
import pickle
import re
import shutil
import sys
import tempfile
import zipfile
from pathlib import Path
from typing import Any, Callable

from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.vec_env import VecEnv, VecNormalize

from cnet_env.cli import DamagedFileError, read_json, write_json

#: What marks a folder as holding a run (``training.train`` refuses to write over it without ``--overwrite``).
RUN_ARTEFACTS: tuple[str, ...] = ("config.json", "summary.json", "final", "checkpoints", "tb")
#: The files of a complete snapshot.
SNAPSHOT_FILES: tuple[str, ...] = ("model.zip", "vecnormalize.pkl", "progress.json")
#: Prefix of the temporary folder a snapshot is written into.
TMP_PREFIX = ".tmp-"
_CHECKPOINT_NAME = re.compile(r"step_\d{12}")
#: Temporary folders of earlier versions (``tempfile.mkdtemp(prefix=name + ".")``): ``step_…012d.abc123``, ``final.xyz``.
_OLD_TMP_NAME = re.compile(r"(step_\d{12}|final)\.[A-Za-z0-9_]+")


def _warn(message: str) -> None:
    print(f"warning: {message}", file=sys.stderr, flush=True)


def checkpoint_name(num_timesteps: int) -> str:
    """Folder name of the checkpoint at ``num_timesteps`` (``step_000000001024``)."""
    return f"step_{int(num_timesteps):012d}"


def run_artefacts(run_dir: Path) -> list[str]:
    """The entries of :data:`RUN_ARTEFACTS` present in ``run_dir``."""
    return [name for name in RUN_ARTEFACTS if (run_dir / name).exists()]


def remove_run(run_dir: Path) -> list[str]:
    """Delete a run's artefacts (:data:`RUN_ARTEFACTS`) from ``run_dir``, leaving anything else there.

    :param run_dir: the run folder
    :return: the names removed
    """
    removed = run_artefacts(run_dir)
    for name in removed:
        path = run_dir / name
        if path.is_dir():
            shutil.rmtree(path)
        else:
            path.unlink()
    return removed


def remove_partial_snapshots(run_dir: Path) -> list[Path]:
    """Delete the temporary folders (and ``*.tmp`` files) an interrupted save left in ``run_dir`` or its
    ``checkpoints/``.

    :param run_dir: the run folder
    :return: what was removed
    """
    removed = []
    for folder in (run_dir, run_dir / "checkpoints"):
        if not folder.is_dir():
            continue
        for path in folder.iterdir():
            partial_dir = path.is_dir() and (path.name.startswith(TMP_PREFIX) or _OLD_TMP_NAME.fullmatch(path.name))
            partial_file = path.is_file() and path.name.endswith(".tmp")
            if partial_dir:
                shutil.rmtree(path, ignore_errors=True)
            elif partial_file:
                path.unlink(missing_ok=True)
            if partial_dir or partial_file:
                removed.append(path)
    return removed


def save_snapshot(folder: Path, model: BaseAlgorithm, vec_normalize: VecNormalize, progress: dict[str, Any]) -> Path:
    """Save model, VecNormalize statistics and a progress JSON into ``folder``, atomically.

    Everything is written into a temporary sibling folder which is then renamed, so an interruption never
    leaves a half-written snapshot under the final name.

    :param folder: destination
    :param model: the SB3 model
    :param vec_normalize: its VecNormalize wrapper
    :param progress: JSON-ready progress record (num_timesteps, wall time, …)
    :return: ``folder``
    """
    folder.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f"{TMP_PREFIX}{folder.name}-", dir=folder.parent))
    model.save(tmp / "model.zip")
    vec_normalize.save(str(tmp / "vecnormalize.pkl"))
    write_json(tmp / "progress.json", progress)
    if folder.exists():
        shutil.rmtree(folder)
    tmp.replace(folder)
    return folder


def save_checkpoint(run_dir: Path, model: BaseAlgorithm, vec_normalize: VecNormalize, progress: dict[str, Any],
                    keep: int) -> Path:
    """Save a snapshot under ``checkpoints/``, point ``latest.json`` at it and delete all but the ``keep`` newest.

    :param run_dir: the run folder
    :param model: the SB3 model
    :param vec_normalize: its VecNormalize wrapper
    :param progress: the progress record (``num_timesteps`` names the folder)
    :param keep: checkpoints kept (>= 1)
    :return: the checkpoint's folder
    """
    checkpoints = run_dir / "checkpoints"
    folder = save_snapshot(checkpoints / checkpoint_name(progress["num_timesteps"]), model, vec_normalize, progress)
    write_json(checkpoints / "latest.json", {"folder": folder.name, "num_timesteps": progress["num_timesteps"]})
    old = sorted(p for p in checkpoints.iterdir() if p.is_dir() and _CHECKPOINT_NAME.fullmatch(p.name) and p != folder)
    for stale in old[: max(0, len(old) - (keep - 1))]:
        shutil.rmtree(stale, ignore_errors=True)
    return folder


def is_intact(folder: Path) -> bool:
    """Whether ``folder`` holds every file of a snapshot (:data:`SNAPSHOT_FILES`)."""
    return all((folder / name).is_file() for name in SNAPSHOT_FILES)


def intact_checkpoints(run_dir: Path) -> list[Path]:
    """The complete checkpoint folders of a run, oldest first."""
    checkpoints = run_dir / "checkpoints"
    if not checkpoints.is_dir():
        return []
    return sorted(p for p in checkpoints.iterdir() if _CHECKPOINT_NAME.fullmatch(p.name) and is_intact(p))


def latest_checkpoint(run_dir: Path) -> Path | None:
    """The newest complete checkpoint of a run: the one ``checkpoints/latest.json`` names, or None.

    If ``latest.json`` is missing, or names a folder that is missing or incomplete, the newest complete
    checkpoint folder is used instead, with a warning.

    :param run_dir: the run folder
    :return: the checkpoint folder, or None if there is none
    :raises DamagedFileError: if ``latest.json`` is not valid JSON or lacks its ``folder`` entry
    """
    pointer = run_dir / "checkpoints" / "latest.json"
    if pointer.exists():
        try:
            data = read_json(pointer, keys=("folder",))
        except DamagedFileError as exc:
            raise DamagedFileError(pointer, f"{exc.problem}; delete it to fall back to the "
                                            "newest complete checkpoint") from exc
        named = run_dir / "checkpoints" / str(data["folder"])
        if is_intact(named):
            return named
        found = intact_checkpoints(run_dir)
        fallback = found[-1] if found else None
        _warn(f"{pointer} names {named}, which is missing or incomplete; "
              + (f"using the newest complete checkpoint {fallback}" if fallback else "no complete checkpoint left"))
        return fallback
    found = intact_checkpoints(run_dir)
    if found:
        _warn(f"{pointer} is missing; using the newest complete checkpoint {found[-1]}")
        return found[-1]
    return None


def read_progress(folder: Path) -> dict[str, Any]:
    """A snapshot's ``progress.json`` (``num_timesteps``, ``total_timesteps``, ``wall_s``).

    :raises DamagedFileError: naming the file if it is damaged
    """
    data = read_json(folder / "progress.json", keys=("num_timesteps",))
    if not isinstance(data["num_timesteps"], int) or data["num_timesteps"] < 0:
        raise DamagedFileError(folder / "progress.json", f"num_timesteps must be an integer >= 0, got "
                                                          f"{data['num_timesteps']!r}")
    return data


def load_vec_normalize(path: Path, venv: VecEnv | None = None) -> VecNormalize:
    """Read saved VecNormalize statistics (``vecnormalize.pkl``), optionally attached to ``venv``.

    :param path: the pickle written by ``VecNormalize.save``
    :param venv: the VecEnv to wrap (None: leave it detached, for its statistics only)
    :return: the VecNormalize
    :raises FileNotFoundError: if it does not exist
    :raises DamagedFileError: naming the file if it cannot be unpickled (e.g. truncated)
    """
    try:
        with open(path, "rb") as handle:
            vec_normalize = pickle.load(handle)  # the run's own file (SB3's VecNormalize.load does the same)
    except FileNotFoundError:
        raise FileNotFoundError(f"{path}: no such file") from None
    except Exception as exc:  # noqa: BLE001 (a truncated pickle raises EOFError, UnpicklingError, ValueError, …)
        raise DamagedFileError(path, f"cannot be unpickled, the file is damaged or truncated "
                                     f"({type(exc).__name__}: {exc})") from exc
    if not isinstance(vec_normalize, VecNormalize):
        raise DamagedFileError(path, f"holds a {type(vec_normalize).__name__}, not VecNormalize statistics")
    if venv is not None:
        vec_normalize.set_venv(venv)
    return vec_normalize


def load_model(algo_class: type[BaseAlgorithm], path: Path, **kwargs: Any) -> BaseAlgorithm:
    """``algo_class.load(path, **kwargs)`` with an error naming ``path`` if the archive is damaged.

    :param algo_class: PPO or A2C
    :param path: the ``model.zip``
    :param kwargs: passed to ``load`` (``env``, ``device``, …)
    :return: the model
    """
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such file")
    try:
        return algo_class.load(path, **kwargs)
    except (zipfile.BadZipFile, EOFError, KeyError, pickle.UnpicklingError, RuntimeError, ValueError,
            AssertionError) as exc:  # SB3 asserts "No data found in the saved file" when the zip is unreadable
        raise DamagedFileError(path, f"cannot be loaded, the file is damaged or truncated "
                                     f"({type(exc).__name__}: {exc})") from exc


def is_rllib_run(run_dir: str | os.PathLike[str]) -> bool:
    """Whether ``run_dir`` holds a run of ``python -m training.rllib`` (its ``config.json`` has an ``rllib`` entry).

    Here, not in :mod:`training.rllib`, so that ``training.evaluate`` can tell without importing Ray.
    """
    path = Path(run_dir) / "config.json"
    try:
        return isinstance(json.loads(path.read_text(encoding="utf-8")).get("rllib"), dict)
    except (OSError, ValueError, AttributeError):
        return False


def find_snapshot(run_dir: Path, which: str, marker: str, missing: str,
                  latest: Callable[[Path], Path | None] | None = None) -> Path:
    """The snapshot folder of a run for ``which`` = ``final``, ``latest`` (the newest complete checkpoint) or a
    path, checked to hold ``marker``.

    :param run_dir: the run folder
    :param which: ``final``, ``latest`` or a folder
    :param marker: the file a snapshot folder must hold
    :param missing: the error message when it does not (``{folder}`` is filled in)
    :param latest: how to find the newest checkpoint (default :func:`latest_checkpoint`)
    :raises FileNotFoundError: if there is no such snapshot
    """
    if which == "final":
        folder = run_dir / "final"
    elif which == "latest":
        found = (latest or latest_checkpoint)(run_dir)
        if found is None:
            raise FileNotFoundError(f"no complete checkpoint under {run_dir / 'checkpoints'}")
        folder = found
    else:
        folder = Path(which)
    if not (folder / marker).exists():
        raise FileNotFoundError(missing.format(folder=folder))
    return folder


class RunFolderError(Exception):
    """The output folder does not fit the request: it holds a run (and neither ``--resume`` nor ``--overwrite``
    was given), or ``--resume`` finds no run, no checkpoint, or a config that differs in a fixed field."""


def open_run_folder(output_dir: str, resume: bool, prepare: Callable[[Path], Any],
                    latest: Callable[[Path], Path | None]) -> tuple[Path, Path | None]:
    """Create the run folder, check it against the request (``prepare``), and find the checkpoint to resume.

    :param output_dir: the run folder
    :param resume: whether the run continues from its latest checkpoint
    :param prepare: the trainer's check of the folder (raises :class:`RunFolderError`)
    :param latest: the trainer's newest complete checkpoint
    :return: ``(run folder, checkpoint to resume or None)``
    :raises RunFolderError: ``resume`` and no complete checkpoint
    """
    run_dir = Path(output_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    prepare(run_dir)
    checkpoint = latest(run_dir) if resume else None
    if resume and checkpoint is None:
        raise RunFolderError(f"--resume: no complete checkpoint under {run_dir / 'checkpoints'}")
    return run_dir, checkpoint


def print_summary(summary: dict[str, Any], omit: tuple[str, ...] = ()) -> None:
    """Print a training summary as JSON lines: the summary (without ``evaluation`` and ``omit``), then the final
    evaluation if there was one."""
    from cnet_env import cli

    print(cli.dumps({k: v for k, v in summary.items() if k not in ("evaluation",) + omit}))
    if "evaluation" in summary:
        print(cli.dumps(summary["evaluation"]))
