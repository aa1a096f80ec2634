"""The trained triggers shipped in ``models/``: list them, load one as a policy, export a run into the folder.

Each shipped trigger is a trimmed run folder of :mod:`training.train` (``config.json``, ``summary.json`` and
``final/`` with the SB3 model, its VecNormalize statistics, its progress, the calibrated decision offset and the
final evaluation; no checkpoints, no TensorBoard logs), so every command that reads a run reads it::

    python -m training.models list
    python -m training.evaluate models/n2_aloha_load0.6 --compare --json -
    python -m training.models export runs/plane/n2/load_0.6 n2_aloha_load0.6      # how the folder was made
    python -m training.models export runs/plane_fs/n2/load_0.6 ppo_n2_aloha_load0.6 --trust-pickle   # a network
    python -m training.models rescore --seed 2027                                # every trigger on a new seed

and from Python::

    from training.models import load_trigger
    policy, config = load_trigger("n2_aloha_load0.6")
    cnet_env.evaluation.evaluate(policy, config)

Loading a model runs code from its files, so :data:`MANIFEST_FILE` lists the SHA-256 sum of every file of every
shipped trigger and a file of ``models/`` that is not listed or differs is refused before anything is read
(:func:`verify_files`; ``verify`` checks the whole folder, ``export`` writes the sums and exports a pickle only with
``--trust-pickle``): docs/reliability.md, "Loading a model runs code". ``list`` names a folder it cannot read on
stderr, after listing the others, and exits with status 1.
"""

from __future__ import annotations

import dataclasses
import math
import shutil
import sys
import tempfile
import warnings
from pathlib import Path
from typing import Annotated, Any

import tyro

from cnet_env.experiments import cli, files
from cnet_env.experiments.files import DamagedFileError
from cnet_env.sim.config import ConsensusConfig
from training import manifest
from training.checkpoints import (
    VEC_NORMALIZE_FILE,
    UntrustedModelWarning,
    check_trust,
    load_vec_normalize,
    save_vec_normalize,
)
from training.evaluate import evaluate_run
from training.generalist import LoadedGeneralistRun
from training.manifest import (
    MANIFEST_FILE,
    NAME,
    UntrustedModelError,
    check_manifest,
    file_sha256,
    list_models,
    model_path,
    read_manifest,
    write_manifest,
)
from training.run_kinds import RUN_KINDS, load_trained

__all__ = ["SHIPPED_FILES", "load_trigger", "export_run", "rescore", "main"]

PROG = "python -m training.models"
#: The files of a run that a shipped trigger keeps (``final/decision.json`` only where the run has one): those of
#: every kind of run (:data:`training.run_kinds.RUN_KINDS`) that is exported.
SHIPPED_FILES: tuple[str, ...] = ("config.json", "summary.json",
                                  *dict.fromkeys(f"final/{name}" for kind in RUN_KINDS for name in kind.files),
                                  "final/progress.json", "final/decision.json", "final/evaluation.json")
#: The statistics file of runs of earlier versions (a pickle): export converts it to ``final/vecnormalize.json``,
#: and an ``--overwrite`` may delete it from a trigger folder exported by an earlier version.
_LEGACY_SHIPPED = ("final/vecnormalize.pkl",)
#: The files of a run that are pickles (loading them runs code): export lists them only with ``--trust-pickle``.
_PICKLES = ("final/model.zip", *_LEGACY_SHIPPED)
def load_trigger(name: str | Path, deterministic: bool = True, *, n_agents: int | None = None,
                 target_load: float | None = None, calibrate: bool = True, seed: int = 0, n_copies: int = 32,
                 max_steps: int = 10_000, rel_stderr: float = 0.004):
    # -> tuple[BatchedPolicy, ConsensusConfig]
    """A shipped (or any) trained trigger as a :class:`~cnet_env.evaluation.BatchedPolicy`, with its system.

    A conditioned trigger (``generalist_aloha``, :mod:`training.generalist`) is one rule for any team size and
    load budget: give ``n_agents`` and ``target_load``, and its threshold is calibrated to that load at that N
    (a few short evaluations; ``calibrate=False`` keeps the conditioning's guess).

    :param name: a name of :func:`list_models` or a run folder
    :param deterministic: deterministic actions (the calibrated decision) or sampled ones
    :param n_agents: the team size (a conditioned trigger only, and required for one)
    :param target_load: the load budget in (0, 1] (a conditioned trigger only, and required for one)
    :param calibrate: calibrate a conditioned trigger's threshold to ``target_load``
    :param seed: seed of that calibration
    :param n_copies: copies of each of its evaluations
    :param max_steps: cap on each evaluation's steps (bounded further at a large N)
    :param rel_stderr: each evaluation stops at this relative error of its cost
    :return: ``(policy, config)``: the policy for :func:`cnet_env.evaluation.evaluate` and the system it was
        trained on (a conditioned trigger: that system at ``n_agents``)
    :raises ValueError: ``n_agents``/``target_load`` missing for a conditioned trigger, or given for another
    """
    run = load_trained(model_path(name), "final")
    if isinstance(run, LoadedGeneralistRun):
        if n_agents is None or target_load is None:
            raise ValueError(f"{name} is a conditioned trigger: pass n_agents and target_load (the team size and the "
                             "load budget it is to run at)")
        run = run.at(n_agents, target_load, calibrate=calibrate, seed=seed, n_copies=n_copies, max_steps=max_steps,
                     rel_stderr=rel_stderr)
    elif n_agents is not None or target_load is not None:
        raise ValueError(f"n_agents and target_load place a conditioned trigger; {name} is a {run.trainer} trigger "
                         "trained for one system (evaluate it at another N with a changed config instead)")
    return run.policy(run.env_config, deterministic), run.env_config


