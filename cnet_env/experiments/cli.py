"""What every command line of the package shares: how options are parsed, how results are written.

Options. Each command line is a dataclass of options, turned into a parser by `tyro <https://brentyi.github.io/tyro/>`_
through :func:`parse`: one ``--flag-name`` per field, the help text of each flag taken from the docstring under
its field, ``--flag`` / ``--no-flag`` for a bool, ``None`` (or ``none``) for an optional value. A nested
dataclass annotated ``Annotated[X, Flat]`` contributes its fields as top-level flags (no ``--x.`` prefix).
:class:`~cnet_env.sim.config.ConsensusConfig` nests as its constructor fields, so a field added to it becomes a
flag of every command line that holds one, without ``render_mode`` (a simulation setting, not an option of a
batch run). :func:`error` reports a problem found after parsing (across options, or in a file the options name)
the way a parser does: one line naming the option, exit status 2; :func:`output_folder` and :func:`output_file`
check an output path that way before the work starts.

Output. JSON is read and written by :mod:`cnet_env.experiments.files`, the progress bar of long work drawn by
:class:`cnet_env.evaluation.progress.ProgressBar`; :func:`warn_if_imprecise` says when an evaluation stopped
before its error target.
"""

from __future__ import annotations

import dataclasses
import inspect
import math
import os
import sys
import tempfile
import warnings
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any, NoReturn, TypeVar

import tyro
from tyro.constructors import (
    MISSING_NONPROP,
    ConstructorRegistry,
    PrimitiveConstructorSpec,
    PrimitiveTypeInfo,
    StructConstructorSpec,
    StructTypeInfo,
)

from cnet_env.sim.config import ConsensusConfig
from cnet_env.theory.checks import check_integer, check_real

T = TypeVar("T")

#: Marker for a nested dataclass whose fields become top-level flags: ``env: Annotated[ConsensusConfig, Flat]``.
Flat = tyro.conf.OmitArgPrefixes

#: :class:`~cnet_env.sim.config.ConsensusConfig` fields that are never command-line options (``mac_params``: no
#: ``--mac`` choice, the package's own channels, has parameters beyond the top-level keywords).
HIDDEN_CONFIG_FIELDS: frozenset[str] = frozenset({"render_mode", "mac_params"})

#: Spellings of ``None`` accepted for an optional value.
NONE_SPELLINGS: tuple[str, ...] = ("None", "none", "null")


# ======================================================================================== configs
def config_kwargs(config: ConsensusConfig, *, exclude: Sequence[str] = ()) -> dict[str, Any]:
    """The constructor keywords that rebuild ``config`` (its ``init`` fields), e.g. for ``ConsensusVecEnv``.

    Derived fields (``init=False``: ``tau_steps``, ``slot_steps``, …) are left out, so the result stays valid as
    :class:`~cnet_env.sim.config.ConsensusConfig` grows. A ``slot`` equal to ``tau`` is given as ``None`` (which the
    config turns into ``tau``), so the keywords also rebuild the same system after ``tau`` is changed.

    :param config: the config
    :param exclude: field names to leave out
    :return: ``{field name: value}``
    """
    kwargs = {f.name: getattr(config, f.name) for f in dataclasses.fields(config) if f.init and f.name not in exclude}
    if "slot" in kwargs and kwargs["slot"] == config.tau:
        kwargs["slot"] = None
    if kwargs.get("mac_params", ()) is None:  # the default: saved configs and run settings stay as they were
        del kwargs["mac_params"]
    return kwargs


def _none_rule(info: PrimitiveTypeInfo) -> PrimitiveConstructorSpec | None:
    """``None`` on the command line: ``None``, ``none`` or ``null``."""
    if info.type is not type(None):
        return None
    return PrimitiveConstructorSpec(
        nargs=1,
        metavar="{None}",
        choices=NONE_SPELLINGS,
        instance_from_str=lambda args: None,
        is_instance=lambda value: value is None,
        str_from_instance=lambda value: ["None"],
    )


_inside_config_rule: list[bool] = []


def _consensus_config_rule(info: StructTypeInfo) -> StructConstructorSpec | None:
    """:class:`~cnet_env.sim.config.ConsensusConfig` as a group of flags: its ``init`` fields but the hidden ones.

    The fields, their types and help texts are tyro's own for the dataclass; only the hidden fields are dropped
    and the defaults are the constructor keywords of the default instance (:func:`config_kwargs`), not its
    normalised attributes.
    """
    if info.type is not ConsensusConfig or _inside_config_rule:
        return None
    _inside_config_rule.append(True)
    try:  # tyro's dataclass rule, with no default instance: the class's fields and field docstrings
        spec = ConstructorRegistry.get_struct_spec(dataclasses.replace(info, default=MISSING_NONPROP))
    finally:
        _inside_config_rule.pop()
    assert isinstance(spec, StructConstructorSpec)
    default = info.default if isinstance(info.default, ConsensusConfig) else None
    declared = config_kwargs(default) if default is not None else {}
    hidden = {name: value for name, value in declared.items() if name in HIDDEN_CONFIG_FIELDS}
    fields = tuple(
        dataclasses.replace(f, default=declared.get(f.name, f.default))
        for f in spec.fields
        if f.name not in HIDDEN_CONFIG_FIELDS
    )

    def instantiate(**kwargs: Any) -> ConsensusConfig:
        return ConsensusConfig(**hidden, **kwargs)

    return StructConstructorSpec(instantiate=instantiate, fields=fields)


