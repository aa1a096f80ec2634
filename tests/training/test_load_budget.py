"""Training to a load budget (training.train --target-load), the comparison JSON and the shipped triggers.

Plumbing on tiny budgets (nothing is learned in a few thousand agent-steps): the price reaches the reward
exactly, the dual variable moves by its formula and survives a resume, the decision calibration keeps its
bracket, ``training.evaluate --compare`` prints the documented layout, and every trigger in ``models/`` loads and
re-scores to its own stored evaluation.
"""

from __future__ import annotations

import dataclasses
import json
import math
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from stable_baselines3.common.vec_env import VecMonitor, VecNormalize

from cnet_env.envs.vec_env import ConsensusVecEnv
from cnet_env.evaluation import BatchedPolicy, cost_normalization
from cnet_env.policies.shaped import ShapedThreshold
from training import manifest, models
from training.evaluate import evaluate_run
from training.sb3_run import calibrate_decision, load_run
from training.train import TrainConfig, VecLoadPrice, train

REPO = Path(__file__).resolve().parents[2]
ROLLOUT = 4 * 2 * 64  # copies × agents × n_steps of the tiny config


def tiny(tmp_path: Path, **overrides) -> TrainConfig:
    base = dict(n_agents=2, mac="aloha", tau=0.03, dt=0.01, max_cycles=100, n_copies=4, n_steps=64, batch_size=256,
                n_epochs=1, net_arch=(16, 16), total_timesteps=2 * ROLLOUT, checkpoint_every=ROLLOUT,
                progress_bar=False, eval_after=False, output_dir=str(tmp_path / "run"), torch_threads=1,
                target_load=0.5, init_transmit_prob=0.2, eval_copies=4, eval_max_steps=2000, frame_stack=1,
                algo="sb3_ppo")  # SB3's PPO at a load budget (the search, the default there, has its own tests)
    return TrainConfig.from_flat(**{**base, **overrides})


def test_price_reaches_the_reward_exactly():
    """Two envs on one seed and one action sequence: the priced one's rewards are lower by μ·τ·tr(L)·τ per start
    of the copy, for every agent of the copy (the Lagrangian term of TrainConfig.target_load)."""
    kwargs = dict(n_agents=3, mac="aloha", tau=0.05, dt=0.01, max_cycles=50)
    plain, raw = ConsensusVecEnv(4, **kwargs), ConsensusVecEnv(4, **kwargs)
    priced = VecLoadPrice(VecMonitor(raw), raw, target_load=0.5, lr=1.0, price=0.7)
    plain.seed(5), priced.seed(5)
    plain.reset(), priced.reset()
    rng = np.random.default_rng(0)
    per_start = 0.7 * cost_normalization(raw.config) * raw.config.tau
    charged = 0
    for _ in range(60):
        actions = rng.random(12) < 0.2
        plain.step_async(actions), priced.step_async(actions)
        _, r_plain, _, _ = plain.step_wait()
        _, r_priced, _, _ = priced.step_wait()
        starts = np.repeat(raw.last_result.starts, 3)
        np.testing.assert_allclose(r_plain - r_priced, per_start * starts, rtol=1e-5, atol=1e-6)
        charged += int(starts.sum())
    assert charged > 0


def test_dual_step_follows_its_formula():
    raw = ConsensusVecEnv(2, n_agents=2)
    price = VecLoadPrice(raw, raw, target_load=0.6, lr=20.0, price=0.1)
    assert price.dual_step(0.7, 500_000) == pytest.approx(0.1 + 20.0 * 0.1 * 0.5)
    assert price.dual_step(float("nan"), 500_000) == pytest.approx(1.1)  # nothing counted: μ kept
    assert price.dual_step(0.5, 1_000_000) == pytest.approx(1.1 - 2.0)  # and it may go negative


@pytest.mark.parametrize(("overrides", "match"), [
    ({"target_load": 0.0}, "target_load must be > 0, got 0.0"),
    ({"target_load": float("inf")}, "target_load must be finite, got inf"),
    ({"comm_cost": 0.01}, "either target_load"),
    ({"load_price_lr": -1.0}, "load_price_lr must be >= 0, got -1.0"),
    ({"load_price_init": float("nan")}, "load_price_init must be finite, got nan"),
])
def test_bad_budget_settings_are_named(tmp_path, overrides, match):
    with pytest.raises(ValueError, match=match):
        tiny(tmp_path, **overrides)


