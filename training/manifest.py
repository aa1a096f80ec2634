"""The manifest of the shipped triggers: ``models/SHA256SUMS`` lists the SHA-256 sum of every file of every trigger
in :data:`MODELS_DIR`, and a file there that is not listed or differs from its sum is refused before it is read
(:func:`verify_files`; loading a model runs code from its files). :mod:`training.models` lists, loads and exports
the triggers; :mod:`training.checkpoints` checks a run's files here before it loads them.
"""

from __future__ import annotations

import hashlib
import os
import re
import tempfile
from collections.abc import Iterable
from pathlib import Path

from cnet_env.experiments.files import DamagedFileError

#: The folder of the shipped triggers (beside ``training/`` in a clone or an editable install).
MODELS_DIR = Path(__file__).resolve().parent.parent / "models"
#: The list of SHA-256 sums of the shipped triggers' files, in ``models/`` (``sha256sum -c`` reads it there).
MANIFEST_FILE = "SHA256SUMS"
#: What a trigger's name may be: a plain folder name (no separators, no ``..``, not hidden).
NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9._+-]*")


class UntrustedModelError(DamagedFileError):
    """A file of a trigger in ``models/`` that is not listed in the manifest or differs from its sum: it is not
    what was shipped, and loading it would run its code, so it is refused (a :class:`DamagedFileError`, so that
    every command reports it as one: ``path`` and ``problem``)."""


def file_sha256(path: str | os.PathLike[str]) -> str:
    """The SHA-256 sum of a file, as hex."""
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def read_manifest(models_dir: str | os.PathLike[str] | None = None) -> dict[str, str]:
    """The sums of :data:`MANIFEST_FILE` (``sha256sum`` format: ``HEX  NAME/PATH`` per line).

    :param models_dir: the folder (default :data:`MODELS_DIR`)
    :return: ``{relative path: hex sum}``, empty if there is no manifest
    :raises UntrustedModelError: if a line is not of that form
    """
    path = Path(MODELS_DIR if models_dir is None else models_dir) / MANIFEST_FILE
    if not path.is_file():
        return {}
    sums = {}
    for number, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
        digest, sep, relative = line.partition("  ")
        if not (sep and re.fullmatch(r"[0-9a-f]{64}", digest) and relative):
            raise UntrustedModelError(path, f"line {number} is not 'SHA256  PATH': {line!r}")
        sums[relative] = digest
    return sums


def write_manifest(models_dir: Path, sums: dict[str, str]) -> None:
    text = "".join(f"{sums[relative]}  {relative}\n" for relative in sorted(sums))
    handle, tmp = tempfile.mkstemp(prefix=f".{MANIFEST_FILE}.", suffix=".tmp", dir=models_dir)
    try:
        with os.fdopen(handle, "w", encoding="utf-8") as out:
            out.write(text)
        os.chmod(tmp, 0o644)
        os.replace(tmp, models_dir / MANIFEST_FILE)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def _shipped_parts(path: str | os.PathLike[str]) -> tuple[Path, tuple[str, ...]] | None:
    """Where ``path``, as given (links not followed), lies in :data:`MODELS_DIR`: the folder that is ``models/``
    (one of its ancestors, whatever link leads there) and the names below it; ``None`` outside it."""
    absolute = Path(os.path.abspath(path))
    root = MODELS_DIR.resolve()
    for depth, ancestor in enumerate(reversed((absolute, *absolute.parents))):
        if ancestor.resolve() == root:
            return ancestor, absolute.parts[depth + 1:]
    return None


def is_shipped(path: str | os.PathLike[str]) -> bool:
    """Whether ``path`` lies inside :data:`MODELS_DIR`, as given or resolved (links followed): a link in
    ``models/`` to a file elsewhere is in ``models/`` (and refused by :func:`verify_files`)."""
    return _shipped_parts(path) is not None or Path(path).resolve().is_relative_to(MODELS_DIR.resolve())


def verify_files(paths: Iterable[str | os.PathLike[str]]) -> None:
    """Check files of shipped triggers against the manifest before they are read (each file hashed once).

    A symbolic link inside ``models/`` (a file, a trigger folder or its ``final/``) is refused whatever it points
    to: the manifest lists the files of the folder, and a link would load another file under a listed name.

    :param paths: files inside :data:`MODELS_DIR` (others are skipped: see :func:`is_shipped`)
    :raises UntrustedModelError: naming the first file that is a link, is not listed or differs from its sum
    """
    root = MODELS_DIR.resolve()
    sums: dict[str, str] | None = None
    for path in paths:
        where = _shipped_parts(path)
        if where is not None:
            anchor, names = where
            for depth in range(1, len(names) + 1):
                link = anchor.joinpath(*names[:depth])
                if link.is_symlink():
                    raise UntrustedModelError(path, f"is read through the symbolic link {link} (to "
                                                    f"{os.readlink(link)}) inside {root}: only the files listed in "
                                                    f"{MANIFEST_FILE} themselves are loaded from there, and loading "
                                                    "a model runs code from its files, so it is refused; restore "
                                                    "the folder (git checkout models/)")
        resolved = Path(path).resolve()
        if not resolved.is_relative_to(root) or not resolved.is_file():
            continue
        if sums is None:
            sums = read_manifest(root)
        relative = resolved.relative_to(root).as_posix()
        if relative not in sums:
            raise UntrustedModelError(path, f"is not listed in {root / MANIFEST_FILE}: it was not shipped (or "
                                            "exported) with this folder, and loading a model runs code from its "
                                            "files, so it is refused; restore the folder (git checkout models/) or "
                                            "export the run again with python -m training.models export")
        if file_sha256(resolved) != sums[relative]:
            raise UntrustedModelError(path, f"differs from its SHA-256 sum in {root / MANIFEST_FILE}: it was "
                                            "modified after it was shipped, and loading a model runs code from its "
                                            "files, so it is refused; restore it (git checkout models/) or export "
                                            "the run again with python -m training.models export")


def check_manifest(models_dir: str | os.PathLike[str] | None = None) -> list[str]:
    """Compare every file of every trigger folder with the manifest.

    :param models_dir: the folder (default :data:`MODELS_DIR`)
    :return: one line per problem (a symbolic link, a file not listed, a sum that differs, a listed file that is
        missing); empty if all agree
    """
    root = Path(MODELS_DIR if models_dir is None else models_dir)
    sums = read_manifest(root)
    problems = []
    present = sorted(p.relative_to(root).as_posix() for p in root.glob("*/**/*") if p.is_file())
    links = sorted(Path(folder, name).relative_to(root).as_posix() for folder, dirs, files in os.walk(root)
                   for name in dirs + files if Path(folder, name).is_symlink())
    problems += [f"{relative}: a symbolic link (loading refuses links inside {root.name}/)" for relative in links]
    for relative in present:
        if relative not in sums:
            problems.append(f"{relative}: not listed in {MANIFEST_FILE}")
        elif file_sha256(root / relative) != sums[relative]:
            problems.append(f"{relative}: differs from its sum in {MANIFEST_FILE}")
    problems += [f"{relative}: listed in {MANIFEST_FILE}, missing" for relative in sorted(set(sums) - set(present))]
    return problems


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
    """The names of the shipped triggers (folders of :data:`MODELS_DIR` with a ``config.json``; not a hidden one,
    such as the temporary folder of an interrupted export)."""
    if not MODELS_DIR.is_dir():
        return []
    return sorted(p.name for p in MODELS_DIR.iterdir() if (p / "config.json").is_file() and NAME.fullmatch(p.name))