def export_run(run_dir: str | Path, name: str, models_dir: str | Path | None = None, overwrite: bool = False,
               trust_pickle: bool = False) -> Path:
    """Copy the files of :data:`SHIPPED_FILES` of a finished run into ``models_dir/name`` and list their sums in
    its :data:`MANIFEST_FILE`.

    A run not listed yet gets an :class:`~training.checkpoints.UntrustedModelWarning`, and a pickle among its files is
    exported only with ``trust_pickle``; ``vecnormalize.pkl`` is converted to JSON; the folder appears whole or not
    at all (docs/reliability.md, "Loading a model runs code").

    :param run_dir: a finished run of :mod:`training.train` (a network with its statistics, or a search's rule)
    :param name: the trigger's name: a plain folder name (letters, digits, ``._+-``, not starting with a dot)
    :param models_dir: where shipped triggers live (default :data:`MODELS_DIR`)
    :param overwrite: replace an existing trigger of that name; only a folder that holds an exported trigger and
        nothing else (the files of :data:`SHIPPED_FILES`) is replaced, file by file
    :param trust_pickle: export a pickle whose sum is not listed yet (you made the run, or trust it)
    :return: the new folder
    :raises ValueError: if ``name`` is not a plain folder name
    :raises UntrustedModelError: a pickle not listed yet, without ``trust_pickle`` (named; nothing is written)
    :raises FileNotFoundError: if the run lacks a required file (named)
    :raises FileExistsError: if the trigger exists and ``overwrite`` is False, or the folder is not an exported
        trigger (it holds other files, or is a link or a file)
    """
    source = Path(run_dir)
    models_dir = manifest.MODELS_DIR if models_dir is None else models_dir
    if not isinstance(name, str) or not NAME.fullmatch(name):
        raise ValueError(f"name must be a plain folder name inside {models_dir} (letters, digits and ._+-, not "
                         f"starting with a dot), got {name!r}")
    # the kind whose trained file is there (SB3's network if none is)
    kind = next((kind for kind in RUN_KINDS if kind.files and (source / "final" / kind.files[0]).is_file()),
                RUN_KINDS[0])
    search = kind is not RUN_KINDS[0]  # a rule or a family of rules: plain JSON, no statistics
    required = ("config.json", f"final/{kind.files[0]}", "final/progress.json")
    missing = [f for f in required if not (source / f).is_file()]
    stats = source / "final" / VEC_NORMALIZE_FILE
    legacy = source / _LEGACY_SHIPPED[0]
    if not search and not (stats.is_file() or legacy.is_file()):
        missing.append(f"final/{VEC_NORMALIZE_FILE} (or final/vecnormalize.pkl)")
    if missing:
        raise FileNotFoundError(f"{source} is not a finished run: {', '.join(missing)} missing")
    models_dir = Path(models_dir)
    target = models_dir / name
    old_files = _exported_files(target, overwrite) if target.exists() or target.is_symlink() else []
    convert = not search and not stats.is_file()  # a pickle of an earlier version, unpickled to be converted
    listed = set(read_manifest(manifest.MODELS_DIR).values()) | set(read_manifest(models_dir).values())
    new = [relative for relative in SHIPPED_FILES + (_LEGACY_SHIPPED if convert else ())
           if (source / relative).is_file() and file_sha256(source / relative) not in listed]
    pickles = [relative for relative in new if relative in _PICKLES]
    if pickles and not trust_pickle:
        what = (f"exporting it lists its sum in {models_dir / MANIFEST_FILE}, after which it loads without a "
                "warning" if pickles[0] not in _LEGACY_SHIPPED else "exporting unpickles it, to convert it to "
                f"final/{VEC_NORMALIZE_FILE}")
        raise UntrustedModelError(source / pickles[0], f"is a pickle (loading it runs code) of a run that "
                                                       f"{MANIFEST_FILE} does not list: {what}; export it only if "
                                                       "you made the run or trust it, with --trust-pickle "
                                                       "(trust_pickle=True)")
    if new:
        warnings.warn(f"{source} is not a shipped trigger ({', '.join(new)} not listed in {MANIFEST_FILE}): the "
                      f"export lists the sums of what it writes in {models_dir / MANIFEST_FILE}, and from then on "
                      "the trigger loads without a warning", UntrustedModelWarning, stacklevel=2)
    models_dir.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".tmp-export-{name}-", dir=models_dir))
    try:
        for relative in SHIPPED_FILES:
            if (source / relative).is_file():
                (tmp / relative).parent.mkdir(parents=True, exist_ok=True)
                shutil.copy2(source / relative, tmp / relative)
        if convert:
            check_trust(source, [legacy])  # unpickled to be converted
            save_vec_normalize(load_vec_normalize(legacy), tmp / "final" / VEC_NORMALIZE_FILE)
        for path in old_files:  # only what an export wrote (checked above)
            path.unlink()
        for folder in sorted({p.parent for p in old_files}, key=lambda p: len(p.parts), reverse=True):
            if folder != models_dir and not any(folder.iterdir()):
                folder.rmdir()
        tmp.chmod(0o755)  # mkdtemp makes it 0700
        tmp.replace(target)  # the old trigger's files and folders are gone
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    sums = {k: v for k, v in read_manifest(models_dir).items() if not k.startswith(f"{name}/")}
    for path in sorted(target.rglob("*")):
        if path.is_file():
            sums[path.relative_to(models_dir).as_posix()] = file_sha256(path)
    write_manifest(models_dir, sums)
    return target


