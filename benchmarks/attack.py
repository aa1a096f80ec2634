"""Attack the command-line tools from outside: bad inputs, extreme loads, broken model folders, dead Ray addresses.

Each case runs one command in a fresh process under the limits of ``docs/reliability.md`` ("The attack, rerun", whose
table this prints) and is classified by what a user sees (:func:`run_case`): a ``clear error`` (exit code not 0, a
message, no traceback), an ``answer`` (exit code 0), or a bug: a ``traceback``, a ``hang``, ``out of memory``, or
``ran crafted code`` (a crafted pickle the case planted left :data:`CODE_RAN_MARKER`). Each case says which outcomes
it accepts (an extreme load may answer or refuse; a NaN learning rate must refuse).

Run ``python -m benchmarks.attack`` (a few minutes on 2 cores), ``--only evaluate`` for one group, ``--markdown``
for the table only. Cases that need an extra that is not installed (Ray) are listed as skipped.
"""

from __future__ import annotations

import contextlib
import importlib.util
import json
import os
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from benchmarks.common import REPO_ROOT
from cnet_env.experiments import cli
from cnet_env.policies.generalist import ConditionedThreshold
from training.search_state import state_digest

#: every case's limits: what "ends" means for the issue's must-show (60 s, 2 GiB of peak RSS)
WALL_LIMIT_S = 60.0
MEMORY_LIMIT_BYTES = 2 * 2**30
#: the child's address-space cap (RLIMIT_AS), 4× the memory limit: 8 GiB (numpy and torch reserve far more virtual
#: memory than they touch); lowered to the hard limit where the calling shell set a lower one
ADDRESS_SPACE_BYTES = 4 * MEMORY_LIMIT_BYTES
SHIPPED_MODEL = REPO_ROOT / "models" / "ppo_n2_aloha_load0.6"

ANSWER, CLEAR, TRACEBACK, HANG, OOM = "answer", "clear error", "traceback", "hang", "out of memory"


@dataclass
class Case:
    """One attack: a command (built in a scratch folder) and the outcomes it accepts."""

    group: str
    name: str
    build: Callable[[Path], list[str]]
    accepts: tuple[str, ...] = (CLEAR,)
    needs: str | None = None  # a module that must be importable, else the case is skipped
    extra_env: dict[str, str] = field(default_factory=dict)


@dataclass
class Outcome:
    case: Case
    verdict: str
    exit_code: int | None
    wall_s: float
    peak_rss_mb: float
    message: str

    @property
    def ok(self) -> bool:
        return self.verdict in self.case.accepts


def _evaluate(*args: str) -> Callable[[Path], list[str]]:
    return _module("baselines.evaluate", "--json", "--no-progress", *args)


def _et(*args: str) -> Callable[[Path], list[str]]:
    """``baselines.evaluate`` of ET on pure ALOHA, N = 2, ρ = 0.5, with ``args`` added."""
    return _evaluate("--policy", "et", "--mac", "aloha", "--n-agents", "2", "--rho", "0.5", *args)


def _train(*args: str) -> Callable[[Path], list[str]]:
    return _module("training.train", "--total-timesteps", "2048", "--torch-threads", "1", "--output-dir",
                   "{scratch}/run", *args)


def _rllib(*args: str) -> Callable[[Path], list[str]]:
    return _module("training.rllib", "--output-dir", "{scratch}/run", *args)


def _output_dir_is_a_file(trainer: str) -> Callable[[Path], list[str]]:
    return _module(trainer, "--output-dir", "{scratch}/file")


def _broken_model(mutate: Callable[[Path], None], name: str | None = None, *args: str) -> Callable[[Path], list[str]]:
    """``training.evaluate ARGS`` on a copy of a shipped model (``name``, default the PPO one), broken by ``mutate``
    (given the copy's ``final/``)."""
    def build(scratch: Path) -> list[str]:
        copy = scratch / "model"
        shutil.copytree(SHIPPED_MODEL if name is None else SHIPPED_MODEL.parent / name, copy)
        mutate(copy / "final")
        return [sys.executable, "-m", "training.evaluate", str(copy), "--json", "-", "--max-steps", "2000", *args]
    return build


def _remove(name: str) -> Callable[[Path], None]:
    def mutate(final: Path) -> None:
        for path in final.glob(name):
            path.unlink()
    return mutate


