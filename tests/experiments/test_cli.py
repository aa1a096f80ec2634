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

from cnet_env.evaluation.progress import ProgressBar
from cnet_env.experiments import cli, files
from cnet_env.experiments.cli import Flat, config_kwargs
from cnet_env.experiments.files import DamagedFileError
from cnet_env.sim.config import ConsensusConfig

REPO = Path(__file__).resolve().parents[2]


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
    text = files.dumps(value)
    assert "NaN" not in text and "Infinity" not in text
    assert strict_json(text) == {"a": None, "b": [None, None, 1.5], "c": None, "d": 3, "e": [True, "x/y"],
                                 "f": [1.0, None], "g": None}
    with pytest.raises(TypeError, match="object"):
        files.dumps({"x": object()})


def test_write_and_read_json(tmp_path):
    path = files.write_json(tmp_path / "out.json", {"x": math.nan, "config": ConsensusConfig(n_agents=4)})
    assert [p.name for p in tmp_path.iterdir()] == ["out.json"]  # no temporary file left
    data = files.read_json(path, keys=("x", "config"))
    assert data["x"] is None and ConsensusConfig(**data["config"]) == ConsensusConfig(n_agents=4)

    path.write_text('{"x": 1, "conf')  # truncated
    with pytest.raises(DamagedFileError) as info:
        files.read_json(path)
    assert info.value.path == path and str(path) in str(info.value) and "truncated" in str(info.value)
    path.write_text('{"x": 1}')
    with pytest.raises(DamagedFileError, match="config"):
        files.read_json(path, keys=("x", "config"))
    with pytest.raises(FileNotFoundError, match="nope.json"):
        files.read_json(tmp_path / "nope.json")


# ---------------------------------------------------------------------------------------------------------------
# configs and parsing
# ---------------------------------------------------------------------------------------------------------------
def test_config_kwargs_rebuild_the_config_from_its_own_fields():
    init_fields = [f.name for f in dataclasses.fields(ConsensusConfig) if f.init]
    for config in (ConsensusConfig(), ConsensusConfig(mac="tdma", tau=0.1, slot=0.3, n_agents=4),
                   ConsensusConfig(mac="bernoulli", loss_prob=0.3, comm_cost=0.2, max_cycles=7)):
        kwargs = config_kwargs(config)
        # every constructor field, none of the derived ones; mac_params only where given (saved configs stay as
        # they were)
        assert list(kwargs) == [name for name in init_fields if name != "mac_params"]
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
    with ProgressBar(3000, "slow", delay=0.0) as bar:
        for steps in (1000, 2000, 3000):
            bar(steps)
    err = capsys.readouterr().err
    assert "slow" in err and "3.00k/3.00k" in err
    with ProgressBar(3000, "quick", delay=60.0) as bar:
        bar(1000)
    assert capsys.readouterr().err == ""  # an evaluation shorter than the delay stays silent


def test_the_progress_bar_steps_from_a_resumed_count_and_writes_above_itself(capsys):
    """The one bar of the trainers and the task runner: stepped by :meth:`update` from ``initial`` (a resumed run),
    a postfix after it, and messages on stderr whether it is drawn or not (a disabled bar still prints them)."""
    with ProgressBar(10, "gens", unit="gen", delay=0.0, initial=4) as bar:
        bar.update(1, "mean J 0.5")
        bar.update(2)
        bar.write("gens: task 3 failed; retrying")
    err = capsys.readouterr().err
    assert "7/10" in err and "mean J 0.5" in err and "gens: task 3 failed; retrying\n" in err
    with ProgressBar(10, "off", disable=True) as bar:
        bar.update(5)
        bar.write("off: a warning")
    assert capsys.readouterr().err == "off: a warning\n"


def test_warn_if_imprecise(capsys):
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


@pytest.mark.slow  # end to end: two CLI runs of a grid of loads (the backends' seeding per task: test_ray_backends)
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


# ---------------------------------------------------------------------------------------------------------------
# values and output paths refused before the work
# ---------------------------------------------------------------------------------------------------------------
def _usage_error(main, argv, capsys) -> str:
    """Run ``main(argv)``, expect exit status 2, return the one error line it printed."""
    with pytest.raises(SystemExit) as info:
        main(argv)
    assert info.value.code == 2
    lines = [line for line in capsys.readouterr().err.splitlines() if not line.startswith("usage:")]
    assert len(lines) == 1, lines
    return lines[0]


