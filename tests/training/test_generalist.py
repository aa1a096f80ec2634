"""The conditioned trigger (``cnet_env.policies.generalist``, ``training.generalist``): its feature map, the family
it defines, the trainer (tiny budgets: draws, resume by replay, the run folder), placing a trigger at (N, L) from
``training.evaluate`` and ``training.models.load_trigger``, and the table's verdicts."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

pytest.importorskip("cma")
pytest.importorskip("stable_baselines3")

from cnet_env.evaluation import evaluate  # noqa: E402
from cnet_env.policies.generalist import (  # noqa: E402
    CONDITIONING_FEATURES,
    LOG_DELTA_FEATURES,
    ConditionedThreshold,
    conditioning_features,
    log_delta_features,
)
from cnet_env.policies.shaped import FIRST_KNOTS_TAU, ShapedThreshold  # noqa: E402
from cnet_env.sim.config import ConsensusConfig  # noqa: E402
from training import evaluate as training_evaluate  # noqa: E402
from training import generalist_table, manifest, models  # noqa: E402
from training.generalist import (  # noqa: E402
    GeneralistConfig,
    LoadedGeneralistRun,
    draw_points,
    load_generalist_run,
    train_generalist,
    warm_start,
)

TINY = dict(points_per_generation=2, population=4, copies_per_candidate=4, warmup_steps=40, measure_steps=200, seed=3)
N_SHAPE = len(FIRST_KNOTS_TAU) + 2


# ======================================================================================== the feature map
@pytest.mark.parametrize(("n", "load"), [(2, 0.5), (4, 0.8), (16, 0.1), (72, 0.35), (1000, 1.0)])
def test_conditioning_features_are_the_documented_inputs(n, load):
    """φ(N, L) = [1, ℓ, ℓ², 2/N, ℓ·2/N] with ℓ = (L − 0.5)/0.3, written out here from the definition; ψ(N, L) =
    [1, log L, log(1 − L/2), log N]. Bounded for every N (the team size enters as 2/N)."""
    ell = (load - 0.5) / 0.3
    assert conditioning_features(n, load).tolist() == pytest.approx([1.0, ell, ell * ell, 2.0 / n, ell * 2.0 / n],
                                                                    rel=0, abs=1e-15)
    assert log_delta_features(n, load).tolist() == pytest.approx(
        [1.0, math.log(load), math.log(1 - load / 2), math.log(n)], rel=0, abs=1e-15)
    assert len(CONDITIONING_FEATURES) == conditioning_features(n, load).size
    assert len(LOG_DELTA_FEATURES) == log_delta_features(n, load).size
    assert np.all(np.abs(conditioning_features(n, load)) <= (0.5 / 0.3) ** 2)


@pytest.mark.parametrize(("n", "load", "error"), [(1, 0.5, ValueError), (2.5, 0.5, TypeError), (True, 0.5, TypeError),
                                                  (4, 0.0, ValueError), (4, 1.2, ValueError),
                                                  (4, float("nan"), ValueError), (4, "0.5", TypeError)])
def test_conditioning_features_refuse_bad_inputs(n, load, error):
    """N must be an integer >= 2 and L a real in (0, 1]: an error naming the parameter, never a silent clip."""
    with pytest.raises(error, match="n_agents" if n in (1, 2.5, True) else "target_load"):
        conditioning_features(n, load)


# ======================================================================================== the family
def _family(seed: int = 0) -> ConditionedThreshold:
    rng = np.random.default_rng(seed)
    return ConditionedThreshold(rng.normal(0, 0.3, (len(CONDITIONING_FEATURES), N_SHAPE)),
                                rng.normal(0, 0.3, len(LOG_DELTA_FEATURES)))


def test_family_rule_is_the_shaped_threshold_of_its_map():
    """rule(N, L) is the ShapedThreshold with shape φ(N, L)·W and log Δ = ½ log τ + ψ·w − mean(g at the knots);
    the backoff is backoff_tau·τ in whole steps; the JSON round trip gives the same family."""
    family = _family()
    rule = family.rule(12, 0.45, tau=0.1, dt=0.01)
    shape = conditioning_features(12, 0.45) @ family.shape_weights
    assert isinstance(rule, ShapedThreshold)
    assert np.array_equal(rule.vector()[1:], shape)
    expected = 0.5 * math.log(0.1) + log_delta_features(12, 0.45) @ family.log_delta_weights - shape[:8].mean()
    assert rule.vector()[0] == pytest.approx(expected, rel=0, abs=1e-14)
    assert rule.backoff == pytest.approx(0.02) and rule.knots.tolist() == list(FIRST_KNOTS_TAU)
    # Δ in units of √τ: quadrupling τ doubles the guessed Δ
    assert family.log_delta(12, 0.45, 0.4) - family.log_delta(12, 0.45, 0.1) == pytest.approx(math.log(2))
    again = ConditionedThreshold.from_json(json.loads(json.dumps(family.to_json())))
    assert np.array_equal(again.vector(5, 0.3, 0.1), family.vector(5, 0.3, 0.1))
    assert family.rule(12, 0.45, 0.1, 0.01, log_delta=-1.0).vector()[0] == -1.0
    # different team sizes and budgets give different rules
    assert not np.array_equal(family.shape(2, 0.45), family.shape(24, 0.45))
    assert not np.array_equal(family.shape(12, 0.3), family.shape(12, 0.7))


def test_family_refuses_bad_weights_and_foreign_json():
    """Wrong shapes, non-finite weights and another version's features are refused by name."""
    with pytest.raises(ValueError, match="shape_weights"):
        ConditionedThreshold(np.zeros((3, N_SHAPE)), np.zeros(4))
    with pytest.raises(ValueError, match="log_delta_weights"):
        ConditionedThreshold(np.zeros((5, N_SHAPE)), np.zeros(3))
    with pytest.raises(ValueError, match="finite"):
        ConditionedThreshold(np.full((5, N_SHAPE), np.nan), np.zeros(4))
    data = _family().to_json()
    with pytest.raises(ValueError, match="features"):
        ConditionedThreshold.from_json({**data, "conditioning_features": ["1", "N"]})
    with pytest.raises(ValueError, match="conditioned_threshold"):
        ConditionedThreshold.from_json({**data, "rule": "shaped_threshold"})