def _edit_json(name: str, edit: Callable[[dict], Any]) -> Callable[[Path], None]:
    """A mutation of a model's ``final/`` that edits its JSON file ``name`` (``../config.json``: the run's)."""
    def mutate(final: Path) -> None:
        path = final / name
        data = json.loads(path.read_text())
        edit(data)
        # json.dumps writes NaN for float("nan"), the way a careless writer would
        path.write_text(json.dumps(data))
    return mutate


def _truncate_model(final: Path) -> None:
    path = final / "model.zip"
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])


def _export_to_parent(scratch: Path) -> list[str]:
    """The export behind ``training.models export RUN .. --overwrite``, into a scratch models/ with a bystander file
    beside it (never the repository's own models/: before the fix this deleted the folder above it)."""
    (scratch / "models").mkdir()
    (scratch / "bystander.txt").write_text("must survive\n")
    code = ("import sys\nfrom training.models import export_run\ntry:\n"
            "    export_run(sys.argv[1], '..', models_dir=sys.argv[2], overwrite=True)\n"
            "except ValueError as error:\n    sys.exit(f'error: {error}')")
    return [sys.executable, "-c", code, str(SHIPPED_MODEL), str(scratch / "models")]


def _module(module: str, *args: str) -> Callable[[Path], list[str]]:
    """``python -m MODULE ARGS`` with ``{scratch}`` in an argument replaced by the scratch folder, which holds a
    file named ``file`` (for the cases that name a file where a folder is wanted)."""
    def build(scratch: Path) -> list[str]:
        (scratch / "file").write_text("not a folder\n")
        return [sys.executable, "-m", module, *(arg.format(scratch=scratch) for arg in args)]
    return build


def _topologies(*args: str) -> Callable[[Path], list[str]]:
    """``baselines.topologies`` writing into the scratch folder (never docs/, should a case run the study)."""
    return _module("baselines.topologies", "--out", "{scratch}/t.csv", "--figure-dir", "{scratch}", *args)


def _table(*args: str) -> Callable[[Path], list[str]]:
    """``training.generalist_table`` on the shipped generalist, one small cell unless told."""
    return _module("training.generalist_table", "generalist_aloha", "--n-agents", "2", "--loads", "0.5", *args)
class _RunsCode:
    """A pickle that creates a marker file when it is loaded: what a crafted model file can do."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self) -> tuple[object, tuple[Path]]:
        return (Path.touch, (self.marker,))


#: the file a crafted pickle creates if it runs: a case that leaves it has executed crafted code
CODE_RAN_MARKER = "crafted-code-ran"


def crafted_model_zip(source: Path, target: Path, marker: Path) -> Path:
    """A copy of SB3's ``model.zip`` at ``target`` whose ``ep_info_buffer`` is a crafted pickle that creates
    ``marker`` when SB3's ``load`` deserialises it (what a crafted model.zip can do)."""
    import base64
    import pickle
    import zipfile

    target.parent.mkdir(parents=True, exist_ok=True)
    with zipfile.ZipFile(source) as old, zipfile.ZipFile(target, "w") as new:
        for item in old.infolist():
            data = old.read(item.filename)
            if item.filename == "data":
                fields = json.loads(data)
                fields["ep_info_buffer"] = {":type:": "<class 'collections.deque'>",
                                            ":serialized:": base64.b64encode(pickle.dumps(_RunsCode(marker))).decode()}
                data = json.dumps(fields).encode()
            new.writestr(item, data)
    return target


def _scratch_models(scratch: Path, names: Sequence[str]) -> Path:
    """A models/ folder in ``scratch`` with copies of shipped triggers and their lines of the manifest."""
    shipped = SHIPPED_MODEL.parent
    root = scratch / "models"
    root.mkdir()
    for name in names:
        shutil.copytree(shipped / name, root / name)
    lines = [line for line in (shipped / "SHA256SUMS").read_text().splitlines()
             if line.partition("  ")[2].split("/")[0] in names]
    (root / "SHA256SUMS").write_text("".join(f"{line}\n" for line in lines))
    return root