def test_check_option_names_the_flag_and_the_range(capsys):
    cli.check_option("p", "--n", 3, low=2, integer=True)
    cli.check_option("p", "--x", 0.5, low=0.0, low_open=True)
    for flag, value, allowed, message in (
            ("--seed", -1, dict(low=0, integer=True), "--seed must be an integer >= 0, got -1"),
            ("--n", 2.0, dict(low=2, integer=True), "--n must be an integer >= 2, got float 2.0"),
            ("--x", math.nan, dict(low=0.0, low_open=True), "--x must be finite, got nan"),
            ("--x", 0.0, dict(low=0.0, low_open=True), "--x must be > 0, got 0.0")):
        assert _usage_error(lambda argv, f=flag, v=value, a=allowed: cli.check_option("p", f, v, **a), [], capsys) == \
            f"p: error: {message}"


def test_output_folder_and_file_are_checked_and_made(tmp_path, capsys):
    """A missing folder (and its parents) is created; a file where a folder is wanted, a folder where a file is
    wanted, or a folder under a file, is one error line naming the option."""
    assert cli.output_folder("p", "--dir", tmp_path / "a" / "b") == tmp_path / "a" / "b"
    assert (tmp_path / "a" / "b").is_dir() and list((tmp_path / "a" / "b").iterdir()) == []  # no probe left
    assert cli.output_file("p", "--json", tmp_path / "c" / "out.json") == tmp_path / "c" / "out.json"
    assert (tmp_path / "c").is_dir() and not (tmp_path / "c" / "out.json").exists()
    blocker = tmp_path / "file"
    blocker.write_text("x")
    assert _usage_error(lambda argv: cli.output_folder("p", "--dir", blocker), [], capsys) == \
        f"p: error: --dir {blocker}: is a file, not a folder"
    assert _usage_error(lambda argv: cli.output_file("p", "--json", tmp_path), [], capsys) == \
        f"p: error: --json {tmp_path}: is a folder, not a file"
    line = _usage_error(lambda argv: cli.output_file("p", "--csv", blocker / "x.csv"), [], capsys)
    assert line == f"p: error: --csv {blocker / 'x.csv'}: its folder {blocker}: is a file, not a folder"
    line = _usage_error(lambda argv: cli.output_folder("p", "--dir", blocker / "sub"), [], capsys)
    assert line.startswith(f"p: error: --dir {blocker / 'sub'}: cannot create or write the folder")


def _no_work(*args, **kwargs):
    pytest.fail("the work started before the options were checked")


@pytest.mark.parametrize("argv, message", [
    (["--seed", "-1"], "--seed must be an integer >= 0, got -1"),
    (["--n-copies", "0"], "--n-copies must be an integer >= 2, got 0"),
    (["--steps", "0"], "--steps must be an integer >= 1, got 0"),
    (["--warmup-steps", "-1"], "--warmup-steps must be an integer >= 0, got -1"),
    (["--out", "{tmp}"], "--out {tmp}: is a folder, not a file"),
    (["--figure-dir", "{tmp}/file"], "--figure-dir {tmp}/file: is a file, not a folder"),
    (["--generalist", "models/generalist_aloha", "--generalist-out", "{tmp}"],
     "--generalist-out {tmp}: is a folder, not a file"),
])
def test_topologies_refuses_values_and_paths_before_the_study(argv, message, tmp_path, monkeypatch, capsys):
    from baselines import topologies

    (tmp_path / "file").write_text("x")
    for work in ("print_lineages", "run", "run_learned", "run_generalist", "plot"):
        monkeypatch.setattr(topologies, work, _no_work)
    argv = [a.format(tmp=tmp_path) for a in argv]
    assert _usage_error(topologies.main, argv, capsys) == \
        f"python -m baselines.topologies: error: {message.format(tmp=tmp_path)}"


def test_topologies_makes_a_missing_figure_folder(tmp_path, monkeypatch):
    from baselines import topologies

    monkeypatch.setattr(topologies, "print_lineages", lambda: None)
    monkeypatch.setattr(topologies, "plot", lambda options: [])
    assert topologies.main(["--plot-only", "--figure-dir", str(tmp_path / "new" / "figs")]) == 0
    assert (tmp_path / "new" / "figs").is_dir()