#: The rules every command line of the package is parsed with.
REGISTRY = ConstructorRegistry()
REGISTRY.primitive_rule(_none_rule)
REGISTRY.struct_rule(_consensus_config_rule)


def parse(cls: type[T], argv: Sequence[str] | None = None, *, prog: str, description: str | None = None,
          default: T | None = None) -> T:
    """Parse a command line into the options dataclass ``cls``; ``--help`` lists the fields with their docs.

    A value out of its domain is rejected by the dataclass's own validation (``__post_init__``); the message is
    printed as a usage error with exit status 2.

    :param cls: the options dataclass
    :param argv: the arguments (default ``sys.argv[1:]``)
    :param prog: the command shown in the usage line, e.g. ``"python -m training.train"``
    :param description: the text under the usage line (default: the class docstring)
    :param default: an instance whose values are the defaults (default: the fields' own defaults)
    :return: the options
    """
    return tyro.cli(cls, args=list(sys.argv[1:] if argv is None else argv), prog=prog, description=description,
                    default=default if default is not None else MISSING_NONPROP, registry=REGISTRY)


def given_flags(argv: Sequence[str]) -> set[str]:
    """The field names of the flags that appear in ``argv`` (``--eval-after``, ``--no-eval-after`` and
    ``--eval-after=…`` all give ``eval_after``), for a command that must know whether a default was overridden.

    A scan of the tokens, not a parse: a value that itself looks like a flag would count.

    :param argv: the arguments
    :return: field names (``-`` → ``_``)
    """
    names = set()
    for token in argv:
        if token == "--":
            break
        if token.startswith("--") and len(token) > 2:
            name = token[2:].split("=", 1)[0].replace("-", "_")
            names.add(name)
            if name.startswith("no_"):
                names.add(name[3:])
    return names


class UsageError(SystemExit):
    """Raised by :func:`error`: exit status 2 (``code``), the message as its text (``str(exc)``).

    :param message: what is wrong
    """

    def __init__(self, message: str) -> None:
        super().__init__(2)
        self.message = message

    def __str__(self) -> str:
        return self.message


def error(prog: str, message: str, *, usage: bool = True) -> NoReturn:
    """Report a usage error as a parser does: the usage line and ``PROG: error: MESSAGE`` on stderr, exit 2.

    :param prog: the command, e.g. ``"python -m baselines.evaluate"``
    :param message: what is wrong, naming the option or the file
    :param usage: print the usage line first (False: the one error line, for a problem with a file or folder)
    :raises UsageError: always (a SystemExit with status 2)
    """
    print((f"usage: {prog} [-h] [OPTIONS]\n" if usage else "") + f"{prog}: error: {message}", file=sys.stderr)
    raise UsageError(message)


def warn(prog: str, message: str) -> None:
    """Print ``PROG: warning: MESSAGE`` (one line) on stderr.

    :param prog: the command
    :param message: the warning
    """
    print(f"{prog}: warning: {message}", file=sys.stderr, flush=True)


def check_option(prog: str, flag: str, value: Any, *, low: float, high: float | None = None, integer: bool = False,
                 low_open: bool = False, high_open: bool = False) -> None:
    """Refuse an option's value outside its range as a usage error (:func:`error`), before any work: an integer
    (:func:`~cnet_env.theory.checks.check_integer`) or a finite real number
    (:func:`~cnet_env.theory.checks.check_real`: NaN and ±inf are refused) in ``[low, high]``.

    :param prog: the command
    :param flag: the option, named in the message, e.g. ``"--n-copies"``
    :param value: its value
    :param low: the smallest allowed value (excluded where ``low_open``)
    :param high: the largest (None: no bound)
    :param integer: the value must be an integer
    :param low_open: exclude ``low`` (real numbers)
    :param high_open: exclude ``high`` (real numbers)
    :raises UsageError: the value is out of its range
    """
    try:
        if integer:
            check_integer(flag, value, low=int(low), high=None if high is None else int(high))
        else:
            check_real(flag, value, low=low, high=math.inf if high is None else high, low_open=low_open,
                       high_open=high_open)
    except (TypeError, ValueError) as exc:
        error(prog, str(exc))


