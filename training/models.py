"""The trained triggers shipped in ``models/``: list them, load one as a policy, export a run into the folder.

Each shipped trigger is a trimmed run folder of :mod:`training.train` (``config.json``, ``summary.json`` and
``final/`` with the SB3 model, its VecNormalize statistics, its progress, the calibrated decision offset and the
final evaluation; no checkpoints, no TensorBoard logs), so every command that reads a run reads it::

    python -m training.models list
    python -m training.evaluate models/n2_aloha_load0.6 --compare --json -
    python -m training.models export runs/plane/n2/load_0.6 n2_aloha_load0.6      # how the folder was made

and from Python::

    from training.models import load_trigger
    policy, config = load_trigger("n2_aloha_load0.6")
    cnet_env.evaluation.evaluate(policy, config)
"""

from __future__ import annotations

import dataclasses
import shutil
import sys
from pathlib import Path
from typing import Annotated

import tyro

from cnet_env import cli
from cnet_env.config import ConsensusConfig

__all__ = ["MODELS_DIR", "SHIPPED_FILES", "model_path", "list_models", "load_trigger", "export_run", "main"]

PROG = "python -m training.models"
#: The folder of the shipped triggers (beside ``training/`` in a clone or an editable install).
MODELS_DIR = Path(__file__).resolve().parent.parent / "models"
#: The files of a run that a shipped trigger keeps (``final/decision.json`` only where the run has one).
SHIPPED_FILES: tuple[str, ...] = (
    "config.json",
    "summary.json",
    "final/model.zip",
    "final/vecnormalize.pkl",
    "final/progress.json",
    "final/decision.json",
    "final/evaluation.json",
)
_REQUIRED = ("config.json", "final/model.zip", "final/vecnormalize.pkl", "final/progress.json")


def model_path(name: str | Path) -> Path:
    """The folder of a shipped trigger (a name in :data:`MODELS_DIR`) or of any run folder given as a path.

    :raises FileNotFoundError: naming the shipped triggers if there is no such folder
    """
    path = Path(name)
    if path.is_dir():
        return path
    shipped = MODELS_DIR / str(name)
    if shipped.is_dir():
        return shipped
    raise FileNotFoundError(f"no trained trigger {str(name)!r}: not a folder, and not one of {list_models()} in "
                            f"{MODELS_DIR}")


def list_models() -> list[str]:
    """The names of the shipped triggers (folders of :data:`MODELS_DIR` with a ``config.json``)."""
    if not MODELS_DIR.is_dir():
        return []
    return sorted(p.name for p in MODELS_DIR.iterdir() if (p / "config.json").is_file())


def load_trigger(name: str | Path, deterministic: bool = True):  # -> tuple[SB3BatchedPolicy, ConsensusConfig]
    """A shipped (or any) trained trigger as a :class:`~cnet_env.evaluation.BatchedPolicy`, with its system.

    :param name: a name of :func:`list_models` or a run folder
    :param deterministic: deterministic actions (the calibrated decision) or sampled ones
    :return: ``(policy, config)``: the policy for :func:`cnet_env.evaluation.evaluate` and the system it was
        trained on
    """
    from training.evaluate import SB3BatchedPolicy, load_run

    run = load_run(model_path(name), "final")
    return SB3BatchedPolicy.from_run(run, deterministic), run.env_config


def export_run(run_dir: str | Path, name: str, models_dir: str | Path = MODELS_DIR, overwrite: bool = False) -> Path:
    """Copy the files of :data:`SHIPPED_FILES` of a finished run into ``models_dir/name``.

    :param run_dir: a finished run of :mod:`training.train`
    :param name: the trigger's name (a folder name)
    :param models_dir: where shipped triggers live
    :param overwrite: replace an existing trigger of that name
    :return: the new folder
    :raises FileNotFoundError: if the run lacks a required file (named)
    :raises FileExistsError: if the trigger exists and ``overwrite`` is False
    """
    source = Path(run_dir)
    if not name or Path(name).name != name:
        raise ValueError(f"name must be a plain folder name, got {name!r}")
    missing = [f for f in _REQUIRED if not (source / f).is_file()]
    if missing:
        raise FileNotFoundError(f"{source} is not a finished run: {', '.join(missing)} missing")
    target = Path(models_dir) / name
    if target.exists():
        if not overwrite:
            raise FileExistsError(f"{target} exists; pass --overwrite to replace it")
        shutil.rmtree(target)
    for relative in SHIPPED_FILES:
        if (source / relative).is_file():
            (target / relative).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(source / relative, target / relative)
    return target


@dataclasses.dataclass
class ListArgs:
    """List the shipped triggers with their system and final evaluation."""


@dataclasses.dataclass
class ExportArgs:
    """Copy a finished run's model, statistics, calibration and evaluation into models/NAME."""

    run_dir: Annotated[str, tyro.conf.Positional, tyro.conf.arg(metavar="RUN_DIR")]
    """A finished run of training.train."""
    name: Annotated[str, tyro.conf.Positional, tyro.conf.arg(metavar="NAME")]
    """The trigger's folder name under models/."""
    overwrite: bool = False
    """Replace a trigger of that name."""


def _describe(name: str) -> str:
    folder = MODELS_DIR / name
    data = cli.read_json(folder / "config.json", keys=("train",))["train"]
    env = ConsensusConfig.from_kwargs(**data["env"])
    line = f"{name:<24} N={env.n_agents} {env.mac} τ={env.tau:g} dt={env.dt:g}"
    if data.get("target_load") is not None:
        line += f" target load {data['target_load']:g}"
    evaluation = folder / "final" / "evaluation.json"
    if evaluation.is_file():
        record = cli.read_json(evaluation)
        line += f"  cost {record['normalized_cost']:.4f} ± {record['stderr']:.4f} at load {record['load']:.4f}"
    return line


def main(argv: list[str] | None = None) -> int:
    """Command-line entry point: ``python -m training.models {list,export} ...``.

    :param argv: arguments (default ``sys.argv[1:]``)
    :return: the exit status
    """
    argv = list(sys.argv[1:] if argv is None else argv)
    args = tyro.extras.subcommand_cli_from_dict({"list": ListArgs, "export": ExportArgs}, args=argv, prog=PROG,
                                                description=__doc__.split("\n\n")[0])
    if isinstance(args, ListArgs):
        names = list_models()
        print("\n".join(_describe(name) for name in names) if names else f"no trained triggers in {MODELS_DIR}")
        return 0
    try:
        target = export_run(args.run_dir, args.name, overwrite=args.overwrite)
    except (FileNotFoundError, FileExistsError, ValueError) as exc:
        cli.error(PROG, str(exc), usage=False)
    size = sum(p.stat().st_size for p in target.rglob("*") if p.is_file())
    print(f"exported {args.run_dir} to {target} ({size / 1024:.0f} KiB)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
