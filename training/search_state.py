"""Reading, validating and writing the search's checkpoint (``checkpoints/search.json``), and stopping on
SIGINT/SIGTERM: the state handling of :mod:`training.search`, shared by :mod:`training.generalist`.

The checkpoint holds plain data (the reference, the slope and every generation's fitness values: see
:func:`training.search.train_search`). It is written atomically with a SHA-256 digest of its contents and the
version of cma (:func:`write_state`), and checked on load entry by entry (:func:`read_state`: types, shapes and
ranges, a :class:`~cnet_env.experiments.files.DamagedFileError` naming the file and the entry), against the run's
settings (:func:`check_state_inputs`) and against its digest (:func:`check_state_digest`), so that a changed seed
or an edited file is named as such; a replay that still differs is put down to cma or the trainer
(:func:`replay_culprit`). Inside :func:`deferred_stop`, a signal is recorded, so that the generation in progress
finishes and is saved first; in a phase that ``--resume`` redoes, and for a second signal, it stops the trainer at
once (:class:`Interrupted`). Either way the trainer exits with 128 + the signal's number (:data:`SIGNAL_EXIT_BASE`,
:func:`interrupted_summary`). :func:`stop_on_signal` is the SB3 and RLlib trainers' stop (a second signal ends the
process).
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import sys
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from cnet_env.experiments import files
from cnet_env.experiments.files import DamagedFileError
from cnet_env.theory.checks import check_reals
from training.hyperparameters import check_integer, check_real

__all__ = ["STATE_FILE", "STATE_FORMAT", "SIGNAL_EXIT_BASE", "CHECKPOINT_BOUND", "Interrupted", "StopRequests",
           "deferred_stop", "stop_on_signal", "interrupted_summary", "stopped_by_signal", "search_checkpoint",
           "checked_real", "checked_integer", "checked_array", "checked_record", "state_digest", "write_state",
           "check_state_inputs", "check_state_digest", "read_state", "replay_culprit", "check_fitness"]

#: The search's checkpoint, under ``checkpoints/``.
STATE_FILE = "search.json"
#: The version of the checkpoint's layout that this trainer writes and reads.
STATE_FORMAT = 2
#: A trainer stopped by a signal exits with this plus the signal's number.
SIGNAL_EXIT_BASE = 128


def search_checkpoint(run_dir: Path) -> Path | None:
    """The search's checkpoint in ``run_dir`` (``checkpoints/search.json``), or None."""
    path = run_dir / "checkpoints" / STATE_FILE
    return path if path.is_file() else None


class Interrupted(KeyboardInterrupt):
    """SIGINT or SIGTERM where the trainer stops at once (:func:`deferred_stop`): a phase that is redone on
    ``--resume`` rather than finished, or a second signal. A KeyboardInterrupt, so that the task runners
    (:func:`cnet_env.experiments.backends.run_tasks`) pass it on instead of retrying the task it came in.

    :param signum: the signal's number
    """

    def __init__(self, signum: int) -> None:
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


class StopRequests(list[int]):
    """The signals received inside :func:`deferred_stop` (empty until one arrives), and how the next one is met."""

    immediate: bool = False
    """Raise :class:`Interrupted` at once (a phase that is redone on resume); False: record the signal, so that
    the phase in progress (a generation) finishes and is saved first."""
    phase: str = ""
    """What the trainer is doing, for the message of an interruption."""
    saved: int = 0
    """Generations saved so far, for the summary of an interruption."""


@contextlib.contextmanager
def deferred_stop(immediate: bool = False) -> Iterator[StopRequests]:
    """Inside: SIGINT/SIGTERM are recorded, not raised, so that a search finishes and saves its generation before it
    stops; with :attr:`StopRequests.immediate` set, and for a second signal, :class:`Interrupted` is raised at once
    (nothing more saved). The handlers are restored on exit.

    :param immediate: the initial :attr:`StopRequests.immediate`
    :yield: the signals received so far (empty until one arrives)
    """
    stop = StopRequests()
    stop.immediate = immediate

    def request_stop(signum: int, frame: Any) -> None:  # noqa: ARG001
        if stop.immediate or stop:  # a phase that is redone, or a second signal: stop now
            raise Interrupted(signum)
        stop.append(signum)

    with _handling_signals(request_stop):
        yield stop


