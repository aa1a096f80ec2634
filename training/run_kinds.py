"""The kinds of trained run, in one table: :data:`RUN_KINDS` says, per kind, how its folder is recognised (the
method its ``config.json`` records), which files of ``final/`` hold what it trained and how it is read back.
:func:`load_trained` reads a run of any kind with it, :mod:`training.models` lists, exports and loads the shipped
triggers with it, and :mod:`training.evaluate` scores what it loads: adding a kind of run is a row here (and its
loader).
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from cnet_env.experiments.files import DamagedFileError
from training.benchmarl_scorer import load_benchmarl_run
from training.checkpoints import check_run_folder
from training.generalist import load_generalist_run
from training.ppo_run import load_ppo_run
from training.rllib_scorer import load_rllib_run
from training.sb3_run import load_run
from training.search import load_search_run
from training.train_config import read_run_config
from training.trained_run import TrainedRun


@dataclass(frozen=True)
class RunKind:
    """One kind of trained run.

    :param name: the kind, as the record's ``trainer`` names it (:attr:`training.trained_run.TrainedRun.trainer`)
    :param methods: the methods its ``config.json`` records (:func:`run_method`)
    :param files: the files of ``final/`` that hold what it trained, the first the one a snapshot must have (an
        export ships them; empty: not exported into ``models/``)
    :param load: its loader, ``load(run_dir, which)``
    """

    name: str
    methods: tuple[str, ...]
    files: tuple[str, ...]
    load: Callable[[Path, str], TrainedRun]


#: Every kind of run; a folder whose method none lists is read as SB3's (whose loader names what is wrong with it).
RUN_KINDS: tuple[RunKind, ...] = (
    RunKind("sb3", ("sb3_ppo", "a2c"), ("model.zip", "vecnormalize.json"), load_run),
    RunKind("search", ("search",), ("trigger.json",), load_search_run),
    RunKind("ppo", ("ppo",), ("trigger.json",), load_ppo_run),
    RunKind("generalist", ("generalist",), ("generalist.json",), load_generalist_run),
    RunKind("rllib", ("rllib",), (), load_rllib_run),
    RunKind("benchmarl", ("benchmarl",), (), load_benchmarl_run),
)


def run_method(run_dir: str | os.PathLike[str]) -> str | None:
    """The method a run folder's ``config.json`` records: ``rllib`` or ``benchmarl`` for a run of
    :mod:`training.rllib` or :mod:`training.benchmarl` (an entry of that name), ``generalist`` for one of
    :mod:`training.generalist`, else :mod:`training.train`'s ``--algo`` (``sb3_ppo``, ``a2c``, ``search``,
    ``ppo``); ``None`` where the file cannot be read as one."""
    path = Path(run_dir) / "config.json"
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    if not isinstance(data, dict):
        return None
    for trainer in ("rllib", "benchmarl"):  # their trainers' own config records
        if isinstance(data.get(trainer), dict):
            return trainer
    if data.get("method") == "generalist":
        return "generalist"
    try:
        return read_run_config(Path(run_dir)).method
    except (OSError, ValueError, TypeError, DamagedFileError):
        return None


def run_kind(run_dir: str | os.PathLike[str]) -> RunKind:
    """The kind of the run in ``run_dir`` (SB3's where ``config.json`` names none: its loader reports why)."""
    method = run_method(run_dir)
    return next((kind for kind in RUN_KINDS if method in kind.methods), RUN_KINDS[0])


def load_trained(run_dir: str | os.PathLike[str], which: str = "final") -> TrainedRun:
    """Load a run of any kind with its loader in :data:`RUN_KINDS` (RLlib's needs RLlib installed).

    :param run_dir: the run folder
    :param which: ``final``, ``latest`` or a snapshot path
    :return: the loaded run
    :raises FileNotFoundError: no such folder, no ``config.json`` there (:func:`check_run_folder`), or no snapshot
    """
    run_dir = check_run_folder(run_dir)
    return run_kind(run_dir).load(run_dir, which)