def _with_models(root: Path, module: str, *args: str) -> list[str]:
    """``module.main(args)`` in a process whose training.manifest.MODELS_DIR is ``root`` (never the repository's)."""
    # earlier versions kept MODELS_DIR in training.models and bound it as export_run's default: those too, so that a
    # run against an older checkout (--repo) never writes into its models/
    code = ("import sys\nfrom pathlib import Path\nfrom training import models\nmodels.MODELS_DIR = Path(sys.argv[1])\n"
            "try:\n    from training import manifest\n    manifest.MODELS_DIR = models.MODELS_DIR\n"
            "except ImportError:\n    pass\n"
            "models.export_run.__defaults__ = (models.MODELS_DIR, *models.export_run.__defaults__[1:])\n"
            f"from {module} import main\nstatus = main(sys.argv[2:])\nsys.exit(status if isinstance(status, int) "
            "else 0)")
    return [sys.executable, "-c", code, str(root), *args]


def _linked_model(what: str, command: str = "evaluate") -> Callable[[Path], list[str]]:
    """The PPO trigger in a scratch models/ with ``what`` (``model.zip`` or ``folder``) replaced by a link to a
    crafted copy elsewhere, then loaded by ``training.evaluate`` or ``training.models rescore``."""
    def build(scratch: Path) -> list[str]:
        name = SHIPPED_MODEL.name
        folder = _scratch_models(scratch, [name]) / name
        elsewhere = scratch / "elsewhere"
        shutil.copytree(folder, elsewhere)
        crafted_model_zip(folder / "final" / "model.zip", elsewhere / "final" / "model.zip", scratch / CODE_RAN_MARKER)
        if what == "model.zip":
            (folder / "final" / "model.zip").unlink()
            (folder / "final" / "model.zip").symlink_to(elsewhere / "final" / "model.zip")
        else:
            shutil.rmtree(folder)
            folder.symlink_to(elsewhere)
        if command == "rescore":
            return _with_models(folder.parent, "training.models", "rescore", name)
        return _with_models(folder.parent, "training.evaluate", str(folder), "--json", "-", "--max-steps", "2000")
    return build


def _export_untrusted(scratch: Path) -> list[str]:
    """``training.models export RUN NAME`` (no --trust-pickle) of a run whose model.zip was never shipped."""
    root = _scratch_models(scratch, [])
    run = scratch / "run"
    shutil.copytree(SHIPPED_MODEL, run)
    model = run / "final" / "model.zip"
    model.write_bytes(model.read_bytes() + b"\0")
    return _with_models(root, "training.models", "export", str(run), "mine")


def _broken_rule(name: str, mutate: Callable[[dict], None], rule_file: str = "trigger.json",
                 *args: str) -> Callable[[Path], list[str]]:
    """``training.evaluate`` on a copy of the shipped searched trigger ``name`` whose ``final/RULE_FILE`` was
    edited by ``mutate`` (given the parsed JSON)."""
    return _broken_model(_edit_json(rule_file, mutate), name, *args)


def _set(key: str, value: Callable[[Any], Any]) -> Callable[[dict], None]:
    def mutate(data: dict) -> None:
        data[key] = value(data[key])
    return mutate


def _remove_config(final: Path) -> None:
    (final.parent / "config.json").unlink()


def _list_with_a_broken_folder(scratch: Path) -> list[str]:
    """``training.models list`` on a scratch models/ of two triggers, one with a damaged config.json."""
    root = _scratch_models(scratch, [SHIPPED_MODEL.name, "n2_aloha_load0.6"])
    (root / "n2_aloha_load0.6" / "config.json").write_text('{"train": ')
    return _with_models(root, "training.models", "list")
# trainers: issue 31 items 5, 6, 12: what the cases at the end of CASES build
#: The tiny search the checkpoint cases resume (its checkpoint is written by hand: no search runs in the build).
_SEARCH = dict(n_agents=2, target_load=0.5, population=4, copies_per_candidate=4, search_warmup_steps=50,
               search_measure_steps=300, generations=2)
#: The tiny generalist run the checkpoint cases resume.
_GENERALIST = dict(points_per_generation=2, population=4, copies_per_candidate=4, warmup_steps=40, measure_steps=200,
                   generations=2, warm_start="flat")


def _as_flags(values: dict[str, Any]) -> list[str]:
    """``{"n_agents": 2}`` -> ``["--n-agents", "2"]``."""
    return [text for key, value in values.items() for text in (f"--{key.replace('_', '-')}", str(value))]


