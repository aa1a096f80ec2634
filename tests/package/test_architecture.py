"""The shape of the package folders: layers that import only downwards, no import cycle, no module over 800 lines.

The import graph is read from the source with :mod:`ast` (nothing is imported): one node per module of
``cnet_env/``, ``training/``, ``baselines/`` and ``benchmarks/`` (a package is its ``__init__``), one edge per
``import cnet_env.x`` / ``from cnet_env.x import y`` / ``from . import y`` / ``from .x import y``, resolved to the
module it names (``from cnet_env.sim import config`` is an edge to ``cnet_env.sim.config``, ``from
cnet_env.sim.config import ConsensusConfig`` one to ``cnet_env.sim.config``). Importing a submodule is not counted
as importing its parent package (Python runs the parent's ``__init__`` first, but that is the package's own
business, not a dependency of the importer).

* **No cycle** is checked on the *module-level* imports: the statements at the top level of a module, those under
  a top-level ``if`` / ``try`` included, ``if TYPE_CHECKING:`` blocks too (a declaration a module needs even for its
  annotations belongs below it). Imports inside functions are not counted there: they run after every module has
  loaded.
* **Layers** are checked on *every* import, module level, ``TYPE_CHECKING`` and inside functions alike: a module
  of a layer imports only its own layer and the layers below it, and no module inside a layer imports a top-level
  module of ``cnet_env/`` (the package's ``__init__``, the public re-exports).

The four folders are layers too (:data:`PACKAGES`), as the code truly is: ``cnet_env`` (the simulator and its
evaluation) below ``training`` (the trainers, which score with the evaluation), below ``baselines`` (the paper's
figures and the topology study, which place trained triggers on graphs), below ``benchmarks`` (which time all of
them). Every import, function-level and ``TYPE_CHECKING`` ones included, goes to its own folder or one below;
the modules of the three upper folders form no cycle even counting their ``TYPE_CHECKING`` imports. Inside a
function a module of the folders may import another only to keep an optional dependency (:data:`OPTIONAL`: torch,
SB3, Ray, ...) off its own import path: the imported module reaches one at module level and the importer does not.
Any other deferred import would only dodge a cycle (or hide a dependency), and is refused.
"""

from __future__ import annotations

import ast
from collections.abc import Iterator
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
PACKAGE = ROOT / "cnet_env"
MAX_LINES = 800
#: The package folders, bottom first: a folder imports only its own and those below it.
PACKAGES: dict[str, int] = {"cnet_env": 0, "training": 1, "baselines": 2, "benchmarks": 3}
#: The optional third-party dependencies (extras of pyproject.toml) that a function may import lazily, or through
#: a module of the folders that imports them.
OPTIONAL = frozenset({"torch", "stable_baselines3", "ray", "torchrl", "tensordict", "cma", "tensorboard"})

#: The layers, bottom first: a layer may import those with a lower rank; equal ranks do not import each other.
LAYERS: dict[str, int] = {
    "theory": 0,  # the paper's formulas, the step-grid pricing: no simulator
    "sim": 1,  # configuration, topology, channels, the batched core
    "envs": 2,  # PettingZoo / Gymnasium / SB3 faces and rendering, over the core
    "evaluation": 2,  # the policy protocol, estimators, the grid / event / extrapolated evaluations
    "policies": 3,  # the rules, which declare what the evaluation reads
    "experiments": 4,  # command lines, sweeps, references at a load, backends
}


def module_name(path: Path) -> str:
    """``cnet_env/sim/core.py`` → ``cnet_env.sim.core``; ``cnet_env/sim/__init__.py`` → ``cnet_env.sim``."""
    parts = path.relative_to(ROOT).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


MODULES: dict[str, Path] = {module_name(path): path for package in PACKAGES
                            for path in sorted((ROOT / package).rglob("*.py"))}


def is_package(name: str) -> bool:
    return MODULES[name].name == "__init__.py"


