"""ConsensusVecEnv as an SB3 VecEnv, modelled on SB3's own tests/test_vec_envs.py.

Checks: shapes and dtypes; team rewards; same-step autoreset with ``terminal_observation`` and
``TimeLimit.truncated``; seeding (``seed()``/``reset()`` semantics of DummyVecEnv, ``PPO(seed=...)``
reproducibility, distinct copies); agreement with the PettingZoo env; get_attr/set_attr/env_method/
env_is_wrapped; VecMonitor and VecNormalize; rendering; SB3's evaluate_policy with a baseline policy.
Every comparison here is deterministic (same seeds), so no statistical tolerance is involved; floating-point
costs are compared to round-off where two code paths sum in different orders.
"""

from __future__ import annotations

import numpy as np
import pytest
from stable_baselines3 import PPO
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.logger import Logger
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import VecEnv, VecMonitor, VecNormalize

import cnet_env
from cnet_env.envs.vec_env import ConsensusVecEnv, VecObsTransform, feature_map, fold_sign
from cnet_env.policies import EventTriggered
from cnet_env.sim.core import OBS_BUSY, OBS_DIM, OBS_E, OBS_E_STEP_START, OBS_TIME_SINCE_ARRIVAL, OBS_TIME_SINCE_START

N_COPIES = 3
N_AGENTS = 2
CONFIG = dict(n_agents=N_AGENTS, mac="aloha", tau=0.03, dt=0.01, max_cycles=7, comm_cost=0.05)


def make_env(n_copies: int = N_COPIES, **overrides) -> ConsensusVecEnv:
    return ConsensusVecEnv(n_copies, **{**CONFIG, **overrides})


def random_actions(rng: np.random.Generator, n_envs: int, steps: int, p: float = 0.3) -> np.ndarray:
    return (rng.random((steps, n_envs)) < p).astype(np.int64)


def rollout(env: VecEnv, actions: np.ndarray):
    """Step through ``actions``; return stacked obs, rewards, dones and the list of infos."""
    first = env.reset()
    obs, rews, dones, infos = [first], [], [], []
    for a in actions:
        o, r, d, i = env.step(a)
        obs.append(o)
        rews.append(r)
        dones.append(d)
        infos.append(i)
    return np.array(obs), np.array(rews), np.array(dones), infos


# ------------------------------------------------------------------------------------------- spaces and steps
def test_shapes_dtypes_and_spaces():
    env = make_env()
    assert isinstance(env, VecEnv)
    assert env.num_envs == N_COPIES * N_AGENTS
    assert env.observation_space.shape == (OBS_DIM,) and env.observation_space.dtype == np.float32
    assert env.action_space.n == 2
    env.seed(0)
    obs = env.reset()
    assert obs.shape == (env.num_envs, OBS_DIM) and obs.dtype == np.float32
    for _ in range(3):
        obs, rewards, dones, infos = env.step(np.array([env.action_space.sample() for _ in range(env.num_envs)]))
        assert obs.shape == (env.num_envs, OBS_DIM) and obs.dtype == np.float32
        assert rewards.shape == (env.num_envs,) and rewards.dtype == np.float32
        assert dones.shape == (env.num_envs,) and dones.dtype == bool
        assert isinstance(infos, list) and len(infos) == env.num_envs
        assert all(env.observation_space.contains(o) for o in obs)
    # (R·N, 1) actions, as some callers pass them, are accepted too
    env.step(np.zeros((env.num_envs, 1), dtype=np.int64))
    env.close()


def test_team_reward_and_infos():
    """Every agent of a copy gets the copy's team reward −cost − λ·starts; infos carry the copy's counts."""
    env = make_env(max_cycles=50)
    env.seed(1)
    env.reset()
    rng = np.random.default_rng(1)
    for a in random_actions(rng, env.num_envs, 30):
        _, rewards, _, infos = env.step(a)
        result = env.last_result
        for i, info in enumerate(infos):
            c = i // N_AGENTS
            assert info["cost"] == result.cost[c]
            assert info["starts"] == result.starts[c] and info["attempts"] == result.attempts[c]
            assert info["losses"] == result.losses[c] and info["collisions"] == result.collisions[c]
            assert info["TimeLimit.truncated"] is False
            expected = np.float32(-result.cost[c] - CONFIG["comm_cost"] * result.starts[c])
            assert rewards[i] == expected
        assert set(np.flatnonzero(a)) >= set(np.flatnonzero(result.started.ravel()))  # only requested starts