@pytest.mark.parametrize("argv, message", [
    (["--seed", "-1"], "--seed must be an integer >= 0, got -1"),
    (["--workers", "0"], "--workers must be an integer >= 1, got 0"),
    (["--n-copies", "0"], "--n-copies must be an integer >= 2, got 0"),
    (["--rel-stderr", "nan"], "--rel-stderr must be finite, got nan"),
    (["--max-steps", "0"], "--max-steps must be an integer >= 1, got 0"),
    (["--cells-dir", "{tmp}/file"], "--cells-dir {tmp}/file: is a file, not a folder"),
    (["--csv", "{tmp}"], "--csv {tmp}: is a folder, not a file"),
    (["--n-agents", "2", "1000000000"], "n_agents 1000000000 × n_copies 128 need at least"),
])
def test_generalist_table_refuses_values_and_paths_before_the_cells(argv, message, tmp_path, monkeypatch, capsys):
    """Each of these failed in every cell, retried 3 times after the cell's calibration (104-113 s), then gave a
    traceback (or, for the paths, failed after the table was scored)."""
    from cnet_env.experiments import backends
    from training import generalist_table

    (tmp_path / "file").write_text("x")
    monkeypatch.setattr(backends, "run_tasks", _no_work)
    argv = ["generalist_aloha", *(a.format(tmp=tmp_path) for a in argv)]
    line = _usage_error(generalist_table.main, argv, capsys)
    assert line.startswith(f"python -m training.generalist_table: error: {message.format(tmp=tmp_path)}")


def test_generalist_output_dir_that_is_a_file_is_refused_before_the_warm_start(tmp_path, monkeypatch, capsys):
    from training import generalist

    (tmp_path / "file").write_text("x")
    monkeypatch.setattr(generalist, "train_generalist", _no_work)
    assert _usage_error(generalist.main, ["--output-dir", str(tmp_path / "file")], capsys) == \
        f"python -m training.generalist: error: --output-dir {tmp_path / 'file'}: is a file, not a folder"


def test_evaluate_and_rescore_check_json_and_seed_before_scoring(tmp_path, monkeypatch, capsys):
    """``training.evaluate --json DIR`` and ``training.models rescore --json DIR`` failed after the evaluation;
    ``rescore --seed -1`` gave a traceback."""
    from training import evaluate, models

    monkeypatch.setattr(evaluate, "load_trained", _no_work)
    monkeypatch.setattr(models, "rescore", _no_work)
    assert _usage_error(evaluate.main, ["models/n2_aloha_load0.6", "--json", str(tmp_path)], capsys) == \
        f"python -m training.evaluate: error: --json {tmp_path}: is a folder, not a file"
    assert _usage_error(models.main, ["rescore", "n2_aloha_load0.6", "--json", str(tmp_path)], capsys) == \
        f"python -m training.models: error: --json {tmp_path}: is a folder, not a file"
    assert _usage_error(models.main, ["rescore", "n2_aloha_load0.6", "--seed", "-1"], capsys) == \
        "python -m training.models: error: --seed must be an integer >= 0, got -1"


def test_searched_and_conditioned_rules_refuse_a_size_that_cannot_fit(monkeypatch, capsys):
    """At --n-agents 10**6 and more they ran into numpy's _ArrayMemoryError; the generalist only after its
    calibration had started. Now the size is refused before any array, as the PPO loader does."""
    from training import evaluate, generalist
    from training.generalist import load_generalist_run
    from training.search import load_search_run

    searched = load_search_run("models/n2_aloha_load0.6")
    with pytest.raises(ValueError, match=r"n_agents 1000000000 × n_copies 128 need at least .* GiB"):
        searched.check_size(10**9, 128)
    searched.check_size(2, 128)
    family = load_generalist_run("models/generalist_aloha")
    monkeypatch.setattr(generalist, "calibrate_rule", _no_work)
    with pytest.raises(ValueError, match=r"n_agents 1000000000 × n_copies 32 need at least"):
        family.at(10**9, 0.5)
    monkeypatch.setattr(evaluate, "evaluate_run", _no_work)
    line = _usage_error(evaluate.main, ["models/generalist_aloha", "--n-agents", "1000000000", "--target-load",
                                        "0.5"], capsys)
    assert line.startswith("python -m training.evaluate: error: n_agents 1000000000 × n_copies 128 need at least")