def resolve(importer: str, node: ast.Import | ast.ImportFrom) -> Iterator[str]:
    """The modules of the package folders that one import statement names."""
    if isinstance(node, ast.Import):
        for alias in node.names:
            if alias.name in MODULES:
                yield alias.name
        return
    if node.level:  # relative: from the importer's package upwards
        package = importer if is_package(importer) else importer.rpartition(".")[0]
        for _ in range(node.level - 1):
            package = package.rpartition(".")[0]
        base = f"{package}.{node.module}" if node.module else package
    else:
        base = node.module or ""
    if base not in MODULES:
        return
    for alias in node.names:
        child = f"{base}.{alias.name}"
        yield child if child in MODULES else base


def is_type_checking(test: ast.expr) -> bool:
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING")


def module_level_imports(body: list[ast.stmt]) -> Iterator[ast.Import | ast.ImportFrom]:
    """The import statements that run when the module is imported (``if TYPE_CHECKING:`` blocks left out)."""
    for node in body:
        if isinstance(node, (ast.Import, ast.ImportFrom)):
            yield node
        elif isinstance(node, ast.If):
            if not is_type_checking(node.test):
                yield from module_level_imports(node.body)
            yield from module_level_imports(node.orelse)
        elif isinstance(node, ast.Try):
            for block in (node.body, *(handler.body for handler in node.handlers), node.orelse, node.finalbody):
                yield from module_level_imports(block)


def module_level_and_typing(body: list[ast.stmt]) -> Iterator[ast.Import | ast.ImportFrom]:
    """Every import statement outside functions and classes, ``if TYPE_CHECKING:`` blocks included."""
    for node in body:
        if isinstance(node, (ast.Import, ast.ImportFrom)):
            yield node
        elif isinstance(node, ast.If):
            yield from module_level_and_typing(node.body)
            yield from module_level_and_typing(node.orelse)
        elif isinstance(node, ast.Try):
            for block in (node.body, *(handler.body for handler in node.handlers), node.orelse, node.finalbody):
                yield from module_level_and_typing(block)


def third_party(node: ast.Import | ast.ImportFrom) -> set[str]:
    """The top-level names of what an import statement imports from outside the package folders."""
    if isinstance(node, ast.ImportFrom):
        names = [] if node.level or not node.module else [node.module]
    else:
        names = [alias.name for alias in node.names]
    return {name.split(".")[0] for name in names} - set(PACKAGES)


def trees() -> dict[str, ast.Module]:
    return {name: ast.parse(path.read_text(encoding="utf-8"), filename=str(path)) for name, path in MODULES.items()}


def graphs() -> tuple[dict[str, set[str]], dict[str, set[str]]]:
    """``(runtime, every)``: per module, the modules it imports at module level at run time, and all it imports."""
    runtime: dict[str, set[str]] = {}
    every: dict[str, set[str]] = {}
    for name, tree in trees().items():
        runtime[name] = {target for node in module_level_imports(tree.body) for target in resolve(name, node)}
        every[name] = {target for node in ast.walk(tree) if isinstance(node, (ast.Import, ast.ImportFrom))
                       for target in resolve(name, node)}
        runtime[name].discard(name)
        every[name].discard(name)
    return runtime, every


def function_level_imports(tree: ast.Module) -> Iterator[ast.Import | ast.ImportFrom]:
    """The import statements inside functions (and methods) of a module."""
    for node in ast.walk(tree):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            for inner in ast.walk(node):
                if isinstance(inner, (ast.Import, ast.ImportFrom)):
                    yield inner