@pytest.fixture(scope="module")
def budget_run(tmp_path_factory) -> Path:
    cfg = tiny(tmp_path_factory.mktemp("budget"))
    summary = train(cfg)
    assert summary["exit_status"] == 0
    return Path(cfg.output_dir)


@pytest.mark.slow  # among the longest tests: `pytest -m "not slow"` leaves it out
def test_budget_run_keeps_price_and_calibration(budget_run, tmp_path):
    progress = json.loads((budget_run / "final" / "progress.json").read_text())
    summary = json.loads((budget_run / "summary.json").read_text())
    assert math.isfinite(progress["load_price"]) and progress["load_price"] == summary["load_price"]
    assert progress["load_price"] != 0.0  # two rollouts away from the budget moved it
    decision = json.loads((budget_run / "final" / "decision.json").read_text())
    assert decision == summary["decision"] and decision["target_load"] == 0.5
    offsets = [b for b, _ in decision["evaluations"]]
    assert decision["logit_offset"] in offsets
    best = min(decision["evaluations"], key=lambda pair: abs(pair[1] - 0.5))
    assert decision["load"] == best[1]
    # the run's evaluation uses the calibrated offset
    assert load_run(budget_run).decision_offset == decision["logit_offset"]
    # the dual variable continues from the checkpoint on --resume (on a copy: the fixture is shared)
    copy = tmp_path / "copy"
    shutil.copytree(budget_run, copy)
    resumed = dataclasses.replace(tiny(tmp_path), output_dir=str(copy), resume=True, total_timesteps=3 * ROLLOUT,
                                  calibrate_decision=False)
    train(resumed)
    again = json.loads((copy / "final" / "progress.json").read_text())
    assert again["num_timesteps"] == 3 * ROLLOUT and again["load_price"] != progress["load_price"]
    assert not (copy / "final" / "decision.json").exists()  # a calibration of older weights is not kept

    # a run stopped between its final snapshot and the calibration is calibrated by a --resume with nothing left
    stopped = tmp_path / "stopped"
    shutil.copytree(budget_run, stopped)
    (stopped / "final" / "decision.json").unlink()
    (stopped / "summary.json").unlink()
    train(dataclasses.replace(tiny(tmp_path), output_dir=str(stopped), resume=True))
    redone = json.loads((stopped / "final" / "decision.json").read_text())
    assert redone["target_load"] == 0.5 and json.loads((stopped / "summary.json").read_text())["decision"] == redone


@pytest.mark.slow  # among the longest tests: `pytest -m "not slow"` leaves it out
def test_calibration_is_a_monotone_search(budget_run):
    """The load of the deterministic policy falls as the offset grows; the search brackets, then narrows."""
    decision = calibrate_decision(load_run(budget_run), 0.3, n_copies=4, rel_stderr=0.2, max_steps=2000,
                                  tolerance=0.02, max_evaluations=10)
    pairs = sorted(decision["evaluations"])
    loads = [load for _, load in pairs]
    assert all(a >= b for a, b in zip(loads, loads[1:], strict=False)), pairs  # common random numbers: monotone
    assert len(pairs) <= 10


