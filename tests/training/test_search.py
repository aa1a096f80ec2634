"""``training.train --algo search``: the run folder, resume by replay, the loaders, export (tiny budgets)."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("cma")
pytest.importorskip("stable_baselines3")

from cnet_env.evaluation import evaluate  # noqa: E402
from cnet_env.experiments.files import DamagedFileError  # noqa: E402
from cnet_env.policies.shaped import ShapedThreshold  # noqa: E402
from training import (
    manifest,
    models,  # noqa: E402
)
from training.evaluate import evaluate_run  # noqa: E402
from training.run_kinds import load_trained  # noqa: E402
from training.train import train  # noqa: E402
from training.train_config import TrainConfig  # noqa: E402

TINY = dict(n_agents=2, mac="aloha", target_load=0.5, population=4, copies_per_candidate=4, search_warmup_steps=50,
            search_measure_steps=300, eval_copies=16, eval_rel_stderr=0.05, eval_max_steps=5000, eval_after=False,
            progress_bar=False, seed=7)


# Every test that needs a search trained (the module fixtures: three tiny runs, then one resumed to 4 generations,
# about 1.5 CPU-minutes, mostly the final calibration's warm-ups) or trains one itself is end to end: slow.
SEARCH_RUN = pytest.mark.slow


def _run(folder: Path, **changes) -> dict:
    cfg = TrainConfig.from_flat(**{**TINY, "output_dir": str(folder), **changes})
    assert cfg.algo is None and cfg.method == "search"  # the default at a load budget
    return train(cfg)


@pytest.fixture(scope="module")
def resumed_pair(tmp_path_factory):
    """The same search run straight through 3 generations, and as 2 generations resumed to 3."""
    root = tmp_path_factory.mktemp("search")
    straight = _run(root / "straight", generations=3)
    _run(root / "split", generations=2)
    resumed = _run(root / "split", generations=3, resume=True)
    return root, straight, resumed


@SEARCH_RUN
def test_a_search_run_folder_is_a_trained_trigger(resumed_pair):
    """config.json, the checkpoint, final/{trigger,progress,decision}.json; training.evaluate reads it (the rule,
    the generations, the agent-steps) and scores it with the evaluation every trigger gets."""
    root, straight, _ = resumed_pair
    run_dir = root / "straight"
    for name in ("config.json", "checkpoints/search.json", "final/trigger.json", "final/progress.json",
                 "final/decision.json", "summary.json"):
        assert (run_dir / name).is_file(), name
    assert straight["generations"] == 3 and straight["exit_status"] == 0
    run = load_trained(run_dir)
    assert run.trainer == "search" and run.iteration == 3 and run.num_timesteps == straight["num_timesteps"] > 0
    policy = run.policy(run.env_config, True)
    assert isinstance(policy, ShapedThreshold)
    record = evaluate_run(run_dir, n_copies=16, rel_stderr=0.05, max_steps=3000, seed=1)
    assert record["trainer"] == "search" and record["load"] > 0 and record["normalized_cost"] > 0
    # the record is evaluate()'s grid answer for the same rule and seed
    direct = evaluate(policy, run.env_config, n_copies=16, target_rel_stderr=0.05, max_steps=3000, seed=1)
    assert record["normalized_cost"] == direct.normalized_cost and direct.discretization_error == 0


@SEARCH_RUN
def test_resume_replays_the_search_exactly(resumed_pair):
    """Two generations, then --resume to three: the same generations (candidates, fitness) and the same calibrated
    rule as three straight, since CMA-ES is rebuilt by replaying its recorded ask/tell."""
    root, straight, resumed = resumed_pair
    a = json.loads((root / "straight" / "checkpoints" / "search.json").read_text())
    b = json.loads((root / "split" / "checkpoints" / "search.json").read_text())
    assert [g["candidates"] for g in a["generations"]] == [g["candidates"] for g in b["generations"]]
    assert [g["fitness"] for g in a["generations"]] == [g["fitness"] for g in b["generations"]]
    assert (root / "straight" / "final" / "trigger.json").read_text() == \
        (root / "split" / "final" / "trigger.json").read_text()
    assert resumed["generations"] == 3 and straight["decision"] == resumed["decision"]


@SEARCH_RUN
def test_a_tampered_checkpoint_is_refused(resumed_pair, tmp_path):
    """A recorded candidate that the replay does not reproduce names the file instead of searching on."""
    root, _, _ = resumed_pair
    folder = tmp_path / "copy"
    import shutil

    shutil.copytree(root / "split", folder)
    path = folder / "checkpoints" / "search.json"
    state = json.loads(path.read_text())
    state["generations"][1]["candidates"][2][0] += 0.5
    path.write_text(json.dumps(state))
    with pytest.raises(DamagedFileError, match="search.json"):
        _run(folder, generations=4, resume=True)


@SEARCH_RUN
def test_a_search_exports_and_loads_as_a_shipped_trigger(resumed_pair, tmp_path):
    root, _, _ = resumed_pair
    target = models.export_run(root / "straight", "search_test", models_dir=tmp_path / "models")
    assert (target / "final" / "trigger.json").is_file() and not (target / "final" / "model.zip").exists()
    sums = (tmp_path / "models" / manifest.MANIFEST_FILE).read_text()
    assert "search_test/final/trigger.json" in sums
    rule = json.loads((target / "final" / "trigger.json").read_text())
    again = ShapedThreshold.from_json(rule)
    np.testing.assert_array_equal(again.vector(), load_trained(target).policy(None, True).vector())


def test_search_needs_a_load_budget():
    with pytest.raises(ValueError, match="target_load"):
        TrainConfig.from_flat(n_agents=2, algo="search")
    assert TrainConfig.from_flat(n_agents=2).method == "ppo"
    with pytest.raises(ValueError, match="population"):
        TrainConfig.from_flat(n_agents=2, target_load=0.5, population=1)
    with pytest.raises(ValueError, match="search_warmup_steps"):
        TrainConfig.from_flat(n_agents=2, target_load=0.5, search_warmup_steps=9)  # no room for the calibration
    with pytest.raises(ValueError, match="search_shards"):
        TrainConfig.from_flat(n_agents=2, target_load=0.5, population=4, search_shards=5)
    with pytest.raises(ValueError, match="search_backend"):
        TrainConfig.from_flat(n_agents=2, target_load=0.5, search_backend="slurm")
    with pytest.raises(ValueError, match="search_ray_address"):
        TrainConfig.from_flat(n_agents=2, target_load=0.5, search_ray_address="auto")
    with pytest.raises(ValueError, match="search_workers"):
        TrainConfig.from_flat(n_agents=2, target_load=0.5, search_workers=0)
    assert TrainConfig.from_flat(n_agents=2, target_load=0.5, search_workers=3).shards == 3  # one slice per worker
    assert TrainConfig.from_flat(n_agents=2, target_load=0.5, search_workers=3, search_shards=2).shards == 2


@SEARCH_RUN
def test_a_search_on_two_worker_processes_is_the_search_in_one_given_the_slices(tmp_path):
    """--search-workers 2 --search-shards 2 and --search-workers 1 --search-shards 2 write the same checkpoint and rule:
    where the slices run does not change the search."""
    one = _run(tmp_path / "one", generations=2, search_shards=2, search_workers=1)
    two = _run(tmp_path / "two", generations=2, search_shards=2, search_workers=2)
    assert one["exit_status"] == two["exit_status"] == 0
    states = [json.loads((tmp_path / name / "checkpoints" / "search.json").read_text()) for name in ("one", "two")]
    for a, b in zip(*(s["generations"] for s in states), strict=True):
        assert a["candidates"] == b["candidates"] and a["fitness"] == b["fitness"]
    rules = [json.loads((tmp_path / name / "final" / "trigger.json").read_text()) for name in ("one", "two")]
    assert rules[0] == rules[1]


@SEARCH_RUN
def test_a_sweep_keeps_a_finished_search_and_resumes_a_short_one(resumed_pair, tmp_path):
    """training.sweep over load budgets: a finished search with its generations is not run again, one with fewer
    generations than asked is resumed to them (not refused as an occupied folder)."""
    import shutil

    from training.sweep import run_name, train_one

    root, _, _ = resumed_pair
    sweep_dir = tmp_path / "sweep"
    folder = sweep_dir / run_name(0.5, "target_load")
    shutil.copytree(root / "straight", folder)
    state = folder / "checkpoints" / "search.json"
    before = state.read_bytes()
    base = TrainConfig.from_flat(**{k: v for k, v in TINY.items() if k != "target_load"}, generations=3)
    assert train_one(base, 0.5, sweep_dir, "target_load") == folder
    assert state.read_bytes() == before  # kept as it was
    train_one(dataclasses.replace(base, generations=4), 0.5, sweep_dir, "target_load")
    assert len(json.loads(state.read_text())["generations"]) == 4


# ======================================================================================== interruptions
def _signal_when(monkeypatch, owner, name: str, signum: int, *, before: bool = True, when=None) -> None:
    """Replace ``owner.name`` by a wrapper that sends this process ``signum`` (a real signal, through the trainer's
    handler) as it is called, where ``when(*args)`` holds, then calls the original."""
    import os

    original = getattr(owner, name)

    def wrapper(*args, **kwargs):
        if when is None or when(*args, **kwargs):
            os.kill(os.getpid(), signum)
        return original(*args, **kwargs)

    monkeypatch.setattr(owner, name, wrapper)


@pytest.fixture(scope="module")
def four_generations(resumed_pair):
    """The 3-generation run resumed to 4 without interruption: what every interrupted resume must end at."""
    import shutil

    root, _, _ = resumed_pair
    folder = root / "four"
    shutil.copytree(root / "split", folder)
    summary = _run(folder, generations=4, resume=True)
    assert summary["exit_status"] == 0 and summary["generations"] == 4
    return folder


def _final_files(folder: Path) -> dict[str, str]:
    return {name: (folder / "final" / name).read_text() for name in ("trigger.json", "decision.json")}


@SEARCH_RUN
@pytest.mark.parametrize(("phase", "signum", "target"), [
    ("the final check", 15, ("training.search", "keep_search_mean")),
    ("the calibration", 2, ("training.search", "calibrate_rule")),
    ("the writing of final/", 2, ("cnet_env.experiments.files", "write_json")),
])
def test_an_interrupted_final_step_is_redone_on_resume(resumed_pair, four_generations, tmp_path, monkeypatch, capsys,
                                                       phase, signum, target):
    """A 3-generation search resumed to 4 and stopped by SIGINT/SIGTERM after its generations: 128 + the signal and
    a message naming the phase; no final/ is left (the old one, of 3 generations, is removed; a half-written one is
    never put in place). The next --resume redoes what was cut (before: 'nothing to train', exit 0, the old final/)
    and ends with the final/ of the uninterrupted resume."""
    import importlib
    import shutil
    import signal

    root, _, _ = resumed_pair
    folder = tmp_path / "run"
    shutil.copytree(root / "split", folder)
    module, name = target
    when = (lambda path, *a, **k: Path(path).name == "progress.json" and Path(path).parent.name.startswith(".tmp-final")
            ) if name == "write_json" else None
    _signal_when(monkeypatch, importlib.import_module(module), name, signum, when=when)
    summary = _run(folder, generations=4, resume=True)
    assert summary["interrupted"] and summary["exit_status"] == 128 + signum
    assert summary["signal"] == signal.Signals(signum).name and summary["generations"] == 4
    assert f"interrupted by {signal.Signals(signum).name} during {phase}" in capsys.readouterr().err
    assert not (folder / "final").exists() and not list(folder.glob(".tmp-*"))
    monkeypatch.undo()
    again = _run(folder, generations=4, resume=True)
    assert again["exit_status"] == 0 and not again.get("nothing_to_train")
    assert _final_files(folder) == _final_files(four_generations)


@SEARCH_RUN
def test_a_signal_in_a_generation_saves_it_and_a_second_stops_at_once(resumed_pair, tmp_path, monkeypatch, capsys):
    """One signal while a generation is scored: the generation finishes, is saved, 143. Two: stop at once with 130
    and a message (before: a raw KeyboardInterrupt), the checkpoint as it was."""
    import shutil

    import training.search_state as search_state

    root, _, _ = resumed_pair
    folder = tmp_path / "run"
    shutil.copytree(root / "split", folder)
    _signal_when(monkeypatch, search_state, "check_fitness", 15)
    summary = _run(folder, generations=5, resume=True)
    assert summary["exit_status"] == 143 and summary["generations"] == 4
    assert len(json.loads((folder / "checkpoints" / "search.json").read_text())["generations"]) == 4
    capsys.readouterr()
    import os
    import signal

    monkeypatch.undo()
    original = search_state.check_fitness

    def twice(*args, **kwargs):
        os.kill(os.getpid(), signal.SIGTERM)
        os.kill(os.getpid(), signal.SIGINT)
        return original(*args, **kwargs)

    monkeypatch.setattr(search_state, "check_fitness", twice)
    summary = _run(folder, generations=5, resume=True)
    assert summary["exit_status"] == 130 and summary["generations"] == 4
    assert "interrupted by SIGINT during generation 4" in capsys.readouterr().err
    assert len(json.loads((folder / "checkpoints" / "search.json").read_text())["generations"]) == 4


@SEARCH_RUN
def test_a_signal_during_the_reference_or_the_evaluation_exits_with_a_message(resumed_pair, tmp_path, monkeypatch,
                                                                               capsys):
    """SIGINT while tuned ET-CS is computed (nothing saved: the folder holds no run, the same command starts
    again), and during the final evaluation of a finished search (final/ complete; summary.json written)."""
    import shutil

    import training.search as search
    import training.train as train_module
    from training.checkpoints import run_artefacts

    _signal_when(monkeypatch, search, "_reference", 2)
    summary = _run(tmp_path / "fresh", generations=2)
    assert summary["exit_status"] == 130 and "during the reference" in capsys.readouterr().err
    assert run_artefacts(tmp_path / "fresh") == []
    monkeypatch.undo()

    root, _, _ = resumed_pair
    folder = tmp_path / "done"
    shutil.copytree(root / "straight", folder)
    _signal_when(monkeypatch, train_module, "_evaluate_final", 15)
    cfg = TrainConfig.from_flat(**{**TINY, "output_dir": str(folder), "generations": 3, "resume": True})
    summary = train(cfg, evaluate_if_nothing_trained=True)
    assert summary["exit_status"] == 143 and "during the final evaluation" in capsys.readouterr().err
    assert (folder / "final" / "trigger.json").is_file()


# ======================================================================================== checkpoints checked on load
def _edited_copy(root: Path, tmp_path: Path, edit) -> Path:
    import shutil

    folder = tmp_path / "copy"
    shutil.copytree(root / "split", folder)
    path = folder / "checkpoints" / "search.json"
    state = json.loads(path.read_text())
    edit(state)
    path.write_text(json.dumps(state))  # NaN as NaN, the way a careless writer would
    return folder


_DROP = object()


def _set(*keys_and_value):
    """An edit of the checkpoint: the entry at the keys set to the last argument (:data:`_DROP`: removed)."""
    *keys, value = keys_and_value

    def edit(state):
        target = state
        for key in keys[:-1]:
            target = target[key]
        if value is _DROP:
            del target[keys[-1]]
        else:
            target[keys[-1]] = value
    return edit


@pytest.mark.parametrize(("edit", "named"), [
    (_set("slope", float("nan")), "slope"),
    (_set("slope", 1e308), "slope"),
    (_set("slope", -1e308), "slope"),
    (_set("slope", "steep"), "slope"),
    (_set("slope", 0.5), "slope"),
    (_set("reference", _DROP), "reference"),
    (_set("reference", "delta", -1.0), "reference.delta"),
    (_set("reference", "load", _DROP), "reference"),
    (_set("knots_tau", [0.0, 2.0, 1.0]), "knots_tau"),
    (_set("generations", {"0": []}), "generations"),
    (_set("generations", 0, "fitness", [1.0, 2.0]), r"generations\[0\].fitness"),
    (_set("generations", 0, "fitness", [1.0, None, 2.0, 3.0]), r"generations\[0\].fitness"),
    (_set("generations", 1, "candidates", 0, 0, "0.1"), r"generations\[1\].candidates"),
    (_set("generations", 1, "candidates", [[0.0] * 10] * 3 + [[0.0] * 9]), r"generations\[1\].candidates"),
    (_set("generations", 0, "sigma", _DROP), r"generations\[0\]"),
    (_set("generations", 0, "sigma", 0.0), r"generations\[0\].sigma"),
    (_set("num_timesteps", -5), "num_timesteps"),
    (_set("num_timesteps", 1.5), "num_timesteps"),
    (_set("start_log_delta", True), "start_log_delta"),
])
@SEARCH_RUN
def test_a_damaged_checkpoint_is_refused_naming_the_file_and_the_entry(resumed_pair, tmp_path, edit, named):
    """Every edit a resume cannot trust: a DamagedFileError naming search.json and the entry, before any work
    (before: NaN went on as a NaN fitness written as null, ±1e308 was accepted, the others raised tracebacks)."""
    root, _, _ = resumed_pair
    folder = _edited_copy(root, tmp_path, edit)
    with pytest.raises(DamagedFileError, match=rf"search\.json: .*{named}"):
        _run(folder, generations=4, resume=True)


@SEARCH_RUN
def test_a_changed_seed_or_an_edit_is_not_blamed_on_cma(resumed_pair, tmp_path):
    """A seed changed in config.json names the field and both values; a valid-looking edit of a recorded number
    says the file was edited; only a replay that differs with the same inputs and an intact file names cma."""
    from training.search_state import state_digest

    root, _, _ = resumed_pair
    folder = _edited_copy(root, tmp_path, lambda state: None)
    config = json.loads((folder / "config.json").read_text())
    config["train"]["seed"] = 8
    (folder / "config.json").write_text(json.dumps(config))
    with pytest.raises(DamagedFileError, match=r"seed 7 there, 8 in") as error:
        _run(folder, generations=4, resume=True, seed=8)
    assert "cma" not in str(error.value)

    edited = _edited_copy(root, tmp_path / "b", _set("generations", 0, "fitness", 2, 1.25))
    with pytest.raises(DamagedFileError, match="was edited after the trainer wrote it") as error:
        _run(edited, generations=4, resume=True)
    assert "cma" not in str(error.value)

    def other_cma(state):
        state["generations"][1]["candidates"][2][0] += 0.5
        state["cma_version"] = "3.0.0"
        state["digest"] = state_digest(state)  # as that version would have written it

    replayed = _edited_copy(root, tmp_path / "c", other_cma)
    with pytest.raises(DamagedFileError, match=r"written with cma 3\.0\.0, this is cma"):
        _run(replayed, generations=4, resume=True)


@SEARCH_RUN
def test_a_non_finite_fitness_is_refused_where_it_appears(resumed_pair, tmp_path, monkeypatch):
    """A NaN cost in a generation: FloatingPointError naming the generation and the candidate; nothing of it is
    saved (before: written as null, after which no resume could read the checkpoint)."""
    import training.search as search

    root, _, _ = resumed_pair
    folder = _edited_copy(root, tmp_path, lambda state: None)
    original = search.sharded_scores

    def nan_cost(*args, **kwargs):
        scores = original(*args, **kwargs)
        scores.cost[2] = np.nan
        return scores

    monkeypatch.setattr(search, "sharded_scores", nan_cost)
    with pytest.raises(FloatingPointError, match="generation 3: candidate 2 has fitness nan"):
        _run(folder, generations=4, resume=True)
    assert len(json.loads((folder / "checkpoints" / "search.json").read_text())["generations"]) == 3


# ======================================================================================== the calibration's verdict
@SEARCH_RUN
def test_the_calibration_records_whether_it_reached_the_budget(resumed_pair):
    """final/decision.json says calibrated true only where the load reached lies within the tolerance of the
    budget (before: no verdict, and a calibration that stopped off the budget read as calibrated)."""
    root, straight, _ = resumed_pair
    decision = json.loads((root / "straight" / "final" / "decision.json").read_text())
    assert decision["calibrated"] == (abs(decision["load"] - 0.5) <= decision["tolerance"])
    assert straight["decision"] == decision


@SEARCH_RUN
def test_a_calibration_that_stops_off_the_budget_is_not_called_calibrated():
    """A tolerance no evaluation meets: calibrated false, with the load reached and every evaluation. The budget
    is off the grid of loads these evaluations can measure (starts × τ over copies × duration), so no evaluation
    lands within 1e-7 of it."""
    import math

    from cnet_env.sim.config import ConsensusConfig
    from training.search import calibrate_rule

    budget = 0.5 + math.pi * 1e-4
    rule = ShapedThreshold(-0.6, backoff=0.02)
    _, record = calibrate_rule(ConsensusConfig(n_agents=2, max_cycles=2000), rule.vector(), 0.02, budget, seed=1,
                               tolerance=1e-7, n_copies=8, max_steps=500)
    assert record["calibrated"] is False and abs(record["load"] - budget) > 1e-7
    assert len(record["evaluations"]) >= 2 and record["load"] in [e["load"] for e in record["evaluations"]]


def test_cma_injection_warning_is_silenced_at_small_populations():
    """Population 4: cma injects a selective mirror as row 0, which the search replaces by the mean; its
    'orphanated injected solution' warning came every generation (before), and is expected: none now."""
    import warnings

    from training.search import _Strategy

    strategy = _Strategy(np.zeros(10), 0.15, 4, 0)
    rng = np.random.default_rng(0)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        for generation in range(8):
            candidates = strategy.ask(generation)
            strategy.tell(candidates, rng.random(4))


def test_an_unreachable_ray_is_a_clear_error_before_any_work(tmp_path, monkeypatch, capsys):
    """--search-backend ray with a cluster that does not answer: one line and exit 2 before tuned ET-CS is computed
    or the folder written (before: a raw BackendUnavailableError once the reference was done). Unavailability is
    the package's own (ensure_ray raising, as it does for a dead address or a missing ray)."""
    from cnet_env.experiments import backends
    from training import search
    from training.train import main

    def unreachable(address, workers=None, **kwargs):
        raise backends.BackendUnavailableError(f"cannot reach the Ray cluster at {address!r} within 5 s: refused")

    monkeypatch.setattr(backends, "ensure_ray", unreachable)
    monkeypatch.setattr(search, "_reference", lambda *a, **k: pytest.fail("the reference was computed first"))
    with pytest.raises(SystemExit) as exit_info:
        main(["--n-agents", "2", "--target-load", "0.5", "--search-backend", "ray", "--search-ray-address",
              "127.0.0.1:1", "--output-dir", str(tmp_path / "run")])
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert "cannot reach the Ray cluster at '127.0.0.1:1'" in err and "Traceback" not in err
    assert not (tmp_path / "run").exists()