def reaches_optional(runtime: dict[str, set[str]], tree_of: dict[str, ast.Module]) -> dict[str, set[str]]:
    """Per module, the optional dependencies its import (module level, run time, transitively) loads."""
    direct = {name: {dep for node in module_level_imports(tree.body) for dep in third_party(node)} & OPTIONAL
              for name, tree in tree_of.items()}
    reached: dict[str, set[str]] = {}

    def visit(name: str, seen: set[str]) -> set[str]:
        if name in reached:
            return reached[name]
        seen.add(name)
        out = set(direct[name])
        for target in runtime[name]:
            if target not in seen:
                out |= visit(target, seen)
        reached[name] = out
        return out

    for name in tree_of:
        visit(name, set())
    return reached


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One cycle of ``graph`` as ``[a, b, …, a]``, or ``None`` (depth-first search, three colours)."""
    state: dict[str, int] = {}  # 1: on the current path, 2: done
    path: list[str] = []

    def visit(node: str) -> list[str] | None:
        state[node] = 1
        path.append(node)
        for target in sorted(graph.get(node, ())):
            if state.get(target) == 1:
                return path[path.index(target):] + [target]
            if target not in state:
                found = visit(target)
                if found is not None:
                    return found
        path.pop()
        state[node] = 2
        return None

    for node in sorted(graph):
        if node not in state:
            found = visit(node)
            if found is not None:
                return found
    return None


def layer_of(name: str) -> str | None:
    """The layer of a module of ``cnet_env`` (``None``: a top-level module of ``cnet_env``, the package's
    ``__init__`` included, or a module of another folder)."""
    parts = name.split(".")
    return (parts[1] if parts[0] == "cnet_env" and len(parts) > 1 and parts[1] in LAYERS
            and (len(parts) > 2 or is_package(name)) else None)


def test_the_graph_is_read() -> None:
    """The parser sees the package's real edges (a guard against a test that passes because it reads nothing)."""
    runtime, every = graphs()
    assert "cnet_env.sim.registry" in runtime["cnet_env.sim.config"]
    assert "cnet_env.sim.config" in runtime["cnet_env.envs.pettingzoo_env"]
    # from cnet_env.evaluation import continuous
    assert "cnet_env.evaluation.continuous" in runtime["cnet_env.evaluation.modes"]
    assert "cnet_env.theory.pricing" in every["cnet_env.sim.channels"]  # inside a method
    assert "cnet_env.theory.pricing" not in runtime["cnet_env.sim.channels"]  # TYPE_CHECKING only
    assert {layer_of(name) for name in MODULES} == set(LAYERS) | {None}
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]


def test_no_import_cycle() -> None:
    """Every folder: no cycle through module-level imports, ``if TYPE_CHECKING:`` ones counted."""
    graph = {name: {target for node in module_level_and_typing(tree.body) for target in resolve(name, node)
                    if target != name} for name, tree in trees().items()}
    assert "cnet_env.theory.pricing" in graph["cnet_env.sim.channels"]  # under TYPE_CHECKING: counted here
    cycle = find_cycle(graph)
    assert cycle is None, "import cycle (TYPE_CHECKING imports counted): " + " -> ".join(cycle or ())


def test_package_folders_import_only_downwards() -> None:
    """cnet_env < training < baselines < benchmarks, for every import (inside functions and TYPE_CHECKING too)."""
    _, every = graphs()
    assert "training.sb3_run" in every["baselines.topologies"]  # the parser sees the cross-folder edges
    wrong = [f"{importer} imports {target}" for importer, targets in sorted(every.items()) for target in sorted(targets)
             if PACKAGES[target.split(".")[0]] > PACKAGES[importer.split(".")[0]]]
    assert not wrong, "imports against the folders' layers (cnet_env < training < baselines < benchmarks):\n" + (
        "\n".join(wrong))


def test_function_level_imports_only_defer_optional_dependencies() -> None:
    """A module of training/, baselines/ or benchmarks/ imports another module of the folders inside a function
    only where that module loads an optional dependency (torch, SB3, Ray, ...) that the importer does not load."""
    tree_of = trees()
    runtime, _ = graphs()
    heavy = reaches_optional(runtime, tree_of)
    assert "torch" in heavy["training.sb3_run"] and not heavy["training.hyperparameters"]
    wrong = []
    for name, tree in sorted(tree_of.items()):
        if name.startswith("cnet_env"):
            continue
        for node in function_level_imports(tree):
            for target in resolve(name, node):
                if not heavy[target] - heavy[name]:
                    wrong.append(f"{MODULES[name].relative_to(ROOT)}:{node.lineno} imports {target} inside a "
                                 f"function (it loads no optional dependency that {name} does not: import it at "
                                 "the top)")
    assert not wrong, "\n".join(wrong)


