"""The files of a run folder: snapshots (model, VecNormalize statistics, progress), checkpoints, and reading
them back with errors that name the damaged file.

A run folder (``training.train --output-dir``) holds ``config.json``, ``summary.json``, ``tb/``, ``final/`` and
``checkpoints/`` with ``step_<num_timesteps>/`` snapshots and ``latest.json`` naming the newest one. A snapshot
is written into a temporary sibling ``.tmp-<name>-…`` and renamed when complete, so an interruption leaves no
half-written snapshot under a final name, only a temporary folder that :func:`remove_partial_snapshots` clears
at the next start.

VecNormalize statistics are JSON (:func:`save_vec_normalize`; a ``vecnormalize.pkl`` of an earlier version is still
read), and :func:`check_trust` guards what loading unpickles (docs/reliability.md, "Loading a model runs code").
"""

from __future__ import annotations

import contextlib
import dataclasses
import errno
import fcntl
import math
import os
import pickle
import re
import shutil
import sys
import tempfile
import warnings
import zipfile
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any, TypeVar

import numpy as np
from gymnasium import spaces
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.running_mean_std import RunningMeanStd
from stable_baselines3.common.vec_env import VecEnv, VecNormalize

from cnet_env.experiments import cli, files
from cnet_env.experiments.cli import HIDDEN_CONFIG_FIELDS, config_kwargs
from cnet_env.experiments.files import DamagedFileError, read_json, write_json
from training import manifest

#: What marks a folder as holding a run (``training.train`` refuses to write over it without ``--overwrite``).
RUN_ARTEFACTS: tuple[str, ...] = ("config.json", "summary.json", "final", "checkpoints", "tb")
#: A snapshot's VecNormalize statistics and settings (JSON, :func:`save_vec_normalize`).
VEC_NORMALIZE_FILE = "vecnormalize.json"
#: The same as a pickle (``VecNormalize.save``), as snapshots of earlier versions have them; read only where no
#: :data:`VEC_NORMALIZE_FILE` is beside it.
LEGACY_VEC_NORMALIZE_FILE = "vecnormalize.pkl"
#: The files of a complete snapshot (one of an earlier version has :data:`LEGACY_VEC_NORMALIZE_FILE` instead of
#: :data:`VEC_NORMALIZE_FILE`).
SNAPSHOT_FILES: tuple[str, ...] = ("model.zip", VEC_NORMALIZE_FILE, "progress.json")
#: The version of :data:`VEC_NORMALIZE_FILE`'s layout.
_VEC_NORMALIZE_FORMAT = 1
#: Its flags and its positive numbers (VecNormalize's settings of those names).
_VEC_NORMALIZE_FLAGS = ("norm_obs", "norm_reward", "training")
_VEC_NORMALIZE_REALS = ("clip_obs", "clip_reward", "gamma", "epsilon")
#: Snapshot folders this process wrote (resolved): loading them back needs no warning.
_WRITTEN_HERE: set[Path] = set()
#: Run folders outside ``models/`` already warned about in this process.
_WARNED: set[Path] = set()
#: Prefix of the temporary folder a snapshot is written into.
TMP_PREFIX = ".tmp-"
_CHECKPOINT_NAME = re.compile(r"step_\d{12}")
#: Temporary folders of earlier versions (``tempfile.mkdtemp(prefix=name + ".")``): ``step_…012d.abc123``,
#: ``final.xyz``.
_OLD_TMP_NAME = re.compile(r"(step_\d{12}|final)\.[A-Za-z0-9_]+")
#: The lock file a trainer holds in its run folder while it runs (:func:`lock_run_folder`).
LOCK_FILE = ".lock"
#: The run folders this process has locked (resolved) and the open lock files that hold the locks.
_LOCKS: dict[Path, Any] = {}
#: A trainer's config (:func:`parse_resumable`).
Config = TypeVar("Config")


class UntrustedModelWarning(UserWarning):
    """A model is loaded from a folder that no manifest vouches for: its files can run code."""


def _warn(message: str) -> None:
    print(f"warning: {message}", file=sys.stderr, flush=True)