def test_available_memory_counts_the_address_space_limit(monkeypatch):
    """Under ``ulimit -v`` the allocation fails long before the machine's memory is used: the check counts it."""
    import resource

    from training.memory import _available_memory, check_memory

    check_memory(2, 4_000_000, tau_steps=10, frame_stack=0, width=0, hidden=0)  # 2.4 GB: fits this machine
    real = resource.getrlimit
    monkeypatch.setattr(resource, "getrlimit", lambda which: (
        (_vm_size() + 2**30, resource.RLIM_INFINITY) if which == resource.RLIMIT_AS else real(which)))
    assert _available_memory() <= 2**30
    with pytest.raises(ValueError, match="lower --n-agents or --n-copies"):
        check_memory(2, 4_000_000, tau_steps=10, frame_stack=0, width=0, hidden=0)


def _vm_size() -> int:
    with open("/proc/self/status", encoding="ascii") as handle:
        return next(int(line.split()[1]) * 1024 for line in handle if line.startswith("VmSize:"))


@pytest.mark.parametrize("argv, message", [
    (["--algo", "sb3_ppo", "--n-copies", "1000000000"], "n_agents 2 × n_copies 1000000000 need at least"),
    (["--algo", "sb3_ppo", "--n-agents", "100000000"], "n_agents 100000000 × n_copies 64 need at least"),
    (["--algo", "ppo", "--ppo-copies", "1000000000"], "n_agents 2 × n_copies 1000000000 need at least"),
    (["--target-load", "0.5", "--n-agents", "100000000"], "n_agents 100000000 × n_copies 512 need at least"),
])
def test_training_refuses_a_size_that_cannot_fit_before_the_run_folder(argv, message, tmp_path, monkeypatch, capsys):
    """PPO at a huge --n-copies or --n-agents ran into a MemoryError building its environment."""
    from training import train

    monkeypatch.setattr(train, "train", _no_work)
    line = _usage_error(train.main, [*argv, "--output-dir", str(tmp_path / "run")], capsys)
    assert line.startswith(f"python -m training.train: error: {message}")
    assert not (tmp_path / "run").exists()


def test_plane_refuses_no_folders_and_an_empty_table(tmp_path, capsys):
    from training import plane

    assert "give one or more folders: SWEEP_DIR" in _usage_error(plane.main, [], capsys)
    (tmp_path / "sweep.json").write_text("[]")
    (tmp_path / "comparison.json").write_text("[]")
    assert "no deterministic learned policy" in _usage_error(plane.main, [str(tmp_path)], capsys)


def test_plot_labels_learned_points_by_method_and_by_what_set_the_load():
    """A search's sweep was labelled "learned PPO ... λ=0"."""
    from training.plot import learned_label, swept_value

    searched = {"trainer": "search", "features": "shaped_threshold", "deterministic": True, "target_load": 0.6,
                "comm_cost": 0.0}
    ppo = {"trainer": "sb3", "algo": "ppo", "features": "bounded", "deterministic": False, "target_load": None,
           "comm_cost": 0.04}
    a2c = {**ppo, "algo": "a2c", "deterministic": True, "target_load": 0.4}
    assert learned_label(searched) == "learned searched rule, deterministic"
    assert learned_label(ppo) == "learned PPO, bounded features, sampled"
    assert learned_label(a2c) == "learned A2C, bounded features, deterministic"
    assert swept_value(searched) == ("target_load", 0.6) and swept_value(a2c) == ("target_load", 0.4)
    assert swept_value(ppo) == ("comm_cost", 0.04)


def test_report_says_where_a_row_is_at_the_nearest_simulated_load(tmp_path, capsys):
    """``--rho 0.2`` showed the grid's 0.209 rows as if they were 0.2."""
    from baselines import report

    path = tmp_path / "points.csv"
    columns = "scheme,n_agents,rho,normalized_cost,stderr,theory,z_theory,loss_rate,p_theory"
    path.write_text(f"{columns}\nTT/TDMA,2,0.2091,3.3,0.01,3.33,-0.6,0,0\nTT/TDMA,2,0.5,2.0,0.01,2.0,0.1,0,0\n")
    report.main([str(path), "--n-agents", "2", "--rho", "0.2", "0.5"])
    captured = capsys.readouterr()
    rows = [line for line in captured.out.splitlines() if line.startswith("| 2 |")]
    assert rows[0].startswith("| 2 | 0.209 (nearest to 0.2) | TT/TDMA |")
    assert rows[1].startswith("| 2 | 0.5 | TT/TDMA |")
    assert captured.err == (f"python -m baselines.report: warning: ρ = 0.2 was not simulated in {path}: its rows "
                            "show the nearest simulated load, 0.2091\n")