def test_layers_import_only_downwards() -> None:
    _, every = graphs()
    wrong = []
    for importer, targets in sorted(every.items()):
        layer = layer_of(importer)
        if layer is None:
            continue
        for target in sorted(targets):
            other = layer_of(target)
            if other is None:
                wrong.append(f"{importer} imports {target}, a top-level module (public re-export or shim)")
            elif other != layer and LAYERS[other] >= LAYERS[layer]:
                wrong.append(f"{importer} ({layer}, rank {LAYERS[layer]}) imports {target} "
                             f"({other}, rank {LAYERS[other]})")
    assert not wrong, "imports against the layers:\n" + "\n".join(wrong)


def test_the_channel_registry_breaks_the_config_cycle() -> None:
    """The configuration reads the registry, not the channels; the registry imports nothing of the package."""
    _, every = graphs()
    assert "cnet_env.sim.channels" not in every["cnet_env.sim.config"]
    assert every["cnet_env.sim.registry"] == set()
    assert not {name for name in every["cnet_env.theory"] | every["cnet_env.theory.pricing"]
                if not name.startswith("cnet_env.theory")}


@pytest.mark.parametrize("name", sorted(MODULES))
def test_no_module_over_800_lines(name: str) -> None:
    lines = len(MODULES[name].read_text(encoding="utf-8").splitlines())
    assert lines <= MAX_LINES, f"{MODULES[name].relative_to(ROOT)} has {lines} lines (at most {MAX_LINES})"


def test_registered_channels_still_validate() -> None:
    """``ConsensusConfig(mac=...)`` accepts the package's channels and one registered later, refuses others."""
    from cnet_env.sim.channels import IdealChannel, register_channel, unregister_channel
    from cnet_env.sim.config import MAC_NAMES, ConsensusConfig

    assert MAC_NAMES == ("tdma", "aloha", "slotted_aloha", "bernoulli", "ideal", "csma")
    assert ConsensusConfig(mac="aloha").mac == "aloha"
    with pytest.raises(ValueError, match="mac must be one of"):
        ConsensusConfig(mac="architecture_test")

    class LateChannel(IdealChannel):
        name = "architecture_test"

    register_channel(LateChannel)
    try:
        assert ConsensusConfig(mac="architecture_test").mac == "architecture_test"
    finally:
        unregister_channel("architecture_test")
    with pytest.raises(ValueError, match="mac must be one of"):
        ConsensusConfig(mac="architecture_test")


def test_public_paths_still_import() -> None:
    """The public entry points import; the old flat paths (shims before 0.2.0) are gone."""
    import cnet_env
    import cnet_env.evaluation
    import cnet_env.policies
    import cnet_env.theory
    from cnet_env.sim import config, core

    assert cnet_env.ConsensusConfig is config.ConsensusConfig and cnet_env.ConsensusCore is core.ConsensusCore
    assert callable(cnet_env.parallel_env) and callable(cnet_env.env) and callable(cnet_env.raw_env)
    assert callable(cnet_env.evaluation.evaluate) and callable(cnet_env.theory.et_aloha_cost_exact)
    assert all(hasattr(cnet_env.policies, name) for name in cnet_env.policies.__all__)
    assert all(hasattr(cnet_env.theory, name) for name in cnet_env.theory.__all__)
    assert all(hasattr(cnet_env.evaluation, name) for name in cnet_env.evaluation.__all__)
    old = {"config", "core", "estimators", "protocol", "sweeps", "references", "vec_env"}
    assert not old & {path.stem for path in PACKAGE.glob("*.py")}, "an old flat path is back"