def test_bad_actions_rejected():
    env = make_env()
    env.reset()
    with pytest.raises(ValueError, match="R·N"):
        env.step(np.zeros(env.num_envs + 1, dtype=np.int64))
    with pytest.raises(ValueError, match="0 .silent. or 1"):
        env.step(np.full(env.num_envs, 2))
    with pytest.raises(TypeError):
        ConsensusVecEnv(2.5, **CONFIG)
    with pytest.raises(ValueError, match="n_copies"):
        ConsensusVecEnv(0, **CONFIG)
    with pytest.raises(TypeError, match="unexpected keyword argument 'n_agent'"):
        ConsensusVecEnv(2, n_agent=2)


# ------------------------------------------------------------------------------------------- autoreset
def test_autoreset_terminal_observation_and_truncation():
    """Like SB3's test_vecenv_terminal_obs: all copies truncate together at max_cycles, same-step autoreset."""
    env = make_env()
    env.seed(2)
    prev = env.reset()
    silent = np.zeros(env.num_envs, dtype=np.int64)
    max_cycles = CONFIG["max_cycles"]
    for step in range(1, 2 * max_cycles + 1):
        obs, _, dones, infos = env.step(silent)
        done = step % max_cycles == 0
        assert dones.all() == done and dones.any() == done
        for i, info in enumerate(infos):
            assert info["TimeLimit.truncated"] is done
            if not done:
                assert "terminal_observation" not in info
                continue
            terminal = info["terminal_observation"]
            # nobody sent: the clock since the episode start is max_cycles steps in the last observation
            assert terminal[OBS_TIME_SINCE_START] == pytest.approx(max_cycles * CONFIG["dt"])
            assert terminal[OBS_TIME_SINCE_START] == pytest.approx(prev[i, OBS_TIME_SINCE_START] + CONFIG["dt"])
            # the returned observation is the first of the new episode
            assert obs[i, OBS_TIME_SINCE_START] == 0.0 and obs[i, OBS_E] == 0.0 and obs[i, OBS_BUSY] == 0.0
        # wrappers write into them: one dict per sub-environment at every step, not only at episode ends
        assert len({id(info) for info in infos}) == env.num_envs
        prev = obs


def test_truncation_bootstraps_in_ppo_rollout():
    """SB3 adds γ·V(terminal obs) to the reward exactly where TimeLimit.truncated is set (PPO must not treat the
    time limit as terminal): the stored rewards differ from the env's by that amount at the truncation step only."""
    from stable_baselines3.common.callbacks import BaseCallback

    class Capture(BaseCallback):
        def __init__(self) -> None:
            super().__init__()
            self.rewards, self.bootstrap = [], []

        def _on_step(self) -> bool:
            self.rewards.append(self.locals["rewards"].copy())  # before SB3 adds the bootstrap in place
            infos, dones = self.locals["infos"], self.locals["dones"]
            extra = np.zeros(len(infos), dtype=np.float32)
            for i, (done, info) in enumerate(zip(dones, infos, strict=True)):
                if done:
                    obs = self.model.policy.obs_to_tensor(info["terminal_observation"])[0]
                    extra[i] = self.model.gamma * self.model.policy.predict_values(obs).item()
            self.bootstrap.append(extra)
            return True

    env = make_env(max_cycles=4)
    model = PPO("MlpPolicy", env, n_steps=8, batch_size=8, n_epochs=1, seed=0, device="cpu")
    model.set_logger(Logger(folder=None, output_formats=[]))  # SB3's default logger makes a folder in /tmp
    capture = Capture()
    model.learn(total_timesteps=8 * env.num_envs, callback=capture)
    stored = model.rollout_buffer.rewards
    raw, bootstrap = np.array(capture.rewards), np.array(capture.bootstrap)
    assert (bootstrap[[3, 7]] != 0).all() and (bootstrap[[0, 1, 2, 4, 5, 6]] == 0).all()
    np.testing.assert_allclose(stored, raw + bootstrap, rtol=1e-6, atol=1e-7)
    # the step after each truncation starts a new episode
    assert model.rollout_buffer.episode_starts[4].all() and not model.rollout_buffer.episode_starts[1:4].any()