def test_flat_family_is_et_cs_at_every_point():
    """W = 0 gives g ≡ 0, no lost factor, no carry: ET with carrier sense (decision for decision: test_shaped)."""
    rule = ConditionedThreshold.flat([0.0, -0.5, 0.0, 0.0]).rule(7, 0.6, 0.1, 0.01)
    assert not np.any(rule.vector()[1:])


# ======================================================================================== the trainer
def test_draws_are_reproducible_and_inside_the_ranges():
    """The (N, L) of a generation depend on (seed, generation) alone; N is an integer of the range, L inside its
    range; over many generations every N of the range is drawn, smaller N more often (log-uniform)."""
    cfg = GeneralistConfig(**TINY, n_agents_range=(2, 16), load_range=(0.1, 0.9))
    points = [p for g in range(400) for p in draw_points(cfg, g)]
    assert draw_points(cfg, 5) == draw_points(GeneralistConfig(**TINY), 5)
    assert draw_points(cfg, 5) != draw_points(cfg, 6)
    sizes = [n for n, _ in points]
    assert set(sizes) == set(range(2, 17))
    assert all(0.1 <= load <= 0.9 for _, load in points)
    assert sizes.count(2) > sizes.count(16)  # log-uniform: weight log(2.5/1.5) against log(16.5/15.5)


@pytest.mark.parametrize("changes", [dict(n_agents_range=(1, 4)), dict(n_agents_range=(6, 4)),
                                     dict(load_range=(0.0, 0.5)), dict(load_range=(0.6, 0.4)),
                                     dict(load_range=(0.2, 1.0)), dict(population=2), dict(warmup_steps=5),
                                     dict(warm_start="ppo"), dict(backend="dask"), dict(sigma=0.0)])
def test_config_refuses_bad_settings(changes):
    """Every range is checked at construction, naming the field."""
    with pytest.raises((ValueError, TypeError), match=next(iter(changes)).split("_range")[0]):
        GeneralistConfig(**{**TINY, **changes})


def test_warm_start_fits_the_shipped_specialists():
    """The start's map reproduces the specialists' shapes better than the flat map does (a ridge fit), and its
    log-threshold guess their calibrated thresholds to within 0.5 in log."""
    cfg = GeneralistConfig(**TINY)
    family = warm_start(cfg)
    flat = warm_start(GeneralistConfig(**{**TINY, "warm_start": "flat"}))
    assert not np.any(flat.shape_weights) and np.array_equal(flat.log_delta_weights, family.log_delta_weights)
    fitted, zero = [], []
    for folder in sorted(manifest.MODELS_DIR.glob("n*_aloha_load*")):
        config = json.loads((folder / "config.json").read_text())
        n, load = config["env"]["n_agents"], config["train"]["target_load"]
        rule = json.loads((folder / "final" / "trigger.json").read_text())
        factors = np.interp(FIRST_KNOTS_TAU, rule["knots_tau"], rule["log_factors"])  # g at the family's knots
        shape = np.r_[factors, rule["lost_log_factor"], rule["carry"]]
        fitted.append(np.sum((family.shape(n, load) - shape) ** 2))
        zero.append(np.sum(shape ** 2))
        # the threshold's level (log Δ plus the mean of g at the knots) is what the guess fits
        guessed_level = family.log_delta(n, load, 0.1) + family.shape(n, load)[:8].mean()
        assert abs(guessed_level - (rule["log_delta"] + np.mean(factors))) < 0.5, (n, load)
    assert len(fitted) >= 5 and sum(fitted) < 0.5 * sum(zero)