def checkpoint_name(num_timesteps: int) -> str:
    """Folder name of the checkpoint at ``num_timesteps`` (``step_000000001024``)."""
    return f"step_{int(num_timesteps):012d}"


def run_artefacts(run_dir: Path, names: Sequence[str] = RUN_ARTEFACTS) -> list[str]:
    """The entries of ``names`` (a trainer's artefacts, default :data:`RUN_ARTEFACTS`) present in ``run_dir``."""
    return [name for name in names if (run_dir / name).exists()]


def remove_run(run_dir: Path, names: Sequence[str] = RUN_ARTEFACTS) -> list[str]:
    """Delete a run's artefacts (``names``, default :data:`RUN_ARTEFACTS`) from ``run_dir``, leaving anything else.

    :param run_dir: the run folder
    :param names: the trainer's artefacts
    :return: the names removed
    """
    removed = run_artefacts(run_dir, names)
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


class RunFolderError(Exception):
    """The output folder does not fit the request: it holds a run (and neither ``--resume`` nor ``--overwrite``
    was given), or ``--resume`` finds no run, no checkpoint, or a config that differs in a fixed field."""


def check_resumed_config(cfg: Any, saved: Any, resumable: frozenset[str], config_path: Path) -> None:
    """Refuse a resumed run whose config (a dataclass with an ``env`` system) differs from the saved one in a field
    outside ``resumable`` or in its system.

    :raises RunFolderError: naming the fields that differ
    """
    changed = sorted(f.name for f in dataclasses.fields(cfg)
                     if f.name not in resumable | {"env"} and getattr(cfg, f.name) != getattr(saved, f.name))
    old_env, new_env = config_kwargs(saved.env), config_kwargs(cfg.env)
    changed += sorted(k for k in new_env if k not in HIDDEN_CONFIG_FIELDS and old_env.get(k) != new_env[k])
    if changed:
        raise RunFolderError(f"--resume: {changed} differ from the saved run's config ({config_path}); only "
                             f"{sorted(resumable)} may change")


def parse_resumable(config_class: type[Config], argv: list[str] | None, prog: str, description: str,
                    read_config: Callable[[Path], Config]) -> Config:
    """Parse a trainer's command line into ``config_class``; with ``--resume``, the saved config's values
    (``read_config(output_dir)``) are the defaults.

    :param config_class: the trainer's config dataclass
    :param argv: arguments (default ``sys.argv[1:]``)
    :param prog: the command's name
    :param description: its ``--help`` text
    :param read_config: reads the saved config of a run folder
    :raises RunFolderError: ``--resume`` without a saved ``config.json``
    """
    argv = list(sys.argv[1:] if argv is None else argv)
    cfg: Any = cli.parse(config_class, argv, prog=prog, description=description)
    if not cfg.resume:
        return cfg
    config_path = Path(cfg.output_dir) / "config.json"
    if not config_path.exists():
        raise RunFolderError(f"--resume: {config_path} does not exist, so {cfg.output_dir} holds no run to continue")
    return cli.parse(config_class, argv, prog=prog, description=description, default=read_config(Path(cfg.output_dir)))


class RunFolderLockedError(RunFolderError):
    """Another process is writing the run folder (it holds the folder's :data:`LOCK_FILE`)."""


def lock_run_folder(run_dir: Path) -> Path:
    """Lock a run folder for this process, so that a second trainer started on it stops instead of writing over it.

    An exclusive ``flock`` on ``run_dir/.lock``, held until the process ends: the kernel releases it when the process
    exits, however it ends (a crash or ``kill -9`` included), so a stale lock cannot outlive its holder. The same
    process may lock the same folder again (a resumed run in one session, the tests).

    :param run_dir: the run folder (it must exist)
    :return: the lock file
    :raises RunFolderLockedError: another process holds the lock (naming the folder and, where recorded, its pid)
    """
    key = run_dir.resolve()
    path = run_dir / LOCK_FILE
    held = _LOCKS.get(key)
    if held is not None:
        try:
            if os.stat(path).st_ino == os.fstat(held.fileno()).st_ino:
                return path
        except FileNotFoundError:  # the folder was removed and made again since: lock the new one
            pass
        held.close()
        del _LOCKS[key]
    handle = open(path, "a+", encoding="utf-8")  # noqa: SIM115 (kept open: the lock lives as long as the file)
    try:
        fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError as exc:
        handle.seek(0)
        holder = handle.read().strip()
        handle.close()
        if exc.errno not in (errno.EAGAIN, errno.EACCES, errno.EWOULDBLOCK):
            raise
        raise RunFolderLockedError(f"{run_dir} is in use by another run (process {holder or 'unknown'} holds "
                                   f"{path}): wait for it to end, or choose another --output-dir") from None
    handle.seek(0)
    handle.truncate()
    handle.write(f"{os.getpid()}\n")
    handle.flush()
    _LOCKS[key] = handle
    return path