_SEARCH_FLAGS = (*_as_flags(_SEARCH), "--no-progress-bar", "--no-eval-after")


def _search_checkpoint(edit: Callable[[dict], None], seed: int = 7) -> Callable[[Path], list[str]]:
    """``training.train --resume`` on a search folder whose checkpoint (as the trainer writes it, no generation yet,
    made with ``--seed 7``) is edited by ``edit``; the run's config.json has ``--seed seed``."""
    def build(scratch: Path) -> list[str]:
        from training.search import search_settings
        from training.train import _write_config
        from training.train_config import TrainConfig

        run = scratch / "run"
        (run / "checkpoints").mkdir(parents=True)
        flags = dict(**_SEARCH, output_dir=str(run))
        state = {"format": 2, "settings": search_settings(TrainConfig.from_flat(**flags, seed=7)),
                 "reference": {"backoff": 0.02, "delta": 0.55, "normalized_cost": 1.42, "stderr": 0.07, "load": 0.5},
                 "knots_tau": [0.0, 0.5, 1.0, 1.5, 2.0, 3.0, 4.5, 7.0], "start_log_delta": -0.6, "slope": -1.6,
                 "generations": [], "wall_s": 1.0, "num_timesteps": 0}
        state["digest"] = state_digest(state)
        edit(state)
        # json.dumps writes NaN for float("nan"), the way a careless writer would
        (run / "checkpoints" / "search.json").write_text(json.dumps(state))
        _write_config(TrainConfig.from_flat(**flags, seed=seed), run)
        return [sys.executable, "-m", "training.train", "--output-dir", str(run), "--resume", *_SEARCH_FLAGS,
                "--seed", str(seed)]
    return build


def _set_entry(key: str, value: object) -> Callable[[dict], None]:
    def edit(state: dict) -> None:
        state[key] = value
    return edit


def _generalist_checkpoint(edit: Callable[[dict], None], *flags: str) -> Callable[[Path], list[str]]:
    """``python -m training.generalist`` resuming a checkpoint of one recorded generation (as the trainer writes
    it), edited by ``edit``, with ``flags`` added to the command."""
    def build(scratch: Path) -> list[str]:
        from training.generalist import GeneralistConfig, draw_points, run_settings

        run = scratch / "run"
        (run / "checkpoints").mkdir(parents=True)
        cfg = GeneralistConfig(output_dir=str(run), **_GENERALIST)  # type: ignore[arg-type]
        start = ConditionedThreshold.flat([0.0, -0.5, 0.0, 0.0])
        record = {"points": [list(p) for p in draw_points(cfg, 0)],
                  "candidates": [[0.0] * start.shape_weights.size] * 4, "fitness": [0.4, 0.5, 0.6, 0.7],
                  "mean_cost": [1.5, 1.6], "mean_load": [0.5, 0.5], "mean_log_delta": [-0.6, -0.6],
                  "mean_point_fitness": [0.4, 0.4], "sigma": 0.05, "wall_s": 1.0}
        state = {"format": 1, "settings": run_settings(cfg), "start": start.to_json(), "generations": [record],
                 "wall_s": 1.0, "num_timesteps": 100}
        state["digest"] = state_digest(state)
        edit(state)
        (run / "checkpoints" / "generalist.json").write_text(json.dumps(state))
        settings = {f: getattr(cfg, f) for f in ("n_agents_range", "load_range", "seed")}
        (run / "config.json").write_text(json.dumps({"method": "generalist", "train": settings}))
        return [sys.executable, "-m", "training.generalist", "--output-dir", str(run), *_as_flags(_GENERALIST), *flags]
    return build


def _nan_generalist_fitness(state: dict) -> None:
    state["generations"][0]["fitness"][1] = float("nan")