def _exported_files(target: Path, overwrite: bool) -> list[Path]:
    """The files of an existing trigger folder that ``--overwrite`` may delete (all of them: every file there
    must be one an export writes), or an error saying why the folder is not replaced."""
    if not overwrite:
        raise FileExistsError(f"{target} exists; pass --overwrite to replace it")
    if target.is_symlink() or not target.is_dir():
        raise FileExistsError(f"{target} is not a folder of an exported trigger (a link or a file): --overwrite "
                              "replaces only those; move it away or pick another name")
    entries = sorted(target.rglob("*"))
    ours = {target / relative for relative in SHIPPED_FILES + _LEGACY_SHIPPED}
    files = [p for p in entries if p in ours and p.is_file() and not p.is_symlink()]
    final = target / "final"
    foreign = [p for p in entries if p not in files and not (p == final and p.is_dir() and not p.is_symlink())]
    trained = any((target / "final" / kind.files[0]).is_file() for kind in RUN_KINDS if kind.files)
    if foreign or not (target / "config.json").is_file() or not trained:
        what = (f"also holds {', '.join(str(p.relative_to(target)) for p in foreign[:5])}"
                + (f" and {len(foreign) - 5} more" if len(foreign) > 5 else "") if foreign
                else "lacks config.json or final/model.zip (final/trigger.json)")
        raise FileExistsError(f"{target} is not a folder of an exported trigger (it {what}): --overwrite deletes "
                              "only the files an export wrote; move the others away or pick another name")
    return files


@dataclasses.dataclass
class ListArgs:
    """List the shipped triggers with their system and final evaluation (a folder that cannot be read is named on
    stderr, after the others, and the exit status is then 1)."""