@contextlib.contextmanager
def stop_on_signal() -> Iterator[list[int]]:
    """Inside: SIGINT/SIGTERM are recorded (the trainer stops at its next step and saves a checkpoint); a second one
    ends the process at once, without a checkpoint. The handlers are restored on exit.

    :yield: the signals received (empty until one arrives)
    """
    stop: list[int] = []

    def request_stop(signum: int, frame: Any) -> None:  # noqa: ARG001
        if stop:  # a second signal: stop now, without a checkpoint
            signal.signal(signum, signal.SIG_DFL)
            os.kill(os.getpid(), signum)
            return
        stop.append(signum)

    with _handling_signals(request_stop):
        yield stop


@contextlib.contextmanager
def _handling_signals(handler: Any) -> Iterator[None]:
    """``handler`` for SIGINT and SIGTERM inside, the previous handlers restored on exit."""
    handlers = {sig: signal.signal(sig, handler) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for sig, previous in handlers.items():
            signal.signal(sig, previous)


def interrupted_summary(exc: KeyboardInterrupt, stop: StopRequests, saved: str) -> dict[str, Any]:
    """Print what an :class:`Interrupted` (or a plain KeyboardInterrupt: SIGINT) stopped, and the summary to return.

    :param exc: the interruption
    :param stop: the trainer's :class:`StopRequests` (its :attr:`~StopRequests.phase`)
    :param saved: what is saved and how to go on
    :return: ``{"interrupted": True, "signal", "exit_status": 128 + the signal's number, "phase"}``
    """
    signum = getattr(exc, "signum", signal.SIGINT)
    name = signal.Signals(signum).name
    print(f"interrupted by {name} during {stop.phase}: {saved}", file=sys.stderr)
    return {"interrupted": True, "signal": name, "exit_status": SIGNAL_EXIT_BASE + signum, "phase": stop.phase}


def stopped_by_signal(signum: int, saved: str, **summary: Any) -> dict[str, Any]:
    """Print that a signal stopped the trainer once it had saved its work (``saved``: what, where, how to go on).

    :return: ``{"interrupted": True, "signal", "exit_status": 128 + the signal's number, **summary}``
    """
    name = signal.Signals(signum).name
    print(f"interrupted by {name}: {saved}", file=sys.stderr)
    return {"interrupted": True, "signal": name, "exit_status": SIGNAL_EXIT_BASE + signum, **summary}


#: The largest magnitude a checkpoint's numbers may have (a cost, a fitness, a slope, a parameter): far beyond any
#: that a search produces, and small enough that sums and products of them stay finite (1e308 would overflow).
CHECKPOINT_BOUND = 1e12


def checked_real(path: Path, name: str, value: Any, **limits: Any) -> float:
    """A number of a checkpoint, checked (:func:`cnet_env.theory.checks.check_real`, at most
    :data:`CHECKPOINT_BOUND` in magnitude): a :class:`DamagedFileError` naming ``path`` and the entry."""
    limits = {"low": -CHECKPOINT_BOUND, "high": CHECKPOINT_BOUND, **limits}
    try:
        number = check_real(name, value, **limits)
    except (TypeError, ValueError) as exc:
        raise DamagedFileError(path, f"is damaged: {exc}") from None
    assert number is not None
    return number


def checked_integer(path: Path, name: str, value: Any, *, low: int, high: int | None = None) -> int:
    """An integer of a checkpoint, checked: a :class:`DamagedFileError` naming ``path`` and the entry."""
    try:
        return check_integer(name, value, low=low, high=high)
    except (TypeError, ValueError) as exc:
        raise DamagedFileError(path, f"is damaged: {exc}") from None


def checked_array(path: Path, name: str, value: Any, shape: tuple[int, ...], *, low: float = -CHECKPOINT_BOUND,
                  high: float = CHECKPOINT_BOUND) -> np.ndarray:
    """A (nested) list of numbers of a checkpoint, checked: finite JSON numbers only, regular
    (:func:`cnet_env.theory.checks.check_reals`), of ``shape`` (``-1``: any length) and in ``[low, high]``; a
    :class:`DamagedFileError` naming ``path`` and the entry otherwise."""
    try:
        array = np.asarray(check_reals(name, value, ndim=len(shape)), dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise DamagedFileError(path, f"is damaged: {exc}") from None
    if array.ndim != len(shape) or any(want not in (-1, got) for want, got in zip(shape, array.shape, strict=True)):
        expected = "(" + ", ".join("any" if n == -1 else str(n) for n in shape) + ")"
        raise DamagedFileError(path, f"is damaged: {name} must have shape {expected}, got {array.shape}")
    outside = array[(array < low) | (array > high)]
    if outside.size:
        raise DamagedFileError(path, f"is damaged: {name} must hold numbers in [{low:g}, {high:g}], got "
                                     f"{outside[:3].tolist()}")
    return array


def checked_record(path: Path, name: str, value: Any, keys: Sequence[str]) -> dict[str, Any]:
    """An object of a checkpoint with ``keys``: a :class:`DamagedFileError` naming ``path`` and the entry otherwise."""
    if not isinstance(value, dict):
        raise DamagedFileError(path, f"is damaged: {name} must be an object, got {type(value).__name__}")
    missing = [key for key in keys if key not in value]
    if missing:
        raise DamagedFileError(path, f"is damaged: {name} lacks the key(s) {missing}")
    return value


def state_digest(state: dict[str, Any]) -> str:
    """SHA-256 of a checkpoint's contents (all but its ``digest``), as the trainer wrote them: an edit after the
    write changes it, so that a replay that differs can be told from an edited file."""
    import hashlib

    body = {key: value for key, value in state.items() if key != "digest"}
    return hashlib.sha256(json.dumps(files.jsonable(body), sort_keys=True, allow_nan=False).encode()).hexdigest()


def write_state(path: Path, state: dict[str, Any]) -> None:
    """Write a checkpoint with its :func:`state_digest` (atomically: :func:`cnet_env.experiments.files.write_json`)."""
    import cma

    state["cma_version"] = str(cma.__version__)
    state["digest"] = state_digest(state)
    files.write_json(path, state)


def check_state_inputs(path: Path, state: dict[str, Any], settings: dict[str, Any], config_path: Path) -> None:
    """Refuse a checkpoint made with other inputs than the run asks for (a changed seed, population, …), naming the
    fields; a checkpoint of an earlier version, which recorded none, is not checked here (its replay still is).

    :raises DamagedFileError: naming ``path`` and the fields that differ
    """
    stored = state.get("settings")
    if stored is None:
        return
    if not isinstance(stored, dict):
        raise DamagedFileError(path, f"is damaged: settings must be an object, got {type(stored).__name__}")
    wanted = files.jsonable(settings)
    changed = sorted(key for key in set(wanted) | set(stored) if stored.get(key) != wanted.get(key))
    if changed:
        details = "; ".join(f"{key} {stored.get(key)!r} there, {wanted.get(key)!r} in {config_path}" for key in changed)
        raise DamagedFileError(path, f"was written by a run with other settings ({details}): the checkpoint belongs "
                                     "to another run, or it or the config was edited; restore the file, or start a "
                                     "new run in another --output-dir")


def check_state_digest(path: Path, state: dict[str, Any]) -> None:
    """Refuse a checkpoint edited after it was written (:func:`state_digest`; one of an earlier version records
    no digest).

    :raises DamagedFileError: naming ``path``
    """
    digest = state.get("digest")
    if digest is not None and digest != state_digest(state):
        raise DamagedFileError(path, "was edited after the trainer wrote it (its contents do not match its digest); "
                                     "restore the file, or start a new run in another --output-dir")


def read_state(path: Path, settings: dict[str, Any], config_path: Path) -> dict[str, Any]:
    """The search's checkpoint, checked entry by entry (:class:`DamagedFileError` naming the file and the entry),
    against the run's settings and its digest (:func:`check_state_inputs`)."""
    state = files.read_json(path, keys=("format", "reference", "slope", "generations", "knots_tau", "start_log_delta"))
    if state["format"] != STATE_FORMAT:
        raise DamagedFileError(path, f"has format {state['format']!r}; this version reads {STATE_FORMAT}")
    reference = checked_record(path, "reference", state["reference"],
                               ("backoff", "delta", "normalized_cost", "stderr", "load"))
    if reference["backoff"] is not None:
        checked_real(path, "reference.backoff", reference["backoff"], low=0.0)
    checked_real(path, "reference.delta", reference["delta"], low=0.0, low_open=True)
    checked_real(path, "reference.normalized_cost", reference["normalized_cost"], low=0.0)
    checked_real(path, "reference.stderr", reference["stderr"], low=0.0)
    checked_real(path, "reference.load", reference["load"], low=0.0)
    knots = checked_array(path, "knots_tau", state["knots_tau"], (-1,), low=0.0)
    if knots.size < 2 or knots[0] != 0.0 or not np.all(np.diff(knots) > 0):
        raise DamagedFileError(path, f"is damaged: knots_tau must be increasing from 0, with at least 2 knots, got "
                                     f"{knots.tolist()}")
    checked_real(path, "start_log_delta", state["start_log_delta"], low=-700.0, high=700.0)  # exp() stays finite
    # the price of load: negative (a higher load lowers the cost), as the search measured or fell back to
    checked_real(path, "slope", state["slope"], high=0.0, high_open=True)
    checked_real(path, "wall_s", state.get("wall_s", 0.0), low=0.0)
    checked_integer(path, "num_timesteps", state.get("num_timesteps", 0), low=0)
    if not isinstance(state["generations"], list):
        raise DamagedFileError(path, f"is damaged: generations must be a list, got "
                                     f"{type(state['generations']).__name__}")
    population, n_shape = int(settings["population"]), knots.size + 2
    for g, record in enumerate(state["generations"]):
        name = f"generations[{g}]"
        checked_record(path, name, record, ("candidates", "fitness", "log_delta", "mean_cost", "mean_load", "sigma"))
        checked_array(path, f"{name}.candidates", record["candidates"], (population, n_shape))
        checked_array(path, f"{name}.fitness", record["fitness"], (population,))
        checked_array(path, f"{name}.log_delta", record["log_delta"], (population,), low=-700.0, high=700.0)
        checked_real(path, f"{name}.mean_cost", record["mean_cost"], low=0.0)
        checked_real(path, f"{name}.mean_load", record["mean_load"], low=0.0)
        checked_real(path, f"{name}.sigma", record["sigma"], low=0.0, low_open=True)
    check_state_inputs(path, state, settings, config_path)
    check_state_digest(path, state)
    return state


def replay_culprit(cma_version: str | None) -> str:
    """What makes a replay with the same inputs differ: the cma version, where it changed, else this trainer."""
    import cma

    if cma_version is None:  # a checkpoint of an earlier version: no settings, digest or cma version recorded
        return (f"another version of cma (this is {cma.__version__}) or of this trainer wrote it, or it was edited "
                "(a checkpoint of an earlier version records no digest)")
    if cma_version != str(cma.__version__):
        return f"it was written with cma {cma_version}, this is cma {cma.__version__}"
    return f"it was written with this cma ({cma_version}) by another version of this trainer"


def check_fitness(fitness: np.ndarray, generation: int, cost: np.ndarray, load: np.ndarray) -> None:
    """Refuse a generation whose fitness is not finite before it reaches CMA-ES or the checkpoint (where JSON would
    keep it as ``null`` and the next resume fail).

    :raises FloatingPointError: naming the generation, the candidate and its cost and load
    """
    bad = np.flatnonzero(~np.isfinite(fitness))
    if bad.size:
        k = int(bad[0])
        raise FloatingPointError(f"generation {generation}: candidate {k} has fitness {fitness[k]} (cost {cost[k]}, "
                                 f"load {load[k]}); the generation is not saved, the search stops (a bug: please "
                                 "report it with the run's config.json)")