CASES: tuple[Case, ...] = (
    # the event-by-event evaluator and the point builder at extreme loads and times
    *(Case("evaluate", f"{policy}/{mac} N={n} rho={rho}", _evaluate("--policy", policy, "--mac", mac, "--n-agents",
                                                                     n, "--rho", rho), (ANSWER, CLEAR))
      for policy, mac, n, rho in (("et", "aloha", "2", "5"), ("et", "bernoulli", "2", "5"),
                                  ("random", "aloha", "2", "5"), ("et", "aloha", "2", "50"),
                                  ("et", "bernoulli", "2", "50"), ("et", "aloha", "200", "5"),
                                  ("et", "aloha", "200", "50"))),
    Case("evaluate", "tau=1e-300", _et("--tau", "1e-300")),
    Case("evaluate", "tau=1e300", _et("--tau", "1e300")),
    Case("evaluate", "rho=nan", _evaluate("--policy", "et", "--mac", "aloha", "--n-agents", "2", "--rho", "nan")),
    Case("evaluate", "n-agents=1", _evaluate("--policy", "et", "--mac", "aloha", "--n-agents", "1", "--rho", "0.5")),
    Case("evaluate", "tt/tdma rho=1.5", _evaluate("--policy", "tt", "--mac", "tdma", "--n-agents", "2",
                                                  "--rho", "1.5")),
    # the trainers' configurations
    Case("train", "train --learning-rate nan", _train("--learning-rate", "nan"), needs="torch"),
    Case("train", "train --seed -1", _train("--seed", "-1"), needs="torch"),
    Case("train", "train --output-dir FILE", _output_dir_is_a_file("training.train"), needs="torch"),
    Case("train", "rllib --learning-rate nan", _rllib("--learning-rate", "nan"), needs="ray"),
    Case("train", "rllib --seed -1", _rllib("--seed", "-1"), needs="ray"),
    Case("train", "rllib --output-dir FILE", _output_dir_is_a_file("training.rllib"), needs="ray"),
    # model folders
    Case("models", "export RUN .. --overwrite", _export_to_parent, needs="torch"),
    *(Case("models", name, _broken_model(mutate), needs="torch") for name, mutate in (
        ("no vecnormalize statistics", _remove("vecnormalize*")), ("no decision.json", _remove("decision.json")),
        ("logit_offset NaN", _edit_json("decision.json", _set_entry("logit_offset", float("nan")))),
        ('logit_offset "abc"', _edit_json("decision.json", _set_entry("logit_offset", "abc"))),
        ("frame_stack 1 for a model trained with 8",
         _edit_json("../config.json", lambda config: config["train"].update(frame_stack=1))),
        ("truncated model.zip, no older checkpoint", _truncate_model))),
    # Ray addresses that do not answer
    Case("ray", "evaluate --ray-address 127.0.0.1:1", _et("0.6", "--backend", "ray", "--ray-address", "127.0.0.1:1"),
         needs="ray"),
    Case("ray", "rllib --ray-address 127.0.0.1:1", _rllib("--ray-address", "127.0.0.1:1"), needs="ray"),
    # cli: issue 31 items 9, 10, 11, 16 (inputs and output paths refused up front, sizes that cannot fit)
    Case("train", "search --target-load 1.5", _train("--target-load", "1.5"), needs="torch"),
    Case("train", "search --target-load 1e-300", _train("--target-load", "1e-300"), needs="torch"),
    Case("train", "sweep --target-loads 1.5", _module("training.sweep", "--target-loads", "1.5", "--output-dir",
                                                      "{scratch}/sweep"), needs="torch"),
    Case("train", "sb3_ppo --n-copies 1e9", _train("--algo", "sb3_ppo", "--n-copies", "1000000000"), needs="torch"),
    Case("train", "sb3_ppo --n-agents 1e8", _train("--algo", "sb3_ppo", "--n-agents", "100000000"), needs="torch"),
    Case("train", "ppo --ppo-copies 1e9", _train("--algo", "ppo", "--ppo-copies", "1000000000"), needs="torch"),
    Case("train", "generalist --output-dir FILE", _output_dir_is_a_file("training.generalist"), needs="cma"),
    Case("models", "searched rule --n-agents 1e6", _module("training.evaluate", "models/n2_aloha_load0.6",
                                                           "--n-agents", "1000000", "--json", "-"), needs="torch"),
    Case("models", "generalist --n-agents 1e6", _module("training.evaluate", "models/generalist_aloha", "--n-agents",
                                                        "1000000", "--target-load", "0.5", "--json", "-"),
         needs="torch"),
    Case("models", "evaluate --json DIR", _module("training.evaluate", "models/n2_aloha_load0.6", "--json",
                                                  "{scratch}"), needs="torch"),
    Case("models", "rescore --seed -1", _module("training.models", "rescore", "n2_aloha_load0.6", "--seed", "-1"),
         needs="torch"),
    Case("models", "rescore --json DIR", _module("training.models", "rescore", "n2_aloha_load0.6", "--json",
                                                 "{scratch}"), needs="torch"),
    *(Case("study", f"topologies {flag} {value}", _topologies(flag, value))
      for flag, value in (("--seed", "-1"), ("--n-copies", "0"), ("--steps", "0"), ("--warmup-steps", "-1"))),
    Case("study", "topologies --out DIR", _topologies("--out", "{scratch}")),
    Case("study", "topologies --figure-dir FILE", _topologies("--figure-dir", "{scratch}/file")),
    *(Case("study", f"generalist_table {flag} {value}", _table(flag, value), needs="torch")
      for flag, value in (("--seed", "-1"), ("--workers", "0"), ("--n-copies", "0"), ("--rel-stderr", "nan"),
                          ("--max-steps", "0"))),
    Case("study", "generalist_table --n-agents 1e6", _table("--n-agents", "1000000"), needs="torch"),
    Case("study", "generalist_table --cells-dir FILE", _table("--cells-dir", "{scratch}/file"), needs="torch"),
    Case("study", "plane with no folders", _module("training.plane")),
    # channels: issue 31 items 15, 22, 23 (the new --generalist-tt-only refuses a CSV it cannot redo, before any work)
    *(Case("topologies", f"--generalist-tt-only, {what}", _module(
        "baselines.topologies", "--generalist", "models/generalist_aloha", "--generalist-tt-only", "--generalist-out",
        out)) for what, out in (("no such CSV", "{scratch}/none.csv"), ("the CSV is a folder", "{scratch}"))),
    # models: issue 31 items 1, 2, 7, 8 (links in models/, export of a run never shipped, rule files, list)
    Case("models", "final/model.zip a link to a crafted zip", _linked_model("model.zip"), needs="torch"),
    Case("models", "trigger folder a link to a crafted copy", _linked_model("folder"), needs="torch"),
    Case("models", "rescore, model.zip a link to a crafted zip", _linked_model("model.zip", "rescore"),
         needs="torch"),
    Case("models", "untrusted run: export without --trust-pickle", _export_untrusted, needs="torch"),
    *(Case("models", f"trigger.json {key} {what}", _broken_rule("n2_aloha_load0.6", _set(key, value)))
      for key, what, value in (("log_factors", "one short", lambda v: v[:-1]),
                               ("log_factors", "one long", lambda v: [*v, 0.5]),
                               ("knots_tau", "one short", lambda v: v[:-1]), ("log_delta", "1e6", lambda v: 1e6),
                               ("log_delta", "true", lambda v: True), ("carry", "NaN", lambda v: float("nan")))),
    Case("models", "generalist.json a weight true",
         _broken_rule("generalist_aloha", _set("log_delta_weights", lambda v: [True, *v[1:]]), "generalist.json",
                      "--n-agents", "4", "--target-load", "0.5")),
    Case("models", "searched rule without config.json", _broken_model(_remove_config, "n2_aloha_load0.6")),
    Case("models", "run folder missing", _module("training.evaluate", "{scratch}/nowhere", "--json", "-")),
    Case("models", "list with a damaged config.json", _list_with_a_broken_folder),
    # trainers: issue 31 items 4-6, 12 (damaged and foreign checkpoints, resumes with other settings, dead Ray
    # addresses)
    *(Case("train", f"search --resume: {what}", _search_checkpoint(edit), needs="cma") for what, edit in (
        ("NaN slope", _set_entry("slope", float("nan"))), ("slope -1e308", _set_entry("slope", -1e308)),
        ("slope a string", _set_entry("slope", "steep")), ("num_timesteps -1", _set_entry("num_timesteps", -1)),
        ("generations an object", _set_entry("generations", {})),
        ("no reference", lambda state: state.pop("reference")),
        ("an edited number", _set_entry("start_log_delta", -0.7)))),
    Case("train", "search --resume with config.json's seed changed",
         _search_checkpoint(lambda state: None, seed=8), needs="cma"),
    Case("train", "generalist resume with another --n-agents-range",
         _generalist_checkpoint(lambda state: None, "--n-agents-range", "2", "8"), needs="cma"),
    Case("train", "generalist resume: NaN fitness", _generalist_checkpoint(_nan_generalist_fitness), needs="cma"),
    Case("train", "generalist resume: num_timesteps -1", _generalist_checkpoint(_set_entry("num_timesteps", -1)),
         needs="cma"),
    Case("train", "generalist --ray-address without --backend ray",
         _module("training.generalist", "--output-dir", "{scratch}/run", "--ray-address", "127.0.0.1:1"), needs="cma"),
    Case("ray", "search --search-ray-address 127.0.0.1:1",
         _module("training.train", "--output-dir", "{scratch}/run", *_SEARCH_FLAGS, "--search-backend", "ray",
                 "--search-ray-address", "127.0.0.1:1"), needs="ray"),
    Case("ray", "generalist --ray-address 127.0.0.1:1",
         _module("training.generalist", "--output-dir", "{scratch}/run", "--backend", "ray", "--ray-address",
                 "127.0.0.1:1"), needs="ray"),
    # paired: issue 31 items 18c, 20 (training.plane compares run folders, --workers at a time)
    Case("plane", "plane RUN --workers 0",
         lambda scratch: [sys.executable, "-m", "training.plane", str(SHIPPED_MODEL), "--workers", "0"],
         needs="torch"),
)