@dataclasses.dataclass
class ExportArgs:
    """Copy a finished run's model, statistics, calibration and evaluation into models/NAME."""

    run_dir: Annotated[str, tyro.conf.Positional, tyro.conf.arg(metavar="RUN_DIR")]
    """A finished run of training.train."""
    name: Annotated[str, tyro.conf.Positional, tyro.conf.arg(metavar="NAME")]
    """The trigger's folder name under models/."""
    overwrite: bool = False
    """Replace a trigger of that name (only a folder holding an exported trigger and nothing else)."""
    trust_pickle: bool = False
    """Export a pickle (SB3's model.zip, a vecnormalize.pkl to convert) that SHA256SUMS does not list yet: its sum
    is then listed, and it loads without a warning. Only for a run you made or trust; a searched rule (plain
    JSON) needs no flag."""


@dataclasses.dataclass
class VerifyArgs:
    """Check every file of the shipped triggers against models/SHA256SUMS (exit status 1 if one differs)."""


@dataclasses.dataclass
class RescoreArgs:
    """Evaluate shipped triggers again on a new seed, with their stored evaluation's settings, and set each beside
    its stored evaluation (exit status 1 if one differs by 3 combined standard errors or more)."""

    names: Annotated[tuple[str, ...], tyro.conf.Positional, tyro.conf.arg(metavar="NAME")] = ()
    """Triggers to rescore (default: all with a stored evaluation)."""
    seed: int = 2027
    """The new evaluation seed (the stored evaluations used 12345)."""
    json: str | None = None
    """Write the rows here as JSON (``-``: stdout, then no table)."""


def rescore(name: str, seed: int) -> dict[str, Any]:
    """A shipped trigger's stored evaluation and a new one on ``seed`` (the same copies, target error and cap).

    :param name: a name of :func:`list_models`
    :param seed: the new seed
    :return: ``{"name", "stored_cost", "stored_stderr", "stored_load", "cost", "stderr", "load", "seed", "z"}``
        with ``z`` the difference in combined standard errors
    """
    folder = model_path(name)
    stored = files.read_json(folder / "final" / "evaluation.json",
                           keys=("normalized_cost", "stderr", "load", "n_copies", "target_rel_stderr", "max_steps"))
    again = evaluate_run(folder, n_copies=stored["n_copies"], rel_stderr=stored["target_rel_stderr"], seed=seed,
                         max_steps=stored["max_steps"])
    z = (again["normalized_cost"] - stored["normalized_cost"]) / math.hypot(again["stderr"], stored["stderr"])
    return {"name": name, "stored_cost": stored["normalized_cost"], "stored_stderr": stored["stderr"],
            "stored_load": stored["load"], "cost": again["normalized_cost"], "stderr": again["stderr"],
            "load": again["load"], "seed": seed, "z": z}


def _describe(name: str) -> str:
    """One line of ``list`` for a trigger.

    :raises DamagedFileError: naming ``config.json`` or ``final/evaluation.json`` if it cannot be described
    """
    folder = manifest.MODELS_DIR / name
    config_path = folder / "config.json"
    config = files.read_json(config_path, keys=("train",))
    try:
        data = config["train"]
        if config.get("method") == "generalist":
            low, high = data["n_agents_range"]
            return (f"{name:<24} conditioned on N and L (searched on N in [{low}, {high}], L in "
                    f"[{data['load_range'][0]:g}, {data['load_range'][1]:g}]) {data['env']['mac']} "
                    f"τ={data['env']['tau']:g} dt={data['env']['dt']:g}")
        env = ConsensusConfig.from_kwargs(**data["env"])
        line = f"{name:<24} N={env.n_agents} {env.mac} τ={env.tau:g} dt={env.dt:g}"
        if data.get("target_load") is not None:
            line += f" target load {data['target_load']:g}"
    except (KeyError, TypeError, ValueError, AttributeError, IndexError) as exc:  # JSON, but not a trigger's config
        raise DamagedFileError(config_path, f"does not describe a trigger ({type(exc).__name__}: {exc})") from exc
    evaluation = folder / "final" / "evaluation.json"
    if evaluation.is_file():
        record = files.read_json(evaluation, keys=("normalized_cost", "stderr", "load"))
        try:
            line += f"  cost {record['normalized_cost']:.4f} ± {record['stderr']:.4f} at load {record['load']:.4f}"
        except (TypeError, ValueError) as exc:
            raise DamagedFileError(evaluation, f"does not hold an evaluation ({type(exc).__name__}: {exc})") from exc
    return line