# ------------------------------------------------------------------------------------------- seeding
def test_seeding_reproducible_distinct_and_sequenced():
    rng = np.random.default_rng(3)
    actions = random_actions(rng, N_COPIES * N_AGENTS, 3 * CONFIG["max_cycles"])
    a, b, c = make_env(), make_env(), make_env()
    a.seed(10)
    b.seed(10)
    c.seed(11)
    obs_a, rew_a, _, _ = rollout(a, actions)
    obs_b, rew_b, _, _ = rollout(b, actions)
    obs_c, rew_c, _, _ = rollout(c, actions)
    np.testing.assert_array_equal(obs_a, obs_b)
    np.testing.assert_array_equal(rew_a, rew_b)
    assert not np.array_equal(rew_a, rew_c)
    # copies differ (their own noise streams): compare copy 0's and copy 1's rewards
    per_copy = rew_a[:, ::N_AGENTS]
    assert not np.array_equal(per_copy[:, 0], per_copy[:, 1])
    # episodes differ from each other (the sequence continues at each autoreset)
    m = CONFIG["max_cycles"]
    assert not np.array_equal(rew_a[:m], rew_a[m : 2 * m])
    # the seed is used once: a second reset() continues the sequence, seed() again restarts it
    a.seed(10)
    first = a.reset()
    a.step(actions[0])
    r1 = a.step(actions[1])[1]
    a.reset()
    a.step(actions[0])
    r2 = a.step(actions[1])[1]
    assert not np.array_equal(r1, r2)
    a.seed(10)
    np.testing.assert_array_equal(a.reset(), first)
    a.step(actions[0])
    np.testing.assert_array_equal(a.step(actions[1])[1], r1)
    assert a.seed(5) == [5] * a.num_envs
    assert len(a.seed(None)) == a.num_envs


def test_ppo_seed_reproducible():
    """PPO(seed=...) works (SuperSuit's ConcatVecEnv crashed here) and two runs with one seed are identical."""

    def trained_params(seed: int):
        env = make_env(max_cycles=16)
        model = PPO("MlpPolicy", env, n_steps=16, batch_size=32, n_epochs=1, seed=seed, device="cpu")
        model.set_logger(Logger(folder=None, output_formats=[]))
        model.learn(total_timesteps=2 * 16 * env.num_envs)
        return np.concatenate([p.detach().numpy().ravel() for p in model.policy.parameters()])

    first, second, other = trained_params(0), trained_params(0), trained_params(1)
    np.testing.assert_array_equal(first, second)
    assert not np.array_equal(first, other)


def test_copy0_matches_pettingzoo_env():
    """Same seed and actions: copy 0 of the VecEnv is the PettingZoo env, step for step, across episodes."""
    max_cycles = CONFIG["max_cycles"]
    steps = 3 * max_cycles
    rng = np.random.default_rng(4)
    actions = random_actions(rng, N_COPIES * N_AGENTS, steps, p=0.4)
    vec = make_env()
    vec.seed(42)
    obs_vec, rew_vec, done_vec, infos_vec = rollout(vec, actions)

    pz = cnet_env.parallel_env(**CONFIG)
    obs_pz, _ = pz.reset(seed=42)
    agents = pz.possible_agents
    np.testing.assert_array_equal(obs_vec[0][:N_AGENTS], np.array([obs_pz[a] for a in agents]))
    for t in range(steps):
        obs_pz, rew_pz, _, trunc_pz, info_pz = pz.step({a: int(actions[t, i]) for i, a in enumerate(agents)})
        for i, agent in enumerate(agents):
            # the core computes a single copy's step cost with 1-D dot products and a batch with matrix products:
            # the same formula summed in another order, so costs agree to float64 round-off, not to the bit
            assert infos_vec[t][i]["cost"] == pytest.approx(info_pz[agent]["cost"], rel=1e-12)
            assert rew_vec[t, i] == pytest.approx(np.float32(rew_pz[agent]), rel=1e-6)  # float32 rewards
            assert done_vec[t, i] == trunc_pz[agent]
            for key in ("attempts", "starts", "deliveries", "losses", "collisions", "refusals"):
                assert infos_vec[t][i][key] == info_pz[agent][key]
        if trunc_pz[agents[0]]:
            for i, agent in enumerate(agents):
                np.testing.assert_array_equal(infos_vec[t][i]["terminal_observation"], obs_pz[agent])
            obs_pz, _ = pz.reset()  # no seed: the next episode of the same sequence
        np.testing.assert_array_equal(obs_vec[t + 1][:N_AGENTS], np.array([obs_pz[a] for a in agents]))
    np.testing.assert_array_equal(vec.env_method("state", indices=[0])[0], pz.state())