def address_space_cap() -> int:
    """The children's address-space cap: :data:`ADDRESS_SPACE_BYTES`, or the hard ``RLIMIT_AS`` where that is
    lower (a process may not raise its hard limit: asking for more fails in the child)."""
    hard = resource.getrlimit(resource.RLIMIT_AS)[1]
    return ADDRESS_SPACE_BYTES if hard == resource.RLIM_INFINITY else min(ADDRESS_SPACE_BYTES, hard)


def _limit_memory() -> None:  # pragma: no cover - runs in the child
    resource.setrlimit(resource.RLIMIT_AS, (address_space_cap(), resource.getrlimit(resource.RLIMIT_AS)[1]))


def run_case(case: Case) -> Outcome:
    """Run ``case`` in a scratch folder and classify what a user would see.

    The child's address space is capped at :func:`address_space_cap`, so a runaway allocation ends as a
    ``MemoryError`` instead of taking the machine; the memory limit itself is judged on the child's peak RSS.
    """
    if case.needs is not None and importlib.util.find_spec(case.needs) is None:
        return Outcome(case, f"skipped ({case.needs} not installed)", None, 0.0, float("nan"), "")
    with tempfile.TemporaryDirectory(prefix="cnet-attack-") as folder:
        logs, scratch = Path(folder), Path(folder) / "work"  # logs outside what the command may touch
        scratch.mkdir()
        command = case.build(scratch)
        env = {**os.environ, "PYTHONUNBUFFERED": "1", **case.extra_env}
        with open(logs / "stdout", "wb") as out, open(logs / "stderr", "wb") as err:
            start = time.perf_counter()
            process = subprocess.Popen(command, cwd=REPO_ROOT, env=env, stdout=out, stderr=err,
                                       stdin=subprocess.DEVNULL, preexec_fn=_limit_memory, start_new_session=True)
            status, usage, timed_out = 0, None, False
            while True:  # reap it ourselves: wait4 gives this child's own peak RSS
                pid, status, usage = os.wait4(process.pid, os.WNOHANG)
                if pid:
                    break
                if time.perf_counter() - start > WALL_LIMIT_S:
                    os.killpg(process.pid, 9)
                    _, status, usage = os.wait4(process.pid, 0)
                    timed_out = True
                    break
                time.sleep(0.05)
            wall = time.perf_counter() - start
            process.returncode = os.waitstatus_to_exitcode(status)
        with contextlib.suppress(ProcessLookupError):  # the process group: what a failed child left behind (Ray)
            os.killpg(process.pid, 9)
        text = (logs / "stderr").read_text(errors="replace")
        stdout = (logs / "stdout").read_text(errors="replace")
        bystander_lost = case.name.startswith("export") and not (scratch / "bystander.txt").exists()
        code_ran = (scratch / CODE_RAN_MARKER).exists()  # a crafted pickle of the case was executed
    peak_mb = usage.ru_maxrss / 1024 if usage is not None else float("nan")  # Linux: KiB
    if code_ran:
        verdict = "ran crafted code"
    elif bystander_lost:
        verdict = "deleted a bystander"
    elif timed_out:
        verdict = HANG
    elif "MemoryError" in text or peak_mb * 2**20 > MEMORY_LIMIT_BYTES:
        verdict = OOM
    elif "Traceback (most recent call last)" in text:
        verdict = TRACEBACK
    elif process.returncode == 0:
        verdict = ANSWER
    elif process.returncode < 0:
        verdict = f"killed by signal {-process.returncode}"
    else:
        verdict = CLEAR if text.strip() else "silent failure"
    lines = [stripped for line in text.splitlines() if (stripped := line.strip(" │╭╰─"))]
    message = next((line for line in reversed(lines) if "error" in line.lower() or "warning" in line.lower()),
                   lines[-1] if lines else stdout.strip()[:160])
    if verdict == ANSWER and stdout.lstrip().startswith("{"):
        record = json.loads(stdout)
        message = f"J = {record.get('normalized_cost')}, {message}" if "normalized_cost" in record else message
    return Outcome(case, verdict, process.returncode, wall, peak_mb, message[:160])