def _list() -> int:
    """``list``: one line per trigger; a folder that cannot be described (a damaged ``config.json`` or
    ``evaluation.json``, or none) is named on stderr after the others are listed, and the status is then 1."""
    names = list_models()
    broken = [f"{p}: no config.json, not a trigger folder" for p in sorted(manifest.MODELS_DIR.iterdir())
              if p.is_dir() and NAME.fullmatch(p.name) and p.name not in names] if manifest.MODELS_DIR.is_dir() else []
    for name in names:
        try:
            print(_describe(name), flush=True)
        except DamagedFileError as exc:
            broken.append(str(exc))
    if not names:
        print(f"no trained triggers in {manifest.MODELS_DIR}")
    for line in broken:
        print(f"{PROG}: warning: {line}", file=sys.stderr)
    if broken:
        print(f"{PROG}: {len(broken)} folder{'s' if len(broken) > 1 else ''} of {manifest.MODELS_DIR} could not be "
              f"listed (exit status 1); {PROG} verify checks them against {MANIFEST_FILE}", file=sys.stderr)
    return 1 if broken else 0


def main(argv: list[str] | None = None) -> int:
    """Command-line entry point: ``python -m training.models {list,export,verify} ...``.

    :param argv: arguments (default ``sys.argv[1:]``)
    :return: the exit status
    """
    argv = list(sys.argv[1:] if argv is None else argv)
    args = tyro.extras.subcommand_cli_from_dict({"list": ListArgs, "export": ExportArgs, "verify": VerifyArgs,
                                                 "rescore": RescoreArgs},
                                                args=argv, prog=PROG, description=__doc__.split("\n\n")[0])
    if isinstance(args, ListArgs):
        return _list()
    if isinstance(args, VerifyArgs):
        try:
            problems = check_manifest()
        except UntrustedModelError as exc:
            cli.error(PROG, str(exc), usage=False)
        n_files = len(read_manifest())
        print("\n".join(problems) if problems else f"{n_files} files of {len(list_models())} triggers match "
                                                   f"{manifest.MODELS_DIR / MANIFEST_FILE}")
        return 1 if problems else 0
    if isinstance(args, RescoreArgs):
        cli.check_option(PROG, "--seed", args.seed, low=0, integer=True)
        if args.json not in (None, "-"):  # before the evaluations, not after them
            cli.output_file(PROG, "--json", args.json)
        names = list(args.names) or [n for n in list_models()
                                     if (manifest.MODELS_DIR / n / "final" / "evaluation.json").is_file()]
        unknown = [n for n in names if n not in list_models()]
        if unknown:
            cli.error(PROG, f"no shipped trigger named {', '.join(unknown)} ({PROG} list)", usage=False)
        unscored = [n for n in names if not (manifest.MODELS_DIR / n / "final" / "evaluation.json").is_file()]
        if unscored:
            cli.error(PROG, f"{', '.join(unscored)} has no stored evaluation to rescore against (a conditioned "
                            "trigger runs at any N and L: score it with python -m training.generalist_table)",
                      usage=False)
        rows = []
        for name in names:
            try:
                rows.append(rescore(name, args.seed))
            except (FileNotFoundError, DamagedFileError) as exc:  # UntrustedModelError is one
                cli.error(PROG, str(exc), usage=False)
            if args.json != "-":
                r = rows[-1]
                print(f"{name:<24} stored {r['stored_cost']:.4f} ± {r['stored_stderr']:.4f} at load "
                      f"{r['stored_load']:.4f}   seed {args.seed}: {r['cost']:.4f} ± {r['stderr']:.4f} at load "
                      f"{r['load']:.4f}   z {r['z']:+.2f}", flush=True)
        if args.json is not None:
            files.write_json(args.json, rows)
        within = sum(abs(r["z"]) < 3 for r in rows)
        if args.json != "-":
            print(f"within 3 combined standard errors: {within}/{len(rows)}")
        return 0 if within == len(rows) else 1
    cli.one_line_warnings(PROG)
    try:
        target = export_run(args.run_dir, args.name, overwrite=args.overwrite, trust_pickle=args.trust_pickle)
    except (FileNotFoundError, FileExistsError, ValueError) as exc:  # UntrustedModelError is a ValueError
        cli.error(PROG, str(exc), usage=False)
    size = sum(p.stat().st_size for p in target.rglob("*") if p.is_file())
    print(f"exported {args.run_dir} to {target} ({size / 1024:.0f} KiB)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