@contextlib.contextmanager
def replaced_folder(folder: Path) -> Iterator[Path]:
    """Write a folder's new contents into a temporary sibling (:data:`TMP_PREFIX`) and put it in place of
    ``folder`` only when the body completes: an interruption leaves the old folder or none, never a half-written
    one under the name (:func:`remove_partial_snapshots` clears the temporary folder at the next start).

    :param folder: the folder to (re)write
    :yield: the temporary folder to write into
    """
    folder.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f"{TMP_PREFIX}{folder.name}-", dir=folder.parent))
    try:
        yield tmp
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    if folder.exists():
        shutil.rmtree(folder)
    tmp.replace(folder)


def save_snapshot(folder: Path, model: BaseAlgorithm, vec_normalize: VecNormalize, progress: dict[str, Any]) -> Path:
    """Save model, VecNormalize statistics and a progress JSON into ``folder``, atomically (:func:`replaced_folder`).

    :param folder: destination
    :param model: the SB3 model
    :param vec_normalize: its VecNormalize wrapper
    :param progress: JSON-ready progress record (num_timesteps, wall time, …)
    :return: ``folder``
    """
    with replaced_folder(folder) as tmp:
        model.save(tmp / "model.zip")
        save_vec_normalize(vec_normalize, tmp / VEC_NORMALIZE_FILE)
        write_json(tmp / "progress.json", progress)
    _WRITTEN_HERE.add(folder.resolve())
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


def snapshot_problem(folder: Path) -> str | None:
    """What makes ``folder`` no complete snapshot: a file of :data:`SNAPSHOT_FILES` missing, or a ``model.zip``
    that is no readable zip archive (e.g. truncated: its members' checksums are checked); None if it is one."""
    missing = [name for name in SNAPSHOT_FILES if not (folder / name).is_file()
               and not (name == VEC_NORMALIZE_FILE and (folder / LEGACY_VEC_NORMALIZE_FILE).is_file())]
    if missing:
        return f"{', '.join(missing)} missing"
    try:
        with zipfile.ZipFile(folder / "model.zip") as archive:
            bad = archive.testzip()
            names = set(archive.namelist())
    except (zipfile.BadZipFile, OSError, EOFError) as exc:
        return f"model.zip is damaged or truncated ({exc})"
    if bad is not None:
        return f"model.zip is damaged ({bad} fails its checksum)"
    # a truncated archive can still open: at the directory of the zip that torch wrote inside it (policy.pth)
    missing_members = sorted({"data", "policy.pth"} - names)
    return f"model.zip is damaged or truncated (no {', '.join(missing_members)} in it)" if missing_members else None