def markdown(outcomes: Sequence[Outcome]) -> str:
    """The table of ``docs/reliability.md``: one row a case, then the counts."""
    rows = ["| group | case | outcome | accepted | exit | wall (s) | peak RSS (MB) | what the user reads |",
            "|---|---|---|---|---|---|---|---|"]
    for o in outcomes:
        message = o.message.replace("|", "\\|")
        rows.append(f"| {o.case.group} | {o.case.name} | {o.verdict} | {'yes' if o.ok else '**no**'} | "
                    f"{'' if o.exit_code is None else o.exit_code} | {o.wall_s:.1f} | "
                    f"{'' if o.peak_rss_mb != o.peak_rss_mb else round(o.peak_rss_mb)} | {message} |")
    ran = [o for o in outcomes if not o.verdict.startswith("skipped")]
    counts = {verdict: sum(o.verdict == verdict for o in ran) for verdict in (ANSWER, CLEAR, TRACEBACK, HANG, OOM)}
    rows.append("")
    rows.append(f"{len(ran)} cases ran ({len(outcomes) - len(ran)} skipped): {sum(o.ok for o in ran)} as accepted; "
                + ", ".join(f"{n} {verdict}" for verdict, n in counts.items()) + ".")
    return "\n".join(rows)


@dataclass
class AttackArgs:
    """Run every case, print one line per case, then the markdown table of docs/reliability.md."""

    only: str | None = None
    """Comma-separated groups to run (default: all): evaluate, models, ray, study, train."""
    markdown: bool = False
    """Print only the table."""
    repo: str | None = None
    """Run the commands in another checkout (e.g. a git worktree of an older commit: before/after)."""


