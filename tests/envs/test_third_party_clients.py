"""The faces under the third-party clients that broke them (issue 10 items 5, 7, 8, 9, 12).

Each test drives the real client and skips, saying which, where that client is not installed: only Gymnasium
and stable-baselines3 are project dependencies (the second through the ``train`` extra); TorchRL, RLlib and
SuperSuit are not, so CI skips their tests and a developer who has them installed runs them.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

import cnet_env
from cnet_env.sim.core import COUNTER_KEYS

REPO_ROOT = Path(__file__).resolve().parents[2]
#: the id that works without a prior ``import cnet_env`` (Gymnasium imports the module before the ``:``)
QUALIFIED_ID = f"cnet_env:{cnet_env.ENV_ID}"


def fresh_python(script: str) -> subprocess.CompletedProcess[str]:
    """Run ``script`` in a new interpreter that imports this checkout's ``cnet_env`` (only if asked to)."""
    path = os.pathsep.join(p for p in (str(REPO_ROOT), os.environ.get("PYTHONPATH", "")) if p)
    return subprocess.run(
        [sys.executable, "-c", script],
        cwd=REPO_ROOT,
        env={**os.environ, "PYTHONPATH": path},
        capture_output=True,
        text=True,
        timeout=120,
    )


# ---------------------------------------------------------------------------------------------- 7. Gymnasium ids
def test_gymnasium_make_qualified_id_in_a_fresh_process() -> None:
    """Issue 10.7: Gymnasium 1.x loads no plugin entry points; ``"cnet_env:..."`` imports the package itself."""
    done = fresh_python(
        "import sys, gymnasium\n"
        "assert 'cnet_env' not in sys.modules\n"
        f"env = gymnasium.make({QUALIFIED_ID!r}, n_agents=2, max_cycles=3)\n"
        "obs, info = env.reset(seed=0)\n"
        "print(type(env.unwrapped).__name__, obs.shape, sorted(info)[:2])\n"
    )
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "ConsensusGymEnv (20,) ['attempts', 'collisions']"
    # the bare id still needs the import: what the docstrings say
    bare = fresh_python(f"import gymnasium; gymnasium.make({cnet_env.ENV_ID!r})")
    assert bare.returncode != 0 and "NotFound" in bare.stderr  # NamespaceNotFound / NameNotFound by version


@pytest.mark.slow  # end to end: SB3 starting two worker processes (each imports the package and torch)
def test_subproc_vec_env_with_the_default_start_method() -> None:
    """Issue 10.7: SB3's ``make_vec_env(..., vec_env_cls=SubprocVecEnv)`` (forkserver/spawn workers)."""
    pytest.importorskip("stable_baselines3", reason="stable-baselines3 (the train extra) is not installed")
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.vec_env import SubprocVecEnv

    venv = make_vec_env(
        QUALIFIED_ID, n_envs=2, seed=3, vec_env_cls=SubprocVecEnv, env_kwargs={"n_agents": 2, "max_cycles": 4}
    )
    try:
        obs = venv.reset()
        assert obs.shape == (2, 20)
        for _ in range(4):
            obs, rewards, dones, infos = venv.step(np.ones((2, 2), dtype=np.int8))
        assert dones.all() and all(info["TimeLimit.truncated"] for info in infos)
        assert rewards[0] != rewards[1]  # make_vec_env seeds the workers 3 and 4
    finally:
        venv.close()


# ---------------------------------------------------------------------------------------------- 5, 9. TorchRL
def test_torchrl_pettingzoo_wrapper_keeps_the_info_keys() -> None:
    """Issue 10.5: TorchRL builds its info spec at reset; with empty reset infos it dropped cost and counters."""
    pytest.importorskip("torchrl", reason="TorchRL is not installed (not a project dependency)")
    from torchrl.envs.libs.pettingzoo import PettingZooWrapper

    env = PettingZooWrapper(env=cnet_env.parallel_env(n_agents=3, max_cycles=10), use_mask=False)
    (group,) = env.group_map
    info_spec = env.full_observation_spec[group, "info"]
    assert {"cost", *COUNTER_KEYS, "started", "lost"} <= set(info_spec.keys())
    rollout = env.rollout(5)
    costs = rollout["next", group, "info", "cost"]
    assert costs.shape[:2] == (5, 3) and bool((costs > 0).all())


