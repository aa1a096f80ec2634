"""The shared command-line layer (:mod:`cnet_env.experiments.cli`) and every command line built on it.

Options from dataclasses (one flag per field, help from the field docstrings, the system's fields picked up
from :class:`~cnet_env.sim.config.ConsensusConfig` itself), usage lines that name the real command, usage errors
with status 2, JSON without NaN, progress bars and precision warnings on stderr.
"""

from __future__ import annotations

import dataclasses
import importlib
import json
import math
import subprocess
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated

import numpy as np
import pytest

from cnet_env.experiments import cli
from cnet_env.experiments.cli import DamagedFileError, Flat, config_kwargs
from cnet_env.sim.config import ConsensusConfig

REPO = Path(__file__).resolve().parents[1]


def strict_json(text: str):
    def reject(constant: str):
        raise ValueError(f"non-JSON constant {constant}")

    return json.loads(text, parse_constant=reject)


# ---------------------------------------------------------------------------------------------------------------
# JSON
# ---------------------------------------------------------------------------------------------------------------
def test_json_never_holds_nan():
    value = {"a": math.nan, "b": [math.inf, -math.inf, 1.5], "c": np.float64("nan"), "d": np.int64(3),
             "e": (np.bool_(True), Path("x/y")), "f": np.array([1.0, np.nan]), "g": None}
    text = cli.dumps(value)
    assert "NaN" not in text and "Infinity" not in text
    assert strict_json(text) == {"a": None, "b": [None, None, 1.5], "c": None, "d": 3, "e": [True, "x/y"],
                                 "f": [1.0, None], "g": None}
    with pytest.raises(TypeError, match="object"):
        cli.dumps({"x": object()})


def test_write_and_read_json(tmp_path):
    path = cli.write_json(tmp_path / "out.json", {"x": math.nan, "config": ConsensusConfig(n_agents=4)})
    assert [p.name for p in tmp_path.iterdir()] == ["out.json"]  # no temporary file left
    data = cli.read_json(path, keys=("x", "config"))
    assert data["x"] is None and ConsensusConfig(**data["config"]) == ConsensusConfig(n_agents=4)

    path.write_text('{"x": 1, "conf')  # truncated
    with pytest.raises(DamagedFileError) as info:
        cli.read_json(path)
    assert info.value.path == path and str(path) in str(info.value) and "truncated" in str(info.value)
    path.write_text('{"x": 1}')
    with pytest.raises(DamagedFileError, match="config"):
        cli.read_json(path, keys=("x", "config"))
    with pytest.raises(FileNotFoundError, match="nope.json"):
        cli.read_json(tmp_path / "nope.json")


# ---------------------------------------------------------------------------------------------------------------
# configs and parsing
# ---------------------------------------------------------------------------------------------------------------
def test_config_kwargs_rebuild_the_config_from_its_own_fields():
    init_fields = [f.name for f in dataclasses.fields(ConsensusConfig) if f.init]
    for config in (ConsensusConfig(), ConsensusConfig(mac="tdma", tau=0.1, slot=0.3, n_agents=4),
                   ConsensusConfig(mac="bernoulli", loss_prob=0.3, comm_cost=0.2, max_cycles=7)):
        kwargs = config_kwargs(config)
        assert list(kwargs) == init_fields  # every constructor field, none of the derived ones
        assert ConsensusConfig(**kwargs) == config
    # slot = tau is given back as None, so the same keywords follow a changed tau
    kwargs = config_kwargs(ConsensusConfig(tau=0.1))
    assert kwargs["slot"] is None and ConsensusConfig(**{**kwargs, "tau": 0.2}).slot == pytest.approx(0.2)
    assert "render_mode" not in config_kwargs(ConsensusConfig(), exclude=("render_mode",))


@dataclass
class _Options:
    """Options of a test command."""

    system: Annotated[ConsensusConfig, Flat] = field(default_factory=lambda: ConsensusConfig(n_agents=5))
    """The system."""
    scale: float | None = 1.0
    """A scale (None: none)."""
    verbose: bool = False
    """Say more."""