def build_or_exit(prog: str, build: Callable[..., T], flags: Mapping[str, str] | None = None, /, **values: Any
                  ) -> T:
    """``build(**values)`` (an options object that checks its fields), with its ``ValueError``/``TypeError`` turned
    into a usage error (:func:`error`) that names the option instead of the field, before any work.

    :param prog: the command
    :param build: the class (or function) that checks the values, naming the field first in its message
    :param flags: each field's option where it is not ``--`` + the field with dashes (``{"n_copies":
        "--sweep-eval-copies"}``)
    :param values: the fields, by name (``prog`` among them too: the first three parameters are positional)
    :return: what ``build`` returned
    :raises UsageError: ``build`` refused a value
    """
    try:
        return build(**values)
    except (TypeError, ValueError) as exc:
        message = str(exc)
        field = next((name for name in values if message.startswith(f"{name} ")), None)
        if field is not None:
            message = (flags or {}).get(field, "--" + field.replace("_", "-")) + message[len(field):]
        error(prog, message)


def output_folder(prog: str, option: str, path: str | os.PathLike[str]) -> Path:
    """Check, before any work, that ``path`` is a folder the command can write into (created, with its parents,
    if missing); else :func:`error` naming the option, so that a long run does not fail at its first write.

    :param prog: the command
    :param option: the flag that named the folder, e.g. ``"--figure-dir"``
    :param path: the folder
    :return: the folder
    :raises UsageError: a file of that name, or a folder that cannot be created or written
    """
    path = Path(path)
    if path.exists() and not path.is_dir():
        error(prog, f"{option} {path}: is a file, not a folder", usage=False)
    try:
        path.mkdir(parents=True, exist_ok=True)
        # a probe file, not os.access: the access bits say nothing of a read-only mount, and root passes them all
        tempfile.NamedTemporaryFile(dir=path, prefix=".write-test-", delete=True).close()
    except OSError as exc:  # a file on the way (NotADirectoryError), no permission, a read-only file system
        error(prog, f"{option} {path}: cannot create or write the folder ({exc.strerror or exc})", usage=False)
    return path


def output_file(prog: str, option: str, path: str | os.PathLike[str]) -> Path:
    """Check, before any work, that ``path`` can be written as a file: not a folder, in a folder the command can
    write into (:func:`output_folder`, which creates it if missing); else :func:`error` naming the option.

    :param prog: the command
    :param option: the flag that named the file, e.g. ``"--json"``
    :param path: the file (``-`` for stdout is the caller's to handle)
    :return: the file
    :raises UsageError: a folder of that name, or a file that cannot be written
    """
    path = Path(path)
    if path.is_dir():
        error(prog, f"{option} {path}: is a folder, not a file", usage=False)
    output_folder(prog, f"{option} {path}: its folder", path.parent)
    if path.exists() and not os.access(path, os.W_OK):
        error(prog, f"{option} {path}: the file is not writable", usage=False)
    return path


def one_line_warnings(prog: str) -> None:
    """Make Python warnings (e.g. :func:`cnet_env.evaluation.evaluate`'s when it misses its error target) print
    as one line ``PROG: warning: MESSAGE`` on stderr, for the rest of the process (a command line's ``main``).

    :param prog: the command
    """

    def show(message: Warning | str, category: type[Warning], filename: str, lineno: int, file: Any = None,
             line: str | None = None) -> None:
        print(f"{prog}: warning: {message}", file=sys.stderr if file is None else file, flush=True)

    warnings.showwarning = show


# ======================================================================================== evaluations
def progress_kwargs(function: Callable[..., Any], progress: Callable[[int], None] | None) -> dict[str, Any]:
    """``{"progress": progress}`` if ``function`` takes a ``progress`` keyword (as
    :func:`cnet_env.evaluation.evaluate` does), else ``{}``: for scoring functions that may not pass it on yet
    (:func:`cnet_env.experiments.sweeps.run_point`).

    :param function: the function to be called
    :param progress: the callback (``None``: none)
    :return: the keywords to add to the call
    """
    if progress is None:
        return {}
    try:
        parameters = inspect.signature(function).parameters
    except (TypeError, ValueError):
        return {}
    takes = "progress" in parameters or any(p.kind is p.VAR_KEYWORD for p in parameters.values())
    return {"progress": progress} if takes else {}


def warn_if_imprecise(prog: str, what: str, normalized_cost: float | None, stderr: float | None,
                      target_rel_stderr: float) -> bool:
    """Print a one-line warning if an evaluation stopped before its error target (stderr > target × cost).

    :param prog: the command
    :param what: what was evaluated (named in the warning)
    :param normalized_cost: the result's normalised cost
    :param stderr: its standard error
    :param target_rel_stderr: the target relative standard error
    :return: whether the warning was printed
    """
    if normalized_cost is None or stderr is None or not (math.isfinite(normalized_cost) and math.isfinite(stderr)):
        warn(prog, f"{what}: no finite cost or standard error (cost {normalized_cost}, stderr {stderr})")
        return True
    if stderr <= target_rel_stderr * abs(normalized_cost):
        return False
    rel = stderr / abs(normalized_cost) if normalized_cost else math.inf
    warn(prog, f"{what}: error target not reached: standard error {stderr:.3g} is {rel:.3g} of the cost "
               f"{normalized_cost:.4g}, target {target_rel_stderr:g} (a step cap, or a continuous-time answer's "
               "discretisation error: see stderr_statistical and discretization_error)")
    return True