def main(argv: Sequence[str] | None = None) -> int:
    """Command-line entry point (``python -m benchmarks.attack``): 0 if every case is as accepted."""
    args = cli.parse(AttackArgs, argv, prog="python -m benchmarks.attack", description=__doc__.split("\n\n")[0])
    if args.repo is not None:  # `python -m` puts the working folder first on sys.path: that checkout's code runs
        global REPO_ROOT, SHIPPED_MODEL
        repo = Path(args.repo).resolve()
        REPO_ROOT, SHIPPED_MODEL = repo, repo / "models" / SHIPPED_MODEL.name
    groups = set(args.only.split(",")) if args.only else None
    print(f"limits per case: {WALL_LIMIT_S:g} s wall clock, {MEMORY_LIMIT_BYTES / 2**30:g} GiB peak RSS, address "
          f"space capped at {address_space_cap() / 2**30:.3g} GiB", flush=True)
    outcomes = []
    for case in CASES:
        if groups is not None and case.group not in groups:
            continue
        outcome = run_case(case)
        outcomes.append(outcome)
        if not args.markdown:
            print(f"{case.group:9s} {case.name:42s} {outcome.verdict:14s} {outcome.wall_s:6.1f} s  "
                  f"{outcome.peak_rss_mb:7.0f} MB  {outcome.message}", flush=True)
    print()
    print(markdown(outcomes))
    return 0 if all(o.ok or o.verdict.startswith("skipped") for o in outcomes) else 1


if __name__ == "__main__":
    sys.exit(main())