# ------------------------------------------------------------------------------------------- attributes
def test_get_set_attr_env_method_env_is_wrapped():
    env = make_env()
    n = env.num_envs
    assert env.get_attr("n_agents") == [N_AGENTS] * n
    assert env.get_attr("mac", indices=[0, -1]) == ["aloha", "aloha"]
    assert env.get_attr("copy_index") == [i // N_AGENTS for i in range(n)]
    assert env.get_attr("agent_index", indices=3) == [3 % N_AGENTS]
    assert env.get_attr("render_mode") == [None] * n
    assert env.has_attr("tau") and not env.has_attr("no_such_thing")
    with pytest.raises(AttributeError):
        env.get_attr("no_such_thing")
    with pytest.raises(IndexError):
        env.get_attr("mac", indices=[n])

    # free attributes are kept per sub-env, as DummyVecEnv sets them on each env object (SB3's test)
    for i in range(n):
        assert env.set_attr("current_step", i, indices=i) is None
    assert env.get_attr("current_step") == list(range(n))
    env.set_attr("current_step", 12, indices=[0, -1])
    assert env.get_attr("current_step", indices=[0, -1]) == [12, 12]

    # config fields: only comm_cost / max_cycles, for all sub-envs, validated
    env.set_attr("comm_cost", 1.0)
    assert env.get_attr("comm_cost") == [1.0] * n
    env.seed(0)
    env.reset()
    _, rewards, _, infos = env.step(np.ones(n, dtype=np.int64))
    assert rewards[0] == np.float32(-infos[0]["cost"] - 1.0 * infos[0]["starts"])
    with pytest.raises(ValueError, match="comm_cost must be >= 0"):
        env.set_attr("comm_cost", -1.0)
    with pytest.raises(ValueError, match="shared by all copies"):
        env.set_attr("comm_cost", 0.5, indices=[0])
    with pytest.raises(ValueError, match="cannot be changed"):
        env.set_attr("n_agents", 3)

    states = env.env_method("state")
    assert len(states) == n and states[0].shape == (N_AGENTS + N_AGENTS * OBS_DIM,)
    np.testing.assert_array_equal(states[1], env.core.state()[0])  # sub-env 1 is agent 1 of copy 0
    np.testing.assert_array_equal(env.env_method("observe", indices=[2])[0], env.core.observe()[1, 0])
    with pytest.raises(AttributeError):
        env.env_method("no_such_method")
    assert env.env_is_wrapped(Monitor) == [False] * n
    assert env.env_is_wrapped(Monitor, indices=[1, 2]) == [False, False]


# ------------------------------------------------------------------------------------------- wrappers
def test_vec_monitor_episode_returns():
    env = make_env()
    monitored = VecMonitor(env)
    monitored.seed(5)
    monitored.reset()
    rng = np.random.default_rng(5)
    total = np.zeros(env.num_envs)
    for a in random_actions(rng, env.num_envs, CONFIG["max_cycles"]):
        _, rewards, dones, infos = monitored.step(a)
        total += rewards
    assert dones.all()
    for i, info in enumerate(infos):
        assert info["episode"]["l"] == CONFIG["max_cycles"]
        assert info["episode"]["r"] == pytest.approx(total[i], rel=1e-6)
        assert info["episode"]["r"] == infos[i - i % N_AGENTS]["episode"]["r"]  # one team return per copy


def test_vec_normalize_terminal_observation():
    env = make_env()
    normalized = VecNormalize(VecMonitor(env), norm_obs=True, norm_reward=True)
    normalized.seed(6)
    normalized.reset()
    rng = np.random.default_rng(6)
    for a in random_actions(rng, env.num_envs, CONFIG["max_cycles"]):
        obs, _, dones, infos = normalized.step(a)
    assert dones.all()
    raw_terminal = normalized.unnormalize_obs(np.array([info["terminal_observation"] for info in infos]))
    # the raw terminal observation: nobody's clock exceeds the episode length
    assert (raw_terminal[:, OBS_TIME_SINCE_START] <= CONFIG["max_cycles"] * CONFIG["dt"] + 1e-6).all()
    np.testing.assert_allclose(normalized.get_original_obs()[:, OBS_TIME_SINCE_START], 0.0)
    assert obs.shape == (env.num_envs, OBS_DIM)


def test_evaluate_policy_with_baseline_matches_manual_rollout():
    """SB3's evaluate_policy scores a baseline's predict on the VecEnv; the mean episode return it reports is
    the mean over sub-envs of the summed team rewards of an identical manual rollout."""
    env = VecMonitor(make_env(max_cycles=40))
    policy = EventTriggered(delta=0.08)
    policy.reset(env.unwrapped.config, env.unwrapped.n_copies, seed=7)
    env.seed(8)
    mean, _ = evaluate_policy(policy, env, n_eval_episodes=env.num_envs, deterministic=True)

    manual = make_env(max_cycles=40)
    policy.reset(manual.config, manual.n_copies, seed=7)
    manual.seed(8)
    obs = manual.reset()
    total = np.zeros(manual.num_envs)
    starts = np.ones(manual.num_envs, dtype=bool)
    for _ in range(40):
        actions, _ = policy.predict(obs, episode_start=starts, deterministic=True)
        obs, rewards, dones, _ = manual.step(actions)
        starts = dones
        total += rewards
    assert mean == pytest.approx(total.mean(), rel=1e-5)
    assert mean < 0


# ------------------------------------------------------------------------------------------- stats and render
def test_pop_stats_match_infos():
    env = make_env(max_cycles=100)
    env.seed(9)
    env.reset()
    rng = np.random.default_rng(9)
    cost = starts = 0.0
    for a in random_actions(rng, env.num_envs, 50, p=0.1):
        _, _, _, infos = env.step(a)
        cost += sum(info["cost"] for info in infos[::N_AGENTS])
        starts += sum(info["starts"] for info in infos[::N_AGENTS])
    stats = env.pop_stats()
    sim_time = 50 * CONFIG["dt"] * N_COPIES
    assert stats["normalized_cost"] == pytest.approx(cost / sim_time / (CONFIG["tau"] * N_AGENTS * (N_AGENTS - 1)))
    assert stats["load"] == pytest.approx(starts / sim_time * CONFIG["tau"])
    assert stats["steps"] == 50
    assert np.isnan(env.pop_stats()["load"])  # the tally restarted


def test_render_modes():
    env = make_env(render_mode="rgb_array")
    env.seed(0)
    env.reset()
    env.step(np.ones(env.num_envs, dtype=np.int64))
    image = env.render()
    assert image.dtype == np.uint8 and image.ndim == 3 and image.shape[2] == 3
    assert env.get_images()[0].shape == image.shape
    with pytest.warns(UserWarning):
        assert env.render(mode="ansi") is None
    text_env = make_env(render_mode="ansi")
    text_env.reset()
    text_env.step(np.zeros(text_env.num_envs, dtype=np.int64))
    assert text_env.render().startswith("step      1")
    with pytest.warns(UserWarning):
        assert make_env().render() is None


def test_fold_sign_and_wrapper():
    """fold_sign picks one representative per (e, e_step_start) ↔ (−e, −e_step_start) pair, leaves the rest alone,
    and VecObsTransform(venv, fold_sign) applies it to observations and terminal observations."""
    rng = np.random.default_rng(11)
    obs = rng.normal(size=(50, OBS_DIM)).astype(np.float32)
    flipped = obs.copy()
    flipped[:, [OBS_E, OBS_E_STEP_START]] *= -1
    np.testing.assert_array_equal(fold_sign(obs), fold_sign(flipped))
    folded = fold_sign(obs)
    assert (folded[:, OBS_E] >= 0).all()
    np.testing.assert_array_equal(np.abs(folded[:, OBS_E_STEP_START]), np.abs(obs[:, OBS_E_STEP_START]))
    others = [i for i in range(OBS_DIM) if i not in (OBS_E, OBS_E_STEP_START)]
    np.testing.assert_array_equal(folded[:, others], obs[:, others])
    np.testing.assert_array_equal(fold_sign(folded), folded)

    raw, wrapped = make_env(), VecObsTransform(make_env(), fold_sign)
    raw.seed(12)
    wrapped.seed(12)
    raw.reset()
    wrapped.reset()
    for a in random_actions(rng, raw.num_envs, CONFIG["max_cycles"]):
        o_raw, r_raw, _, i_raw = raw.step(a)
        o_fold, r_fold, d_fold, i_fold = wrapped.step(a)
        np.testing.assert_array_equal(o_fold, fold_sign(o_raw))
        np.testing.assert_array_equal(r_fold, r_raw)
    assert d_fold.all()
    for a_info, b_info in zip(i_raw, i_fold, strict=True):
        np.testing.assert_array_equal(b_info["terminal_observation"], fold_sign(a_info["terminal_observation"]))


def test_bounded_features_lost_flag_and_cap():
    """The lost-packet flag is 0 while a packet is in flight and after it arrived, 1 once a collided packet came
    due; the time since start is clipped at the cap; e is folded."""
    cap = 0.05
    env = ConsensusVecEnv(1, n_agents=2, mac="aloha", tau=0.03, dt=0.01, max_cycles=1000)
    transform = feature_map("bounded", env.config, time_cap=cap)
    assert feature_map("raw", env.config) is None and feature_map("folded", env.config) is fold_sign
    with pytest.raises(ValueError, match="feature map"):
        feature_map("nope", env.config)
    env.seed(0)
    env.reset()
    silent, one, both = np.array([0, 0]), np.array([1, 0]), np.array([1, 1])
    # agent 0 alone: in flight for 3 steps, then delivered
    flags = []
    for a in [one, silent, silent, silent, silent]:
        obs = env.step(a)[0]
        flags.append(transform(obs)[0, OBS_TIME_SINCE_ARRIVAL])
    assert env.last_result is not None
    assert flags == [0, 0, 0, 0, 0]
    # both at once: collision; flag rises when the packets come due (3 steps later) and stays up
    flags = []
    for a in [both, silent, silent, silent, silent, silent, silent]:
        obs = env.step(a)[0]
        feats = transform(obs)
        flags.append(feats[0, OBS_TIME_SINCE_ARRIVAL])
        assert feats[0, OBS_TIME_SINCE_START] == pytest.approx(min(obs[0, OBS_TIME_SINCE_START], cap))
    assert flags == [0, 0, 1, 1, 1, 1, 1]
    assert feats[0, OBS_TIME_SINCE_START] == np.float32(cap) and obs[0, OBS_TIME_SINCE_START] > cap
    # a delivered packet clears the flag again
    for a in [one, silent, silent]:
        obs = env.step(a)[0]
    assert transform(obs)[:, OBS_TIME_SINCE_ARRIVAL].tolist() == [0, 0]
    assert (transform(obs)[:, OBS_E] >= 0).all()


def test_clipped_features():
    rng = np.random.default_rng(13)
    obs = np.abs(rng.normal(size=(40, OBS_DIM))).astype(np.float32) * 3
    obs[:, OBS_E] *= np.where(rng.random(40) < 0.5, -1, 1)
    config = make_env().config
    out = feature_map("clipped", config, time_cap=1.5)(obs)
    np.testing.assert_array_equal(out[:, OBS_TIME_SINCE_START], np.minimum(obs[:, OBS_TIME_SINCE_START], 1.5))
    np.testing.assert_array_equal(out[:, OBS_TIME_SINCE_ARRIVAL], np.minimum(obs[:, OBS_TIME_SINCE_ARRIVAL], 1.5))
    np.testing.assert_array_equal(out[:, OBS_E], np.abs(obs[:, OBS_E]))
    with pytest.raises(ValueError, match="time_cap"):
        feature_map("clipped", config, time_cap=0.0)


def test_minimal_step_infos_change_nothing_but_the_infos():
    """step_infos=False (what training uses): the same observations, rewards and dones on one seed; infos hold only
    what SB3 reads (TimeLimit.truncated, and terminal_observation at the horizon); the counts stay in pop_stats."""
    full, lean = make_env(max_cycles=30), make_env(max_cycles=30, step_infos=False)
    monitored = VecMonitor(lean)
    full.seed(3), monitored.seed(3)
    np.testing.assert_array_equal(full.reset(), monitored.reset())
    rng = np.random.default_rng(1)
    for _ in range(45):
        actions = (rng.random(full.num_envs) < 0.2).astype(np.int64)
        a = full.step(actions)
        b = monitored.step(actions)
        for x, y in zip(a[:3], b[:3], strict=True):
            np.testing.assert_array_equal(x, y)
        for info_full, info_lean in zip(a[3], b[3], strict=True):
            assert set(info_lean) <= {"TimeLimit.truncated", "terminal_observation", "episode"}
            assert info_lean["TimeLimit.truncated"] == info_full["TimeLimit.truncated"]
            if "terminal_observation" in info_full:
                np.testing.assert_array_equal(info_full["terminal_observation"], info_lean["terminal_observation"])
                assert "episode" in info_lean  # VecMonitor still closes the episode
    assert full.pop_stats() == lean.pop_stats()
    with pytest.raises(TypeError, match="step_infos"):
        ConsensusVecEnv(2, step_infos="no")