def test_a_held_consensus_config_contributes_all_its_fields_as_flat_flags(capsys):
    options = cli.parse(_Options, ["--mac", "tdma", "--slot", "0.3", "--tau", "0.1", "--scale", "none"], prog="t")
    assert options.system == ConsensusConfig(n_agents=5, mac="tdma", slot=0.3, tau=0.1)
    assert options.scale is None and options.verbose is False
    assert cli.parse(_Options, ["--scale", "null", "--verbose"], prog="t").scale is None
    # defaults are the held instance's constructor values (slot None, not its normalised 0.1)
    assert cli.parse(_Options, ["--tau", "0.5"], prog="t").system.slot == pytest.approx(0.5)
    # a default instance (a saved config) sets the defaults
    saved = _Options(system=ConsensusConfig(n_agents=3, comm_cost=0.7), scale=2.0)
    parsed = cli.parse(_Options, ["--scale", "3"], prog="t", default=saved)
    assert parsed.system == saved.system and parsed.scale == 3.0

    with pytest.raises(SystemExit) as excinfo:
        cli.parse(_Options, ["--help"], prog="python -m test.command")
    assert excinfo.value.code == 0
    text = " ".join(capsys.readouterr().out.split())
    assert text.startswith("usage: python -m test.command")
    # the flags are ConsensusConfig's own init fields, whatever they are today, with their docstrings
    for f in dataclasses.fields(ConsensusConfig):
        flag = "--" + f.name.replace("_", "-")
        if f.init and f.name not in cli.HIDDEN_CONFIG_FIELDS:
            assert flag + " " in text or flag + ", --no-" in text, flag  # a bool shows --flag, --no-flag
        else:
            assert flag not in text, flag
    assert "Number of agents N" in text and "Say more." in text

    with pytest.raises(SystemExit) as excinfo:
        cli.parse(_Options, ["--n-agents", "1"], prog="t")  # ConsensusConfig's own validation
    assert excinfo.value.code == 2
    assert "n_agents" in capsys.readouterr().err


def test_given_flags_and_errors(capsys):
    assert cli.given_flags(["--eval-after", "--n-agents", "3", "--no-progress-bar", "--seed=4", "x", "--",
                            "--later"]) == {"eval_after", "n_agents", "no_progress_bar", "progress_bar", "seed"}
    with pytest.raises(SystemExit) as excinfo:
        cli.error("python -m x", "--rho must be > 0, got -1")
    assert excinfo.value.code == 2
    assert capsys.readouterr().err.splitlines() == ["usage: python -m x [-h] [OPTIONS]",
                                                    "python -m x: error: --rho must be > 0, got -1"]
    with pytest.raises(SystemExit):
        cli.error("python -m x", "out/: cannot be written", usage=False)
    assert capsys.readouterr().err.splitlines() == ["python -m x: error: out/: cannot be written"]


def test_progress_bar_and_precision_warning(capsys):
    with cli.EvaluationProgress(3000, "slow", delay=0.0) as bar:
        for steps in (1000, 2000, 3000):
            bar(steps)
    err = capsys.readouterr().err
    assert "slow" in err and "3.00k/3.00k" in err
    with cli.EvaluationProgress(3000, "quick", delay=60.0) as bar:
        bar(1000)
    assert capsys.readouterr().err == ""  # an evaluation shorter than the delay stays silent

    assert not cli.warn_if_imprecise("p", "x", 2.0, 0.01, 0.01)
    assert capsys.readouterr().err == ""
    assert cli.warn_if_imprecise("p", "ET at 0.3", 2.0, 0.1, 0.01)
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("p: warning: ET at 0.3: error target not reached")
    assert cli.warn_if_imprecise("p", "never sends", math.nan, math.nan, 0.01)


# ---------------------------------------------------------------------------------------------------------------
# every command line
# ---------------------------------------------------------------------------------------------------------------
COMMANDS = ["training.train", "training.evaluate", "training.sweep", "training.plot", "baselines.evaluate",
            "baselines.reproduce", "baselines.report", "baselines.theory_table", "benchmarks"]


@pytest.mark.parametrize("module", COMMANDS)
def test_usage_line_names_the_command(module, capsys):
    name = module if module != "benchmarks" else "benchmarks.__main__"
    main = importlib.import_module(name).main
    with pytest.raises(SystemExit) as excinfo:
        main(["--help"])
    assert excinfo.value.code == 0
    assert capsys.readouterr().out.startswith(f"usage: python -m {module} ")


def test_baselines_package_lists_its_commands(capsys):
    from baselines.__main__ import main

    assert main(["--help"]) == 0
    out = capsys.readouterr().out
    for command in ("baselines.evaluate", "baselines.reproduce", "baselines.report", "baselines.theory_table"):
        assert f"python -m {command}" in out
    assert main(["--bogus"]) == 2