def test_warm_start_reads_each_specialist_at_its_own_knots(tmp_path):
    """A specialist searched on finer knots (the quarter-τ ones) enters the fit as its g at the family's knots:
    the shipped specialists rewritten on their knots plus the midpoints between them, the same function, give the
    same start."""
    for folder in sorted(manifest.MODELS_DIR.glob("n*_aloha_load*")):
        rule = json.loads((folder / "final" / "trigger.json").read_text())
        knots = np.asarray(rule["knots_tau"])
        finer = np.union1d(knots, 0.5 * (knots[1:] + knots[:-1]))
        rule["log_factors"] = np.interp(finer, knots, rule["log_factors"]).tolist()
        rule["knots_tau"] = finer.tolist()
        (tmp_path / folder.name / "final").mkdir(parents=True)
        (tmp_path / folder.name / "config.json").write_text((folder / "config.json").read_text())
        (tmp_path / folder.name / "final" / "trigger.json").write_text(json.dumps(rule))
    cfg = GeneralistConfig(**TINY)
    shipped, finer_start = warm_start(cfg), warm_start(cfg, models_dir=tmp_path)
    np.testing.assert_allclose(finer_start.shape_weights, shipped.shape_weights, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(finer_start.log_delta_weights, shipped.log_delta_weights, rtol=1e-12, atol=1e-12)
    assert finer_start.knots_tau == shipped.knots_tau == FIRST_KNOTS_TAU


@pytest.fixture(scope="module")
def tiny_runs(tmp_path_factory):
    """One tiny search run straight through 3 generations, and one run as 2 generations resumed to 3."""
    root = tmp_path_factory.mktemp("generalist")
    straight = train_generalist(GeneralistConfig(**TINY, generations=3, output_dir=str(root / "straight")))
    train_generalist(GeneralistConfig(**TINY, generations=2, output_dir=str(root / "split")))
    resumed = train_generalist(GeneralistConfig(**TINY, generations=3, output_dir=str(root / "split")))
    return root, straight, resumed


def test_resumed_search_equals_the_straight_one(tiny_runs):
    """Resume replays CMA-ES on the recorded fitness: the same candidates, fitness and final family."""
    root, straight, resumed = tiny_runs
    assert straight["generations"] == resumed["generations"] == 3
    a = json.loads((root / "straight" / "checkpoints" / "generalist.json").read_text())
    b = json.loads((root / "split" / "checkpoints" / "generalist.json").read_text())
    for key in ("points", "candidates", "fitness", "mean_cost", "mean_load"):
        assert [g[key] for g in a["generations"]] == [g[key] for g in b["generations"]]
    assert (root / "straight" / "final" / "generalist.json").read_text() == \
        (root / "split" / "final" / "generalist.json").read_text()
    # the cores of different N side by side: each generation scored two points
    assert all(len(g["points"]) == 2 and len(g["mean_cost"]) == 2 for g in a["generations"])


def test_a_run_folder_with_a_search_is_not_restarted(tiny_runs):
    """resume=False on a folder that holds a search is refused (not overwritten)."""
    root, _, _ = tiny_runs
    with pytest.raises(FileExistsError, match="--resume"):
        train_generalist(GeneralistConfig(**TINY, generations=3, resume=False, output_dir=str(root / "straight")))


# ======================================================================================== placing it at (N, L)
@pytest.mark.slow  # statistical: two calibrations and evaluations (the rule a placement gives is checked fast by
# test_family_rule_is_the_shaped_threshold_of_its_map)
def test_loaded_generalist_at_two_team_sizes(tiny_runs):
    """The same family placed at N = 3 and N = 12: two rules with the shapes of their N, each calibrated to the
    budget (the record says how), each evaluating near it."""
    root, _, _ = tiny_runs
    run = load_generalist_run(root / "straight")
    with pytest.raises(ValueError, match="placed"):
        run.policy(run.env_config, True)
    placed = {n: run.at(n, 0.5, seed=1) for n in (3, 12)}
    for n, one in placed.items():
        policy = one.policy(one.env_config, True)
        assert one.env_config.n_agents == n and isinstance(one, LoadedGeneralistRun)
        assert np.array_equal(policy.vector()[1:], run.family.shape(n, 0.5))
        assert one.calibration["calibrated"] and one.calibration["log_delta"] == policy.vector()[0]
        # a fresh seed: the calibration's tolerance is 0.005 and this evaluation's load error about 0.005
        result = evaluate(policy, one.env_config, n_copies=32, seed=99, target_rel_stderr=0.01, max_steps=20_000)
        assert abs(result.load - 0.5) < 0.03, (n, result.load)
    assert not np.array_equal(placed[3].policy(placed[3].env_config, True).vector(),
                              placed[12].policy(placed[12].env_config, True).vector())


@pytest.mark.slow  # statistical: six evaluations of the tiny run (the shipped family's: the next slow test)
def test_load_conditioning_orders_the_loads(tiny_runs):
    """By its conditioning alone (no calibration), a higher budget gives a higher load, at two N; and calibrated,
    each load lies within 0.03 of its budget. Loads are counts of starts: discrete and seeded, compared exactly."""
    root, _, _ = tiny_runs
    run = load_generalist_run(root / "straight")
    for n in (4, 8):
        loads = []
        for budget in (0.25, 0.5, 0.75):
            one = run.at(n, budget, calibrate=False)
            policy = one.policy(one.env_config, True)
            loads.append(evaluate(policy, one.env_config, n_copies=32, seed=5, target_rel_stderr=0.02,
                                  max_steps=10_000).load)
        assert loads[0] < loads[1] < loads[2], (n, loads)


def test_load_trigger_places_a_conditioned_trigger(tiny_runs):
    """load_trigger needs N and L for a conditioned trigger, refuses them for a trigger of one system."""
    root, _, _ = tiny_runs
    with pytest.raises(ValueError, match="n_agents and target_load"):
        models.load_trigger(root / "straight")
    policy, config = models.load_trigger(root / "straight", n_agents=5, target_load=0.4, calibrate=False)
    assert config.n_agents == 5 and isinstance(policy, ShapedThreshold)
    if "n2_aloha_load0.6" in manifest.list_models():
        with pytest.raises(ValueError, match="conditioned"):
            models.load_trigger("n2_aloha_load0.6", n_agents=5, target_load=0.4)


def test_evaluate_cli_refuses_half_a_placement(tiny_runs, capsys):
    """training.evaluate RUN with only one of --n-agents N and --target-load L (or L = 0) is a usage error."""
    root, _, _ = tiny_runs
    run = str(root / "straight")
    for argv in ([run, "--n-agents", "4"], [run, "--target-load", "0.5"],
                 [run, "--n-agents", "4", "--target-load", "0"]):
        with pytest.raises(SystemExit) as exit_info:
            training_evaluate.main([*argv, "--no-progress"])
        assert exit_info.value.code == 2
        assert "--target-load" in capsys.readouterr().err


@pytest.mark.slow  # end to end: a calibration and an evaluation through the CLI (its usage errors: the test above)
def test_evaluate_cli_places_and_reports(tiny_runs, capsys):
    """training.evaluate RUN --n-agents N --target-load L calibrates, reports the calibration, and scores at N;
    --target-load on another kind of run is a usage error."""
    root, _, _ = tiny_runs
    run = str(root / "straight")
    # the calibration runs with the evaluation's copies and error target: enough of both for the load to be known
    # within its 0.005 tolerance (16 copies at 5 % missed it on some seeds)
    record = training_evaluate.main([run, "--n-agents", "4", "--target-load", "0.5", "--n-copies", "32",
                                     "--rel-stderr", "0.01", "--no-progress", "--json", "-"])
    err = capsys.readouterr().err
    assert "calibrated log Δ" in err and "N = 4" in err
    assert record["config"]["n_agents"] == 4 and record["target_load"] == 0.5
    assert record["calibration"]["calibrated"] and record["trainer"] == "generalist"
    if "n2_aloha_load0.6" in manifest.list_models():
        with pytest.raises(SystemExit) as exit_info:
            training_evaluate.main([str(manifest.model_path("n2_aloha_load0.6")), "--target-load", "0.5",
                                    "--no-progress"])
        assert exit_info.value.code == 2 and "conditioned" in capsys.readouterr().err


def test_export_ships_a_generalist(tiny_runs, tmp_path):
    """export copies the family, its config and progress, lists their sums, and the copy loads."""
    root, _, _ = tiny_runs
    target = models.export_run(root / "straight", "tiny_generalist", models_dir=tmp_path)
    files = sorted(p.relative_to(target).as_posix() for p in target.rglob("*") if p.is_file())
    assert files == ["config.json", "final/generalist.json", "final/progress.json", "summary.json"]
    assert sorted(manifest.read_manifest(tmp_path)) == [f"tiny_generalist/{f}" for f in files]
    assert load_generalist_run(target).family.to_json() == load_generalist_run(root / "straight").family.to_json()


# ======================================================================================== the table
def _cell(n, load, cost, se, et_cs, et_se, achieved=None):
    return {"n_agents": n, "target_load": load, "load": load if achieved is None else achieved, "cost": cost,
            "stderr": se, "et_cs_cost": et_cs, "et_cs_stderr": et_se, "et_cs_load": load, "et_cs_backoff": 0.02}


def test_table_verdicts_count_what_the_issue_asks(monkeypatch):
    """Seen cells (a specialist exists) count within 2 % of it; unseen ones count z >= −1 against tuned ET-CS; every
    cell counts its load within 0.03 of L."""
    specialists = {(2, 0.6): 1.50}
    monkeypatch.setattr(generalist_table, "_specialist", lambda n, load: (
        {"specialist_cost": specialists[(n, load)], "specialist_stderr": 0.005, "specialist_load": load}
        if (n, load) in specialists else None))
    rows = generalist_table.table_rows([
        _cell(2, 0.6, 1.52, 0.005, 1.60, 0.005),            # +1.3 % over the specialist: within
        _cell(24, 0.5, 2.00, 0.01, 1.99, 0.01),             # z = −0.7: at or below
        _cell(48, 0.3, 2.10, 0.01, 2.05, 0.01, 0.34),       # z = −3.5: above; load 0.04 off
    ])
    v = generalist_table.verdicts(rows)
    assert v == {"seen": 1, "seen_within": 1, "unseen": 2, "unseen_at_or_below": 1, "cells": 3, "load_within": 2,
                 "worst_load_error": pytest.approx(0.04)}
    assert rows[0]["vs_specialist"] == pytest.approx(1.52 / 1.50 - 1)
    assert "| 24 | 0.5 |" in generalist_table.markdown(rows)
    # a cell with the paired margin is judged by it (here the unpaired z = −0.7 would pass, the paired −2.5 not),
    # and the paired columns come after the earlier version's
    paired = generalist_table.table_rows([{**_cell(24, 0.5, 2.00, 0.01, 1.99, 0.01), "et_cs_paired_difference": -0.01,
                                           "et_cs_paired_stderr": 0.004, "z_et_cs_paired": -2.5}])
    assert generalist_table.verdicts(paired)["unseen_at_or_below"] == 0
    assert list(paired[0])[-3:] == ["et_cs_paired_difference", "et_cs_paired_stderr", "z_et_cs_paired"]
    assert rows[1]["z_et_cs_paired"] is None  # a cell saved by an earlier version
    assert "| -0.7 | -2.5 |" in generalist_table.markdown(paired)


@pytest.mark.slow  # end to end: one cell of the table (its verdicts: test_table_verdicts_count_what_the_issue_asks)
def test_table_cli_scores_and_resumes(tiny_runs, tmp_path, capsys):
    """One cell end to end (tiny precision), saved; a rerun reuses the saved cell (no new evaluation)."""
    root, _, _ = tiny_runs
    argv = [str(root / "straight"), "--n-agents", "3", "--loads", "0.5", "--n-copies", "8", "--rel-stderr", "0.1",
            "--max-steps", "3000", "--cells-dir", str(tmp_path / "cells"), "--csv", str(tmp_path / "t.csv")]
    rows = generalist_table.main(argv)
    assert len(rows) == 1 and rows[0]["n_agents"] == 3 and rows[0]["et_cs_cost"] > 0
    assert rows[0]["et_cs_paired_stderr"] > 0  # tuned ET-CS scored again beside the trigger on common noise
    row = rows[0]
    assert row["z_et_cs_paired"] == pytest.approx(row["et_cs_paired_difference"] / row["et_cs_paired_stderr"])
    saved = tmp_path / "cells" / "n3_load0.5.json"
    stamp = saved.stat().st_mtime_ns
    assert generalist_table.main(argv) == rows and saved.stat().st_mtime_ns == stamp
    assert "load within 0.03" in capsys.readouterr().out
    assert (tmp_path / "t.csv").read_text().startswith("n_agents,")


def test_consensus_config_of_the_run_folder(tiny_runs):
    """config.json keeps the system's own keywords only, so that the run's system rebuilds."""
    root, _, _ = tiny_runs
    env = json.loads((root / "straight" / "config.json").read_text())["train"]["env"]
    assert ConsensusConfig.from_kwargs(**env).tau == 0.1


def test_fitness_charges_a_candidate_far_from_the_budget():
    """A candidate that never sent (load 0) or flooded is charged, not rewarded: the move to the budget along
    J ∝ 1/load is trusted only near it (relative loads 0.8 … 1.25)."""
    from training.generalist import point_fitness
    from training.search import Scores

    cost = np.array([2.0, 2.0, 2.0, 2.0])
    load = np.array([0.0, 0.5, 0.55, 2.0])
    scores = Scores(cost, load, np.zeros(4), np.zeros(4), np.zeros((4, 2)), np.zeros((4, 2)))
    fitness = point_fitness(scores, 0.5)
    assert np.all(np.isfinite(fitness))
    assert fitness[1] < fitness[0] and fitness[1] < fitness[3]
    # near the budget: log J moved along J ∝ 1/load (10 % more load is worth log 1.1, less the pull)
    assert fitness[2] - fitness[1] == pytest.approx(math.log(1.1) + 5 * 0.01)


def test_final_check_is_recorded(tiny_runs):
    """The run's summary holds the final check: 16 points, both finalists' fitness, the verdict."""
    root, straight, _ = tiny_runs
    check = straight["final_check"]
    assert len(check["points"]) == 16 and check["kept"] in ("search mean", "start")
    assert math.isfinite(check["difference"]) and check["stderr"] > 0


@pytest.mark.slow  # end to end: baselines.topologies --generalist on a ring
def test_graph_comparison_runs_on_a_graph(tiny_runs, tmp_path):
    """baselines.topologies --generalist places the family on a graph (its own system: ring, τ = 1, dt = 0.2),
    scores it and every decentralised baseline at its load, and writes one row per scheme with its margin z
    (--quick: tiny runs, the numbers mean nothing; the shape of the output is what is checked)."""
    import csv

    from baselines import topologies

    root, _, _ = tiny_runs
    out = tmp_path / "graph.csv"
    assert topologies.main(["--generalist", str(root / "straight"), "--generalist-graphs", "ring",
                            "--generalist-loads", "0.5", "--quick", "--generalist-out", str(out),
                            "--figure-dir", str(tmp_path), "--out", str(tmp_path / "t.csv")]) == 0
    rows = list(csv.DictReader(out.open()))
    assert [r["scheme"] for r in rows] == ["generalist", "tt_tdma", "tt_tdma_reuse", "et_aloha", "et_cs_aloha",
                                           "et_csma"]
    assert all(r["graph"] == "ring" for r in rows) and rows[0]["z"] == "" and all(r["z"] for r in rows[1:])
    # TT is reported at the generalist's own load: the slot of that load (round robin τ/load, reuse (N/C)·τ/load,
    # in steps), interpolated between the two whole-step slots that bracket it unless it is whole
    load = float(rows[0]["load"])
    for row, per_slot in zip(rows[1:3], (1.0, 4.0), strict=True):
        assert float(row["parameter"]) == pytest.approx(per_slot / (load * 0.2), rel=1e-12)
        assert float(row["load"]) == load
        assert row["tt_at_load"].startswith(("exact", "interpolated log-log between slots"))


@pytest.mark.slow  # statistical: the shipped family's loads at two N, five evaluations
@pytest.mark.skipif("generalist_aloha" not in manifest.list_models(), reason="needs the shipped generalist")
def test_shipped_generalist_at_two_team_sizes_and_two_budgets():
    """The shipped family at N = 3 and N = 24: by its conditioning alone a higher budget gives a higher load at
    both N, and calibrated at L = 0.6 each lands within 0.03 of it on a fresh seed (the calibration's tolerance is
    0.005; the check's own load error, 32 copies × 10 000 steps, about 0.005)."""
    for n in (3, 24):
        loads = []
        for budget in (0.3, 0.6):
            policy, config = models.load_trigger("generalist_aloha", n_agents=n, target_load=budget, calibrate=False)
            loads.append(evaluate(policy, config, n_copies=32, seed=11, target_rel_stderr=0.02,
                                  max_steps=10_000).load)
        assert config.n_agents == n and loads[0] < loads[1], (n, loads)
        policy, config = models.load_trigger("generalist_aloha", n_agents=n, target_load=0.6, seed=4)
        result = evaluate(policy, config, n_copies=32, seed=12, target_rel_stderr=0.005, max_steps=10_000)
        assert abs(result.load - 0.6) < 0.03, (n, result.load)


def test_warm_start_without_specialists(tmp_path):
    """A channel without shipped specialists: the fit is refused by name, a flat start guesses log Δ alone."""
    with pytest.raises(FileNotFoundError, match="warm-start flat"):
        warm_start(GeneralistConfig(**TINY), models_dir=tmp_path)
    flat = warm_start(GeneralistConfig(**{**TINY, "warm_start": "flat"}), models_dir=tmp_path)
    assert not np.any(flat.shape_weights) and flat.log_delta(4, 0.4, 0.1) < flat.log_delta(4, 0.2, 0.1)


@pytest.mark.skipif("generalist_aloha" not in manifest.list_models(), reason="needs the shipped generalist")
def test_rescore_refuses_a_conditioned_trigger(capsys):
    """rescore compares a trigger with its stored evaluation; a conditioned trigger has none: a usage error."""
    with pytest.raises(SystemExit) as exit_info:
        models.main(["rescore", "generalist_aloha"])
    assert exit_info.value.code == 2 and "no stored evaluation" in capsys.readouterr().err


# ======================================================================================== resume, checked
def _copy(root, tmp_path, name="split"):
    import shutil

    folder = tmp_path / name
    shutil.copytree(root / name, folder)
    return folder


@pytest.mark.parametrize("changes", [dict(n_agents_range=(2, 8)), dict(load_range=(0.2, 0.8)),
                                     dict(population=6), dict(seed=4), dict(copies_per_candidate=6)])
def test_a_resume_with_other_settings_is_refused_by_name(tiny_runs, tmp_path, changes):
    """A resume that would mix generations of two searches (another N or load range, population, seed, …) is
    refused, naming the fields, and config.json is left as it was (before: it went on and rewrote config.json)."""
    from training.checkpoints import RunFolderError

    root, _, _ = tiny_runs
    folder = _copy(root, tmp_path)
    before = (folder / "config.json").read_text()
    with pytest.raises(RunFolderError, match=next(iter(changes))):
        train_generalist(GeneralistConfig(**{**TINY, **changes}, generations=3, output_dir=str(folder)))
    assert (folder / "config.json").read_text() == before
    with pytest.raises(SystemExit) as exit_info:  # the command line: one line, exit 2
        from training.generalist import main

        main(["--output-dir", str(folder), "--generations", "3", "--points-per-generation", "2", "--population", "4",
              "--copies-per-candidate", "4", "--warmup-steps", "40", "--measure-steps", "200", "--seed", "9"])
    assert exit_info.value.code == 2


def _edit_state(folder, keys, value):
    """Set the entry at ``keys`` of the folder's checkpoint to ``value`` (NaN written as NaN, as a careless writer
    would)."""
    path = folder / "checkpoints" / "generalist.json"
    state = json.loads(path.read_text())
    target = state
    for key in keys[:-1]:
        target = target[key]
    target[keys[-1]] = value
    path.write_text(json.dumps(state))


@pytest.mark.parametrize(("edit", "named"), [
    ((("generations", 0, "fitness", 0), float("nan")), r"generations\[0\].fitness"),
    ((("generations", 0, "fitness", 0), 1e308), r"generations\[0\].fitness"),
    ((("generations", 0, "fitness"), [1.0]), r"generations\[0\].fitness"),
    ((("generations", 1, "points"), [[2, 0.5]]), r"generations\[1\].points"),
    ((("generations", 1, "points", 0, 0), 3), r"generations\[1\].points"),
    ((("generations", 0, "candidates"), "abc"), r"generations\[0\].candidates"),
    ((("generations", 0, "mean_cost"), [None, 1.0]), r"generations\[0\].mean_cost"),
    ((("generations", 0, "sigma"), -1.0), r"generations\[0\].sigma"),
    ((("generations",), "many"), "generations"),
    ((("start", "shape_weights"), [[0.0]]), "start"),
    ((("start",), 7), "start"),
    ((("num_timesteps",), -1), "num_timesteps"),
    ((("wall_s",), "long"), "wall_s"),
])
def test_a_damaged_checkpoint_is_refused_naming_the_file(tiny_runs, tmp_path, edit, named):
    """Before: 8 of 12 such edits raised tracebacks, and a NaN fitness was accepted once, after which the
    checkpoint could not be resumed."""
    from cnet_env.experiments.files import DamagedFileError

    root, _, _ = tiny_runs
    folder = _copy(root, tmp_path)
    _edit_state(folder, *edit)
    with pytest.raises(DamagedFileError, match=rf"generalist\.json: .*{named}"):
        train_generalist(GeneralistConfig(**TINY, generations=3, output_dir=str(folder)))


def test_an_interrupted_final_check_is_redone(tiny_runs, tmp_path, monkeypatch, capsys):
    """The 3-generation run resumed to 4, stopped by SIGTERM in its final check: 143 and a message (before: a raw
    KeyboardInterrupt, or a kill without a word), no final/ of 3 generations left behind; the next resume ends
    with the final/ of the uninterrupted resume."""
    import os
    import signal

    import training.generalist as generalist

    root, _, _ = tiny_runs
    plain, folder = _copy(root, tmp_path / "a"), _copy(root, tmp_path / "b")
    train_generalist(GeneralistConfig(**TINY, generations=4, output_dir=str(plain)))
    original = generalist.final_check

    def interrupted(*args, **kwargs):
        os.kill(os.getpid(), signal.SIGTERM)
        return original(*args, **kwargs)

    monkeypatch.setattr(generalist, "final_check", interrupted)
    summary = train_generalist(GeneralistConfig(**TINY, generations=4, output_dir=str(folder)))
    assert summary["exit_status"] == 143 and summary["generations"] == 4
    assert "interrupted by SIGTERM during the final check" in capsys.readouterr().err
    assert not (folder / "final").exists()
    monkeypatch.undo()
    train_generalist(GeneralistConfig(**TINY, generations=4, output_dir=str(folder)))
    assert (folder / "final" / "generalist.json").read_text() == (plain / "final" / "generalist.json").read_text()


def test_the_final_check_prints_what_it_decides_on(tiny_runs):
    """The final check's two figures are the quantity its decision compares (the mean relative cost, without the
    pull towards the budget that the fitness adds): their difference is the paired difference, and the verdict
    follows from it (before: the printed fitness could contradict the verdict)."""
    from training.search import FINAL_CHECK_Z

    _, straight, _ = tiny_runs
    check = straight["final_check"]
    mean, start = check["mean_relative_cost"]
    assert mean - start == pytest.approx(check["difference"], rel=0, abs=1e-12)
    assert check["kept"] == ("start" if check["difference"] > FINAL_CHECK_Z * check["stderr"] else "search mean")


def test_ray_address_needs_the_ray_backend_and_ray_is_checked_first(tmp_path, monkeypatch, capsys):
    """--ray-address with the local backend is refused (before: ignored); with --backend ray an unreachable Ray is
    a one-line error before any work (here the package's unavailability, raised by ensure_ray)."""
    from cnet_env.experiments import backends
    from training import generalist

    with pytest.raises(ValueError, match="ray_address"):
        GeneralistConfig(**TINY, ray_address="127.0.0.1:1")

    def unreachable(address, workers=None, **kwargs):
        raise backends.BackendUnavailableError(f"cannot reach the Ray cluster at {address!r} within 5 s: refused")

    monkeypatch.setattr(backends, "ensure_ray", unreachable)
    monkeypatch.setattr(generalist, "warm_start", lambda *a, **k: pytest.fail("work done before Ray was checked"))
    with pytest.raises(SystemExit) as exit_info:
        generalist.main(["--output-dir", str(tmp_path / "run"), "--backend", "ray", "--ray-address", "127.0.0.1:1"])
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert "cannot reach the Ray cluster at '127.0.0.1:1'" in err and "Traceback" not in err
    assert not (tmp_path / "run").exists()


@pytest.mark.slow  # eight calibration rounds, each with the rule's full warm-up (max_steps caps the measurement only)
def test_a_placement_that_misses_the_budget_says_so(tiny_runs):
    """at() records calibrated true only within the tolerance of the budget, else false with a warning; its
    evaluations use the copies and the step cap asked for (the evaluate command passes its own)."""
    root, _, _ = tiny_runs
    run = load_generalist_run(root / "straight")
    with pytest.warns(RuntimeWarning, match="not within 1e-09 of the budget"):
        # a budget off the loads that 8 copies can measure (multiples of τ / (8 × their time)): it cannot be hit
        placed = run.at(3, 0.51234567, seed=1, tolerance=1e-9, n_copies=8, max_steps=1500)
    record = placed.calibration
    assert record["calibrated"] is False and record["n_copies"] == 8 and record["max_steps"] == 1500
    assert abs(record["load"] - 0.51234567) > 1e-9


@pytest.mark.slow  # end to end: a calibration through the CLI
def test_evaluate_places_with_its_own_copies_and_steps(tiny_runs, capsys):
    """training.evaluate --n-agents N --target-load L calibrates with --n-copies, --rel-stderr and --max-steps
    (before: fixed 32 copies, 10 000 steps and 0.004 whatever was asked)."""
    root, _, _ = tiny_runs
    record = training_evaluate.main([str(root / "straight"), "--n-agents", "4", "--target-load", "0.5",
                                     "--n-copies", "12", "--rel-stderr", "0.05", "--max-steps", "2500",
                                     "--no-progress", "--json", "-"])
    capsys.readouterr()
    assert record["calibration"]["n_copies"] == 12 and record["calibration"]["max_steps"] == 2500