def is_intact(folder: Path) -> bool:
    """Whether ``folder`` is a complete snapshot (:func:`snapshot_problem`)."""
    return snapshot_problem(folder) is None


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
        problem = snapshot_problem(named) if named.is_dir() else "no such folder"
        if problem is None:
            return named
        found = intact_checkpoints(run_dir)
        fallback = found[-1] if found else None
        _warn(f"{pointer} names {named}, which is missing or incomplete ({problem}); "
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


def space_shape(space: spaces.Space) -> tuple[int, ...]:
    """The shape of an observation space (Gymnasium types it optional, for spaces that have none)."""
    if space.shape is None:
        raise TypeError(f"a {type(space).__name__} space has no shape")
    return space.shape


def obs_statistics(vec_normalize: VecNormalize) -> RunningMeanStd:
    """VecNormalize's observation statistics: one :class:`RunningMeanStd` (SB3 keeps one per key for a Dict
    space, which no environment of this package has)."""
    stats = vec_normalize.obs_rms
    if not isinstance(stats, RunningMeanStd):
        raise TypeError("observation statistics per key (a Dict space) are not supported")
    return stats


def save_vec_normalize(vec_normalize: VecNormalize, path: Path) -> Path:
    """Write VecNormalize's statistics and settings as JSON (:data:`VEC_NORMALIZE_FILE`); the floats read back exactly.

    :param vec_normalize: the wrapper
    :param path: the file
    :return: ``path``
    """
    def rms(stats: RunningMeanStd) -> dict[str, Any]:
        return {"mean": np.asarray(stats.mean, dtype=np.float64).tolist(),
                "var": np.asarray(stats.var, dtype=np.float64).tolist(), "count": float(stats.count)}

    record: dict[str, Any] = {"format": _VEC_NORMALIZE_FORMAT, "num_envs": int(vec_normalize.num_envs),
                              "obs_shape": list(space_shape(vec_normalize.observation_space)),
                              **{key: bool(getattr(vec_normalize, key)) for key in _VEC_NORMALIZE_FLAGS},
                              **{key: float(getattr(vec_normalize, key)) for key in _VEC_NORMALIZE_REALS},
                              "ret_rms": rms(vec_normalize.ret_rms)}
    if vec_normalize.norm_obs:  # SB3 keeps observation statistics only then
        record["obs_rms"] = rms(obs_statistics(vec_normalize))
    return write_json(path, record)


def _read_vec_normalize_json(path: Path) -> dict[str, Any]:
    """The settings and statistics of a :data:`VEC_NORMALIZE_FILE`, checked (types, shapes, finite values)."""
    data = read_json(path, keys=("format", "num_envs", "obs_shape", *_VEC_NORMALIZE_FLAGS, *_VEC_NORMALIZE_REALS,
                                 "ret_rms"))
    if data["format"] != _VEC_NORMALIZE_FORMAT:
        raise DamagedFileError(path, f"format must be {_VEC_NORMALIZE_FORMAT}, got {data['format']!r}")
    for key in _VEC_NORMALIZE_FLAGS:
        if not isinstance(data[key], bool):
            raise DamagedFileError(path, f"{key} must be true or false, got {data[key]!r}")
    for key in _VEC_NORMALIZE_REALS:
        value = data[key]
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not (math.isfinite(value) and value > 0):
            raise DamagedFileError(path, f"{key} must be a finite number > 0, got {value!r}")
    shape = data["obs_shape"]
    if not (isinstance(data["num_envs"], int) and data["num_envs"] >= 1 and isinstance(shape, list)
            and all(isinstance(n, int) and not isinstance(n, bool) and n >= 1 for n in shape)):
        raise DamagedFileError(path, f"num_envs must be an integer >= 1 and obs_shape a list of integers >= 1, got "
                                     f"{data['num_envs']!r} and {shape!r}")

    def rms(key: str, expected: tuple[int, ...]) -> RunningMeanStd:
        entry = data.get(key)
        if not isinstance(entry, dict) or not {"mean", "var", "count"} <= set(entry):
            raise DamagedFileError(path, f"{key} must be an object with mean, var and count")
        try:
            mean = np.asarray(entry["mean"], dtype=np.float64)
            var = np.asarray(entry["var"], dtype=np.float64)
            count = float(entry["count"])
        except (TypeError, ValueError) as exc:
            raise DamagedFileError(path, f"{key} must hold numbers ({exc})") from exc
        if mean.shape != expected or var.shape != expected:
            raise DamagedFileError(path, f"{key}.mean and .var must have shape {list(expected)}, got "
                                         f"{list(mean.shape)} and {list(var.shape)}")
        if not (np.isfinite(mean).all() and np.isfinite(var).all() and (var >= 0).all() and count > 0):
            raise DamagedFileError(path, f"{key}: mean and var must be finite, var >= 0 and count > 0")
        stats = RunningMeanStd(shape=expected)
        stats.mean, stats.var, stats.count = mean, var, count
        return stats

    data["ret_rms"] = rms("ret_rms", ())
    if data["norm_obs"]:
        data["obs_rms"] = rms("obs_rms", tuple(shape))
    return data


def _vec_normalize_from_json(path: Path, venv: VecEnv | None) -> VecNormalize:
    """A VecNormalize with the statistics of a :data:`VEC_NORMALIZE_FILE` (attached to ``venv``, or detached
    as ``pickle.load`` leaves one: statistics and settings only, until ``set_venv``)."""
    data = _read_vec_normalize_json(path)
    settings = {key: data[key] for key in _VEC_NORMALIZE_FLAGS + _VEC_NORMALIZE_REALS}
    stats: dict[str, Any] = {key: data[key] for key in ("obs_rms", "ret_rms") if key in data}
    if venv is not None:
        if data["norm_obs"] and space_shape(venv.observation_space) != tuple(data["obs_shape"]):
            raise DamagedFileError(path, f"holds statistics of observations of shape {data['obs_shape']}, the "
                                         f"environment's are {list(space_shape(venv.observation_space))}")
        vec_normalize = VecNormalize(venv, **settings)
        vec_normalize.__dict__.update(stats)
        return vec_normalize
    # what VecNormalize.__getstate__ keeps, and what it drops (so that it can be pickled again); the spaces'
    # bounds are not needed by anything that reads the statistics
    n = data["num_envs"]
    box = spaces.Box(-np.inf, np.inf, tuple(data["obs_shape"]), np.float32)
    state: dict[str, Any] = {"num_envs": n, "observation_space": box,
                             "action_space": spaces.Discrete(2), "reset_infos": [{} for _ in range(n)],
                             "_seeds": [None] * n, "_options": [{} for _ in range(n)], "render_mode": None,
                             "metadata": {"render_modes": []}, "norm_obs_keys": None, "class_attributes": {},
                             "returns": np.zeros(n), **settings, **stats}
    vec_normalize = VecNormalize.__new__(VecNormalize)
    vec_normalize.__setstate__(state)
    return vec_normalize


def vec_normalize_path(folder: Path) -> Path:
    """A snapshot's statistics file: :data:`VEC_NORMALIZE_FILE`, or :data:`LEGACY_VEC_NORMALIZE_FILE` where a
    snapshot of an earlier version has only that.

    :raises FileNotFoundError: naming both if there is neither
    """
    path = folder / VEC_NORMALIZE_FILE
    if path.is_file():
        return path
    legacy = folder / LEGACY_VEC_NORMALIZE_FILE
    if legacy.is_file():
        return legacy
    raise FileNotFoundError(f"{path}: no such file (nor {LEGACY_VEC_NORMALIZE_FILE}, as earlier versions wrote): "
                            "the observation statistics the network was trained with are missing, without them its "
                            "inputs are wrong; restore the file from the run")


def load_vec_normalize(path: Path, venv: VecEnv | None = None) -> VecNormalize:
    """Read saved VecNormalize statistics, optionally attached to ``venv``.

    :param path: a snapshot folder (its :func:`vec_normalize_path`), or the file itself: a
        :data:`VEC_NORMALIZE_FILE`, or a pickle written by ``VecNormalize.save`` (which unpickling runs: only one
        that :func:`check_trust` has passed)
    :param venv: the VecEnv to wrap (None: leave it detached, for its statistics only)
    :return: the VecNormalize
    :raises FileNotFoundError: if it does not exist
    :raises DamagedFileError: naming the file if it cannot be read (e.g. truncated) or does not fit ``venv``
    """
    path = Path(path)
    if path.is_dir():
        path = vec_normalize_path(path)
    if path.suffix == ".json":
        return _vec_normalize_from_json(path, venv)
    try:
        with open(path, "rb") as handle:
            vec_normalize = pickle.load(handle)  # a run of an earlier version (SB3's VecNormalize.load does the same)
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


def check_trust(run_dir: Path, files: Sequence[Path]) -> None:
    """Before a run's files are loaded (which runs code from ``model.zip`` and from a pickle): files of a shipped
    trigger (in ``models/``) must match ``models/SHA256SUMS``; a run elsewhere, which this process did not write
    itself, gets one :class:`UntrustedModelWarning` per process.

    :param run_dir: the run folder (named in the warning)
    :param files: the files about to be read (each is hashed once)
    :raises training.manifest.UntrustedModelError: naming a file of ``models/`` that is not listed or differs
    """
    shipped = [path for path in files if manifest.is_shipped(path)]
    manifest.verify_files(shipped)
    others = [path for path in files if path not in shipped and path.exists()]
    if not others or all(path.resolve().parent in _WRITTEN_HERE for path in others if path.parent != run_dir):
        return
    key = run_dir.resolve()
    if key not in _WARNED:
        _WARNED.add(key)
        warnings.warn(f"{run_dir} is not a shipped trigger (models/SHA256SUMS does not list it): loading its model "
                      "runs code from its files (SB3's model.zip, a vecnormalize.pkl of an earlier version and "
                      "RLlib's checkpoints are unpickled); load only runs you made or trust", UntrustedModelWarning,
                      stacklevel=3)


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


def check_run_folder(run_dir: str | os.PathLike[str]) -> Path:
    """Refuse what cannot be a run folder before a loader looks for its snapshot (which would report a missing
    folder or ``config.json`` as a missing ``model.zip``).

    :param run_dir: the run folder
    :return: it, as a path
    :raises FileNotFoundError: naming the missing folder, or its missing ``config.json``
    """
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise FileNotFoundError(f"{run_dir}: {'not a folder' if run_dir.exists() else 'no such folder'}; give a run "
                                "folder (of training.train, training.rllib or training.generalist) or a trigger "
                                "folder of models/ (python -m training.models list)")
    if not (run_dir / "config.json").is_file():
        raise FileNotFoundError(f"{run_dir / 'config.json'}: no such file; every run folder holds the config it was "
                                "trained with, and its model cannot be read without it (restore the file, or the "
                                "whole folder if it is a partial copy)")
    return run_dir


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


def open_run_folder(output_dir: str, resume: bool, prepare: Callable[[Path], Any],
                    latest: Callable[[Path], Path | None]) -> tuple[Path, Path | None]:
    """Create the run folder, check it against the request (``prepare``), and find the checkpoint to resume.

    :param output_dir: the run folder
    :param resume: whether the run continues from its latest checkpoint
    :param prepare: the trainer's check of the folder (raises :class:`RunFolderError`)
    :param latest: the trainer's newest complete checkpoint
    :return: ``(run folder, checkpoint to resume or None)``
    :raises RunFolderError: ``resume`` and no complete checkpoint; ``output_dir`` is a file or cannot be created;
        another process runs in it (:func:`lock_run_folder`)
    """
    run_dir = Path(output_dir)
    if run_dir.exists() and not run_dir.is_dir():
        raise RunFolderError(f"--output-dir {output_dir} is a file, not a folder: choose a folder for the run")
    try:
        run_dir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:  # a file on the way (NotADirectoryError), no permission, ...
        raise RunFolderError(f"--output-dir {output_dir}: cannot create the run folder ({exc})") from exc
    lock_run_folder(run_dir)  # before prepare, which may clear the folder (--overwrite)
    prepare(run_dir)
    checkpoint = latest(run_dir) if resume else None
    if resume and checkpoint is None:
        raise RunFolderError(f"--resume: no complete checkpoint under {run_dir / 'checkpoints'}")
    return run_dir, checkpoint


def print_summary(summary: dict[str, Any], omit: tuple[str, ...] = ()) -> None:
    """Print a training summary as JSON lines: the summary (without ``evaluation`` and ``omit``), then the final
    evaluation if there was one."""
    print(files.dumps({k: v for k, v in summary.items() if k not in ("evaluation",) + omit}))
    if "evaluation" in summary:
        print(files.dumps(summary["evaluation"]))