def test_torchrl_gym_env_frame_skip() -> None:
    """Issue 10.9: TorchRL's GymEnv retries without ``frameskip`` only on Python's wording of the error."""
    pytest.importorskip("torchrl", reason="TorchRL is not installed (not a project dependency)")
    from torchrl.envs.libs.gym import GymEnv

    env = GymEnv(QUALIFIED_ID, frame_skip=2, n_agents=2, max_cycles=6)
    rollout = env.rollout(3)
    assert rollout["next", "observation"].shape == (3, 20)


# ---------------------------------------------------------------------------------------------- 8. RLlib
def test_rllib_parallel_pettingzoo_env_render() -> None:
    """Issue 10.8: RLlib's ``ParallelPettingZooEnv.render()`` calls ``par_env.render(self.render_mode)``."""
    pytest.importorskip("ray.rllib", reason="RLlib (ray[rllib]) is not installed (not a project dependency)")
    from ray.rllib.env.wrappers.pettingzoo_env import ParallelPettingZooEnv

    env = ParallelPettingZooEnv(cnet_env.parallel_env(render_mode="ansi"))
    env.reset(seed=0)
    env.step({agent: 1 for agent in env.par_env.possible_agents})
    assert env.render().startswith("step      1")


# ---------------------------------------------------------------------------------------------- 12. SuperSuit
def supersuit_vec_env(n_copies: int, **config: Any) -> Any:
    """PettingZoo's usual SB3 route: SuperSuit's Markov vector env of the parallel env, concatenated."""
    import supersuit

    venv = supersuit.pettingzoo_env_to_vec_env_v1(cnet_env.parallel_env(**config))
    return supersuit.concat_vec_envs_v1(venv, n_copies, num_cpus=0, base_class="stable_baselines3")


def test_supersuit_route_as_documented() -> None:
    """Issue 10.12: exactly what ``cnet_env.envs.vec_env``'s docstring says was measured with SuperSuit 3.11.

    If a SuperSuit release fixes a point, this test fails and the docstring must be updated.
    """
    pytest.importorskip("supersuit", reason="SuperSuit is not installed (not a project dependency)")
    pytest.importorskip("stable_baselines3", reason="stable-baselines3 (the train extra) is not installed")
    from stable_baselines3 import PPO

    import cnet_env.envs.vec_env

    assert "SuperSuit 3.11.0" in (cnet_env.envs.vec_env.__doc__ or "")
    n_agents, max_cycles = 3, 5
    venv = supersuit_vec_env(2, n_agents=n_agents, mac="aloha", max_cycles=max_cycles)
    # PPO(seed=...) crashes, and so does reset(seed=...): no way to seed the copies
    with pytest.raises(AttributeError, match="'ConcatVecEnv' object has no attribute 'seed'"):
        PPO("MlpPolicy", venv, seed=1, n_steps=8, batch_size=8)
    with pytest.raises(AttributeError, match="has no attribute 'seed'"):
        venv.reset(seed=1)
    # the copies differ under identical actions (each reset from fresh entropy) ...
    venv.reset()
    rewards, infos, dones = [], [], np.zeros(2 * n_agents, dtype=bool)
    for _ in range(max_cycles):
        _, step_rewards, dones, infos = venv.step(np.zeros(2 * n_agents, dtype=np.int64))
        rewards.append(step_rewards)
    rewards_array = np.array(rewards)
    assert not np.array_equal(rewards_array[:, 0], rewards_array[:, n_agents])
    # ... and at the horizon the infos have a terminal observation but no TimeLimit.truncated
    assert dones.all()
    assert all("terminal_observation" in info and "TimeLimit.truncated" not in info for info in infos)
    venv.close()