def test_report_and_theory_table_errors(tmp_path, capsys):
    from baselines import report, theory_table

    missing = tmp_path / "none.csv"
    with pytest.raises(SystemExit) as excinfo:
        report.main([str(missing)])
    assert excinfo.value.code == 2 and str(missing) in capsys.readouterr().err
    with pytest.raises(SystemExit) as excinfo:
        theory_table.main(["--n-agents", "1"])
    assert excinfo.value.code == 2 and "--n-agents" in capsys.readouterr().err
    theory_table.main(["--n-agents", "2"])
    assert "| 2 |" in capsys.readouterr().out


def test_benchmarks_cli_sections(capsys):
    from benchmarks.__main__ import SECTIONS, BenchmarkArgs, main, parse_sections

    args = cli.parse(BenchmarkArgs, ["--only", "core,scaling", "--only", "training", "--skip", "core"], prog="b")
    assert parse_sections(args.only, "--only") == ["core", "scaling", "training"]
    assert parse_sections(args.skip, "--skip") == ["core"] and parse_sections((), "--only") == []
    assert set(SECTIONS) >= {"core", "scaling", "training"}
    with pytest.raises(SystemExit) as excinfo:
        main(["--only", "nonsense"])
    assert excinfo.value.code == 2 and "nonsense" in capsys.readouterr().err


def test_fig1_tolerance_has_its_own_name():
    from baselines import reproduce
    from cnet_env.experiments import sweeps

    assert reproduce.FIG1_TDMA_LOAD_RTOL == 0.04 and sweeps.TDMA_LOAD_RTOL == 1e-9
    assert not hasattr(reproduce, "TDMA_LOAD_RTOL")  # no second constant of that name


def test_baselines_evaluate_max_steps_is_exact():
    """``--max-steps 2000`` runs 2000 measured steps even where a chunk of the stopping rule is longer (here about
    4000 steps: 1000 steps per mean inter-event time), and the JSON is strict (no NaN)."""
    done = subprocess.run(
        [sys.executable, "-m", "baselines.evaluate", "--policy", "et", "--mac", "aloha", "--n-agents", "2", "--rho",
         "0.2", "--steps-per-event", "1000", "--n-copies", "8", "--max-steps", "2000", "--target-rel-stderr",
         "1e-4", "--json", "--grid"], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr[-2000:]
    record = strict_json(done.stdout)
    assert record["steps"] == 2000
    assert not record["target_reached"]
    assert "warning" in done.stderr and "target" in done.stderr  # the missed error target is said, on stderr


def test_progress_kwargs_only_where_taken():
    def takes(point, *, progress=None):
        return progress

    def does_not(point, *, seed=0):
        return seed

    def bar(steps):
        return None

    assert cli.progress_kwargs(takes, bar) == {"progress": bar}
    assert cli.progress_kwargs(does_not, bar) == {}
    assert cli.progress_kwargs(takes, None) == {}


def test_baselines_evaluate_grid_of_loads_is_the_same_for_any_number_of_workers():
    """Several ``--rho`` values: one task per point, point i seeded from (seed, i); one worker or two give the
    same records (wall times aside), as a JSON array in the order of the loads."""
    def run(workers: str) -> list[dict]:
        done = subprocess.run(
            [sys.executable, "-m", "baselines.evaluate", "--policy", "tt", "--mac", "tdma", "--n-agents", "3",
             "--rho", "0.25", "0.5", "--target-rel-stderr", "0.02", "--json", "--no-progress", "--workers", workers],
            cwd=REPO, capture_output=True, text=True, timeout=300)
        assert done.returncode == 0, done.stderr[-2000:]
        return json.loads(done.stdout)

    one, two = run("1"), run("2")
    assert [r["rho"] for r in one] == [0.25, 0.5] and [r["point_index"] for r in one] == [0, 1]
    strip = lambda records: [{k: v for k, v in r.items() if k != "wall_time"} for r in records]  # noqa: E731
    assert strip(one) == strip(two)


@pytest.mark.parametrize("flag", [["--no-bridge"], ["--variance-reduction", "plain"]])
def test_grid_only_flags_on_an_event_answer_are_usage_errors(flag, capsys):
    """ET on aloha is answered event by event (no grid): a flag that only changes grid runs is refused, naming the
    flag and the way out (--grid), before anything runs; with --grid it is accepted."""
    from baselines import evaluate as cli_evaluate

    base = ["--policy", "et", "--mac", "aloha", "--n-agents", "3", "--rho", "0.5", "--no-progress"]
    with pytest.raises(SystemExit) as exit_info:
        cli_evaluate.main(base + flag)
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert flag[0] in err and "event by event" in err and "--grid" in err
    assert cli_evaluate.main(base + flag + ["--grid", "--target-rel-stderr", "0.2", "--json"]) == 0