@pytest.mark.slow  # end to end: the module's trained budget run (about 40 s) scored by the CLI with its references
def test_compare_json_has_the_documented_layout(budget_run):
    # sampled actions: the tiny policy (transmit probability about 0.2 per step) surely sends
    done = subprocess.run([sys.executable, "-m", "training.evaluate", str(budget_run), "--compare", "--json", "-",
                           "--stochastic",
                           "--n-copies", "4", "--rel-stderr", "0.3", "--max-steps", "3000", "--no-progress"],
                          cwd=REPO, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    out = json.loads(done.stdout)
    assert set(out) == {"learned", "baselines"}
    learned = out["learned"]
    assert learned["target_load"] == 0.5 and learned["load"] > 0
    assert set(out["baselines"]) == {"tt_tdma", "et_aloha", "et_cs", "centralized"}
    for name, record in [("learned", learned), *out["baselines"].items()]:
        if record is None:  # TT/TDMA and the centralised scheduler carry at most load 1
            assert learned["load"] >= 1 and name in ("tt_tdma", "centralized")
            continue
        for key in ("normalized_cost", "stderr", "load"):
            assert isinstance(record[key], float) and record[key] > 0, (name, key)


@pytest.mark.slow  # end to end: exports the module's trained budget run
def test_export_list_and_load(budget_run, tmp_path, monkeypatch):
    target = models.export_run(budget_run, "tiny", models_dir=tmp_path, trust_pickle=True)  # this test's own run
    assert not (target / "checkpoints").exists() and (target / "final" / "decision.json").exists()
    with pytest.raises(FileExistsError):
        models.export_run(budget_run, "tiny", models_dir=tmp_path)
    with pytest.raises(FileNotFoundError, match="not a finished run"):
        models.export_run(tmp_path / "nothing", "x", models_dir=tmp_path)
    monkeypatch.setattr(manifest, "MODELS_DIR", tmp_path)
    assert manifest.list_models() == ["tiny"]
    policy, config = models.load_trigger("tiny")
    assert config == load_run(budget_run).env_config
    assert policy.decision_offset == load_run(budget_run).decision_offset
    with pytest.raises(FileNotFoundError, match="tiny"):
        models.load_trigger("missing")


SHIPPED = manifest.list_models()


@pytest.mark.slow  # among the longest tests: `pytest -m "not slow"` leaves it out
@pytest.mark.skipif(not SHIPPED, reason="no trained triggers in models/")
def test_shipped_triggers_rescore_to_their_stored_evaluation():
    """The first shipped trigger re-evaluated with its stored evaluation's settings gives its stored numbers (the
    same seed, the same code: equal unless a float differs in the last bit somewhere, hence 1e-9 relative)."""
    import torch

    torch.set_num_threads(1)  # small matrices: one thread is fastest (and two xdist workers share two cores)
    # the quickest one to re-score (N = 2; the stopping rule needs far fewer steps than a lossy N = 12 policy)
    folder = manifest.model_path("ppo_n2_aloha_load0.6" if "ppo_n2_aloha_load0.6" in SHIPPED else SHIPPED[0])
    stored = json.loads((folder / "final" / "evaluation.json").read_text())
    again = evaluate_run(folder, n_copies=stored["n_copies"], rel_stderr=stored["target_rel_stderr"],
                         seed=stored["seed"], max_steps=stored["max_steps"])
    assert again["normalized_cost"] == pytest.approx(stored["normalized_cost"], rel=1e-9)
    assert again["load"] == pytest.approx(stored["load"], rel=1e-9)
    for name in SHIPPED:  # every shipped trigger loads as a policy that acts on its system
        conditioned = (manifest.model_path(name) / "final" / "generalist.json").is_file()
        # a conditioned trigger is placed at a team size and budget (its guess of Δ: no calibration runs here)
        place = {"n_agents": 24, "target_load": 0.35, "calibrate": False} if conditioned else {}
        policy, config = models.load_trigger(name, **place)
        assert config.n_agents == (24 if conditioned else config.n_agents) >= 2 and isinstance(policy, BatchedPolicy)
        assert (policy.model is not None) if name.startswith("ppo_") else isinstance(policy, ShapedThreshold)


def test_centralised_critic_trains_and_its_policy_stays_local(tmp_path):
    """--critic state: the value network sees the copy's state columns, the policy network only the agent's own
    features; so the trained trigger acts the same whatever the state columns hold, and evaluates like any other."""
    import torch

    from training.critic import STATE_COLUMNS, LocalActorPolicy
    from training.sb3_run import sb3_score

    cfg = tiny(tmp_path, critic="state", target_load=None, comm_cost=0.01, total_timesteps=ROLLOUT,
               checkpoint_every=0, eval_after=True)
    assert train(cfg)["exit_status"] == 0
    run = load_run(cfg.output_dir)
    policy = run.model.policy
    assert isinstance(policy, LocalActorPolicy)
    width = run.model.observation_space.shape[0]
    assert width == 9 + len(STATE_COLUMNS)
    rows = torch.as_tensor(np.random.default_rng(0).normal(size=(16, width)), dtype=torch.float32)
    shifted = rows.clone()
    shifted[:, 9:] += 50.0
    assert torch.equal(policy.mlp_extractor.forward_actor(rows), policy.mlp_extractor.forward_actor(shifted))
    assert not torch.equal(policy.mlp_extractor.forward_critic(rows), policy.mlp_extractor.forward_critic(shifted))
    record = json.loads((Path(cfg.output_dir) / "final" / "evaluation.json").read_text())
    assert math.isfinite(record["normalized_cost"])
    mean, _ = sb3_score(run, n_copies=2)
    assert math.isfinite(mean)
    with pytest.raises(ValueError, match="critic must be one of"):
        tiny(tmp_path, critic="global")


def test_imitation_warm_start_fits_the_teacher(tmp_path):
    """--imitate et_cs: the teacher's data are collected through the training stack and the fit moves the
    student towards the teacher (its likelihood of the teacher's actions rises above the initial policy's)."""
    from training.imitation import collect, make_teacher

    cfg = tiny(tmp_path, imitate="et_cs", imitation_steps=400, imitation_epochs=5, total_timesteps=ROLLOUT,
               checkpoint_every=0, calibrate_decision=False)
    assert train(cfg)["exit_status"] == 0
    stats = json.loads((Path(cfg.output_dir) / "imitation.json").read_text())
    assert stats["teacher"] == "et_cs" and stats["agent_steps"] == 400 * 4 * 2
    assert 0 < stats["teacher_send_rate"] < 1 and 0.5 < stats["agreement"] <= 1
    # the initial policy sends with probability 0.2 per step (init_transmit_prob): its mean negative log-likelihood
    # of the teacher's actions is at least that of a coin of bias 0.2 against the teacher's rate
    rate = stats["teacher_send_rate"]
    initial_nll = -(rate * math.log(0.2) + (1 - rate) * math.log(0.8))
    assert stats["nll"] < initial_nll
    with pytest.raises(ValueError, match="imitate must be one of"):
        tiny(tmp_path, imitate="tt")
    raw = ConsensusVecEnv(2, n_agents=2, tau=0.03, dt=0.01)
    teacher = make_teacher("et_cs", raw, 0.5, 0.01)
    stack = VecNormalize(raw)
    features, actions, rewards, dones = collect(stack, stack, raw, teacher, 50, seed=0)
    assert features.shape == (50, 4, 9) and actions.shape == rewards.shape == dones.shape == (50, 4)
    assert actions.any()  # the teacher sent


def test_sweep_needs_exactly_one_kind_of_value(capsys):
    from training import sweep

    for argv in ([], ["--comm-costs", "0", "--target-loads", "0.5"]):
        with pytest.raises(SystemExit) as stop:
            sweep.run_command(argv)
        assert stop.value.code == 2
        assert "exactly one of --comm-costs and --target-loads" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        sweep.run_command(["--target-loads", "-0.5"])
    assert "target_load must be > 0, got -0.5" in capsys.readouterr().err
    assert sweep.run_name(0.6, "target_load") == "load_0.6" and sweep.run_name(0.04) == "lambda_0.04"


def test_plane_table_margins_and_plots(tmp_path):
    """training.plane from a hand-made comparison: margins are (reference − learned)/combined error, the gap is
    learned/centralised − 1, and one PNG is written per N."""
    from training import plane

    folder = tmp_path / "n3"
    folder.mkdir()
    row = {"deterministic": True, "target_load": 0.4, "load": 0.41, "learned_cost": 2.0, "learned_stderr": 0.03,
           "et_cost": 2.5, "et_stderr": 0.04, "et_load": 0.4, "et_cs_cost": 2.1, "et_cs_stderr": 0.04,
           "et_cs_load": 0.41, "et_cs_backoff": 0.02, "tt_tdma_cost": 2.3, "tt_tdma_stderr": 0.0,
           "tt_tdma_load": 0.41, "centralized_cost": 1.6, "centralized_stderr": 0.02, "centralized_load": 0.41}
    (folder / "comparison.json").write_text(json.dumps([row, {**row, "deterministic": False}]))
    (folder / "sweep.json").write_text(json.dumps([{"deterministic": True, "target_load": 0.4, "run_dir": "r",
                                                   "config": {"n_agents": 3}}]))
    rows = plane.main([str(folder), "--csv", str(tmp_path / "t.csv"), "--plots", str(tmp_path / "p")])
    assert len(rows) == 1
    r = rows[0]
    assert r["z_et"] == pytest.approx(0.5 / 0.05) and r["z_tt_tdma"] == pytest.approx(0.3 / 0.03)
    assert r["z_et_cs"] == pytest.approx(0.1 / 0.05) and r["gap_to_centralized"] == pytest.approx(0.25)
    assert (tmp_path / "p_n3.png").stat().st_size > 10_000 and (tmp_path / "t.csv").exists()
    assert r["z_et_cs_paired"] is None  # a comparison made without pairing


def test_plane_reports_the_paired_margins_and_judges_by_them(tmp_path, capsys):
    """The paired columns of a comparison row pass into the table after the unpaired ones, and the goal uses the
    paired z where there is one: here z vs ET-CS is +2.0 unpaired (goal missed) and +5.0 paired (met)."""
    from training import plane

    folder = tmp_path / "n3"
    folder.mkdir()
    row = {"deterministic": True, "target_load": 0.4, "load": 0.41, "learned_cost": 2.0, "learned_stderr": 0.03,
           "et_cost": 2.5, "et_stderr": 0.04, "et_cs_cost": 2.1, "et_cs_stderr": 0.04, "tt_tdma_cost": 2.3,
           "tt_tdma_stderr": 0.0, "centralized_cost": 1.9, "centralized_stderr": 0.02,
           "et_cs_paired_difference": 0.1, "et_cs_paired_stderr": 0.02, "z_et_cs_paired": 5.0, "z_et_paired": 20.0,
           "z_tt_tdma_paired": 12.0}
    (folder / "comparison.json").write_text(json.dumps([row]))
    (folder / "sweep.json").write_text(json.dumps([{"deterministic": True, "target_load": 0.4, "run_dir": "r",
                                                   "config": {"n_agents": 3}}]))
    rows = plane.main([str(folder), "--csv", str(tmp_path / "t.csv")])
    out = capsys.readouterr().out
    assert rows[0]["z_et_cs"] == pytest.approx(2.0) and rows[0]["z_et_cs_paired"] == 5.0
    assert "| +10.0 / +10.0 / +2.0 | +12.0 / +20.0 / +5.0 |" in out
    assert "3 paired standard errors" in out and "met at 1/1 points" in out
    header = (tmp_path / "t.csv").read_text().splitlines()[0].split(",")
    assert header.index("z_et_cs_paired") > header.index("method")  # added after the earlier columns


def test_plane_rebuilds_from_run_folders_through_its_cache(tmp_path, capsys, monkeypatch):
    """A run folder (a shipped trigger with its stored evaluation) is compared, and its row saved in --cache-dir;
    a row saved for the same stored evaluation is reused without any evaluation, one for another is not."""
    from training import plane

    run = tmp_path / "n2_aloha_load0.6"
    shutil.copytree(Path(__file__).resolve().parents[2] / "models" / "n2_aloha_load0.6", run)
    cache = tmp_path / "cache"
    cache.mkdir()
    record = plane._stored_run(run)
    row = {"target_load": 0.6, "load": record["load"], "learned_cost": record["normalized_cost"],
           "learned_stderr": record["stderr"], "et_cost": 3.0, "et_stderr": 0.01, "et_cs_cost": 1.6,
           "et_cs_stderr": 0.006, "z_et_cs_paired": 20.0}
    (cache / f"{run.name}.json").write_text(json.dumps({"row": row, "record": record}))
    rows = plane.main([str(run), "--cache-dir", str(cache)])
    assert rows[0]["run_dir"] == str(run) and rows[0]["z_et_cs_paired"] == 20.0 and rows[0]["method"] == "search"
    assert rows[0]["train_wall_s"] == record["train_wall_s"] > 0
    stale = {**record, "normalized_cost": record["normalized_cost"] + 1}
    (cache / f"{run.name}.json").write_text(json.dumps({"row": row, "record": stale}))
    calls = []
    monkeypatch.setattr("cnet_env.experiments.backends.run_tasks", lambda fn, tasks, **kw: calls.append(tasks) or [row])
    plane.main([str(run), "--cache-dir", str(cache)])
    assert [task.record["run_dir"] for task in calls[0]] == [str(run)]  # compared again, not reused
    capsys.readouterr()


def test_frame_stacked_policy_matches_sb3_through_the_training_stack(tmp_path):
    """--frame-stack 3: the evaluation adapter keeps the same history as SB3's VecFrameStack (oldest first, zeros
    before the first step), so its logit margins equal the model's own on the stacked, normalised observations,
    step after step (margins, not actions: a barely trained policy's argmax is constant and would prove nothing)."""
    import torch
    from stable_baselines3.common.vec_env import VecFrameStack

    from cnet_env.envs.vec_env import VecObsTransform, feature_map
    from training.sb3_run import SB3BatchedPolicy

    cfg = tiny(tmp_path, frame_stack=3, target_load=None, comm_cost=0.01, total_timesteps=ROLLOUT,
               checkpoint_every=0)
    assert train(cfg)["exit_status"] == 0
    run = load_run(cfg.output_dir)
    assert run.model.observation_space.shape == (27,)
    env = ConsensusVecEnv(4, n_agents=2, tau=0.03, dt=0.01, max_cycles=100)
    stack = VecFrameStack(VecObsTransform(env, feature_map("bounded", env.config)), 3)
    normalize = VecNormalize(stack, training=False, norm_reward=False, clip_obs=run.vec_normalize.clip_obs)
    normalize.obs_rms = run.vec_normalize.obs_rms
    normalize.seed(2)
    obs = normalize.reset()
    adapter = SB3BatchedPolicy.from_run(run)
    adapter.reset(env.config, 4, seed=0)
    rng = np.random.default_rng(0)
    margins = []
    for _ in range(40):
        ours = adapter.logits(env.core.observe()).reshape(-1, 2)  # advances the history by one step
        with torch.no_grad():
            theirs = run.model.policy.get_distribution(torch.as_tensor(obs)).distribution.logits.numpy()
        np.testing.assert_allclose(ours[:, 1] - ours[:, 0], theirs[:, 1] - theirs[:, 0], rtol=1e-4, atol=1e-4)
        margins.append(ours[:, 1] - ours[:, 0])
        obs, _, _, _ = normalize.step((rng.random(env.num_envs) < 0.3).astype(np.int64))
    assert np.std(margins) > 1e-3  # the inputs, and so the margins, did change
    with pytest.raises(ValueError, match="frame_stack"):
        tiny(tmp_path, frame_stack=0)


# ---------------------------------------------------------------------------------------------- the search's budgets
@pytest.mark.parametrize("budget", [1.5, 1e-300, 1.0000001])
def test_a_search_budget_outside_the_searchs_range_is_refused_by_the_config(budget):
    """``--target-load`` 1.5 and 1e-300 passed TrainConfig and failed after the reference's tuning (45 s) with a
    raw ValueError; the range is now the search's own (training.hyperparameters.budget_range), checked at
    construction."""
    from training.train_config import TrainConfig

    with pytest.raises(ValueError, match=r"target_load must be in \[1e-05, 1\], got"):
        TrainConfig(target_load=budget)
    TrainConfig(target_load=budget, algo="sb3_ppo")  # SB3 PPO's dual ascent has no such range


def test_the_search_budget_range_is_what_the_search_can_run():
    """Both ends of budget_range are where the search's own steps stop working: the reference's build_point
    refuses a load just below ``low`` (too many steps between events), the knots refuse a budget above ``high``
    (at ``low`` itself build_point runs, but for a minute: not here)."""
    from cnet_env.experiments.sweeps import build_point
    from cnet_env.policies.shaped import knots_for_budget
    from training.hyperparameters import budget_range
    from training.train_config import default_system

    system = default_system()
    low, high = budget_range(system)
    make = lambda rho: build_point("et_cs", system.mac, system.n_agents, rho, tau=system.tau, dt=system.dt,  # noqa: E731
                                   grid=True)
    with pytest.raises(ValueError, match="MAX_STEPS_PER_EVENT"):
        make(low * (1 - 1e-9))
    knots_for_budget(high)
    with pytest.raises(ValueError, match="target_load"):
        knots_for_budget(high * (1 + 1e-12))


def test_sweep_refuses_a_search_budget_before_training(tmp_path, monkeypatch, capsys):
    """``training.sweep --target-loads 1.5``: one usage line, no run trained."""
    from training import sweep

    monkeypatch.setattr(sweep, "train_one", lambda *a, **k: pytest.fail("a run was trained"))
    with pytest.raises(SystemExit) as info:
        sweep.main(["--target-loads", "0.5", "1.5", "--output-dir", str(tmp_path / "s")])
    assert info.value.code == 2
    assert "target_load must be in [1e-05, 1], got 1.5" in capsys.readouterr().err
    assert not (tmp_path / "s").exists()
