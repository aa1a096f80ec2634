"""Hardening of the environment faces against what real callers do (issue 10 items 1-6, 8-11; issue 9 item 8).

Copies (pickle, deepcopy) continue bitwise identically; wrong action containers, float32 times and oversized
step counts get clear errors (or are accepted) at the boundary; reset infos have the step infos' keys; the
render mode may be passed again; unknown keywords are refused in Python's wording; the factories carry the env
card; no public function hides a submodule; the package imports without PettingZoo's registry (PettingZoo 1.26).

Nothing here needs stable-baselines3 or torch except the ``ConsensusVecEnv`` tests, which skip without it (the
oldest-versions CI venv runs this file). Third-party clients are exercised in ``test_third_party_clients.py``.
"""

from __future__ import annotations

import copy
import importlib
import inspect
import pickle
import pkgutil
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import gymnasium
import numpy as np
import pettingzoo
import pytest
from pettingzoo.utils.conversions import parallel_to_aec_wrapper
from pettingzoo.utils.wrappers import OrderEnforcingWrapper

import cnet_env
from cnet_env import ENV_ID, MAC_NAMES, ConsensusConfig
from cnet_env.sim.config import MAX_STEPS, WHOLE_STEPS_MAX_DEVIATION, WHOLE_STEPS_RTOL, whole_steps
from cnet_env.sim.core import COUNTER_KEYS

REPO_ROOT = Path(__file__).resolve().parents[2]
AGENT_FLAGS = ("started", "refused", "delivered", "lost")
STEP_INFO_KEYS = {"cost", *COUNTER_KEYS, *AGENT_FLAGS}


def channel_config(mac: str) -> dict[str, Any]:
    """A configuration where ``mac`` does its characteristic thing in a few dozen random steps.

    τ = 3 steps so that packets overlap; a TDMA slot longer than τ; heavy iid loss. Any other channel (one added
    to the registry later) gets the common part, so the tests parametrised over MAC_NAMES pick it up.
    """
    config: dict[str, Any] = {"mac": mac, "tau": 0.03, "dt": 0.01, "render_mode": "ansi"}
    if mac == "tdma":
        config["slot"] = 0.05
    if mac == "bernoulli":
        config["loss_prob"] = 0.4
    return config


from conftest import assert_same  # noqa: E402 (exact, bitwise equality of nested episodes)

COPIERS: dict[str, Callable[[Any], Any]] = {
    "pickle": lambda env: pickle.loads(pickle.dumps(env)),
    "deepcopy": copy.deepcopy,
}


# ---------------------------------------------------------------------------------------------- 1. copies
def parallel_trajectory(env: cnet_env.ConsensusParallelEnv, actions: np.ndarray) -> list[Any]:
    """Everything the parallel env hands out over ``actions`` (stops at truncation)."""
    record: list[Any] = []
    for step_actions in actions:
        out = env.step({agent: int(a) for agent, a in zip(env.possible_agents, step_actions, strict=True)})
        record.append((*out, env.state(), env.render()))
        if not env.agents:
            break
    return record


def aec_trajectory(env: Any, actions: np.ndarray) -> list[Any]:
    """Everything the AEC env hands out over ``actions``, agent by agent."""
    record: list[Any] = []
    for step_actions in actions:
        for action in step_actions:
            if not env.agents:
                return record
            obs, reward, termination, truncation, info = env.last()
            record.append((env.agent_selection, obs, reward, termination, truncation, info))
            env.step(None if termination or truncation else int(action))
        record.append((env.state(), env.render()))
    return record


@pytest.mark.parametrize("how", list(COPIERS))
@pytest.mark.parametrize("mac", MAC_NAMES)
def test_parallel_env_copy_continues_identically(mac: str, how: str) -> None:
    """Issue 10.1: ``pickle``/``deepcopy`` of a running parallel env work, and the copy goes on bitwise alike."""
    env = cnet_env.parallel_env(max_cycles=60, **channel_config(mac))
    actions = np.random.default_rng(5).random((70, 3)) < 0.3
    env.reset(seed=9)
    parallel_trajectory(env, actions[:10])  # mid-episode, packets in flight
    twin = COPIERS[how](env)
    original, copied = parallel_trajectory(env, actions[10:]), parallel_trajectory(twin, actions[10:])
    assert len(original) == 50  # ran to the truncation
    assert_same(original, copied)
    assert sum(entry[4]["agent_0"]["starts"] for entry in original) > 0  # the channel was exercised
    # the copies are independent: a new episode in one leaves the other where it was
    twin.reset(seed=1)
    assert env.agents == [] and twin.agents == twin.possible_agents


@pytest.mark.parametrize("how", list(COPIERS))
@pytest.mark.parametrize("mac", MAC_NAMES)
def test_aec_env_copy_continues_identically(mac: str, how: str) -> None:
    """Issue 10.1 for the AEC form (PettingZoo's wrappers around the parallel env)."""
    env = cnet_env.env(max_cycles=40, **channel_config(mac))
    actions = np.random.default_rng(6).random((45, 3)) < 0.3
    env.reset(seed=4)
    aec_trajectory(env, actions[:7])
    twin = COPIERS[how](env)
    original, copied = aec_trajectory(env, actions[7:]), aec_trajectory(twin, actions[7:])
    assert len(original) > 100
    assert_same(original, copied)


@pytest.mark.parametrize("how", list(COPIERS))
def test_gymnasium_env_copy_continues_identically(how: str) -> None:
    env = gymnasium.make(ENV_ID, max_cycles=30, **channel_config("aloha"))
    env.reset(seed=2)
    actions = (np.random.default_rng(1).random((30, 3)) < 0.3).astype(np.int8)
    for action in actions[:5]:
        env.step(action)
    twin = COPIERS[how](env)
    assert_same([env.step(a) for a in actions[5:]], [twin.step(a) for a in actions[5:]])


@pytest.mark.parametrize("how", list(COPIERS))
def test_vec_env_copy_continues_identically(how: str) -> None:
    pytest.importorskip("stable_baselines3", reason="ConsensusVecEnv needs stable-baselines3 (the train extra)")
    from cnet_env.envs.vec_env import ConsensusVecEnv

    env = ConsensusVecEnv(3, n_agents=2, mac="aloha", tau=0.03, dt=0.01, max_cycles=8)
    env.seed(3)
    env.reset()
    actions = (np.random.default_rng(2).random((20, env.num_envs)) < 0.3).astype(np.int64)
    for action in actions[:3]:
        env.step(action)
    twin = COPIERS[how](env)
    assert_same([env.step(a) for a in actions[3:]], [twin.step(a) for a in actions[3:]])


# ---------------------------------------------------------------------------------------------- 2. action containers
@pytest.mark.parametrize("actions", [[0, 0, 0], (0, 1, 0), np.zeros(3, dtype=np.int64), None, 1, "agent_0"])
def test_parallel_step_needs_a_dict_keyed_by_agent(actions: Any) -> None:
    """Issue 10.2: a list/tuple/array/None is refused with a TypeError that says what is expected."""
    env = cnet_env.parallel_env()
    env.reset(seed=0)
    with pytest.raises(TypeError, match=r"actions must be a dict keyed by agent name \(\['agent_0', 'agent_1'"):
        env.step(actions)
    assert env.core.step_count == 0  # the refused call did not advance the episode
    env.step(dict.fromkeys(env.agents, 0))


@pytest.mark.parametrize(
    "actions, error, pattern",
    [
        (None, TypeError, r"actions must be an array of 6 entries"),
        ({"agent_0": 1}, TypeError, r"actions must be an array of 6 entries"),
        ("010101", TypeError, r"actions must be an array of 6 entries"),
        ([None] * 6, TypeError, r"numbers or bools.*dtype object"),
        (np.zeros(5), ValueError, r"actions must have 6 entries \(R·N\)"),
    ],
)
def test_vec_env_step_refuses_bad_containers(actions: Any, error: type[Exception], pattern: str) -> None:
    """Issue 10.2: ``ConsensusVecEnv.step(None)`` says what is wrong instead of "step_wait() without step_async()"."""
    pytest.importorskip("stable_baselines3", reason="ConsensusVecEnv needs stable-baselines3 (the train extra)")
    from cnet_env.envs.vec_env import ConsensusVecEnv

    env = ConsensusVecEnv(3, n_agents=2)
    env.reset()
    with pytest.raises(error, match=pattern):
        env.step(actions)
    env.step(np.zeros(6, dtype=np.int64))  # nothing half-done was left behind
    with pytest.raises(RuntimeError, match=r"step_wait\(\) called without step_async\(\)"):
        env.step_wait()


# ---------------------------------------------------------------------------------------------- 3. float32 times
@pytest.mark.parametrize(
    "kwargs, steps",
    [
        ({"tau": np.float32(0.1)}, (10, 10)),
        ({"tau": np.float32(0.1), "dt": np.float32(0.01)}, (10, 10)),
        ({"mac": "tdma", "tau": np.float32(0.03), "dt": np.float32(0.01), "slot": np.float32(0.07)}, (3, 7)),
        ({"mac": "tdma", "tau": 0.3, "dt": np.float32(0.1), "slot": np.float32(0.7)}, (3, 7)),
    ],
)
def test_float32_times_are_whole_steps(kwargs: dict[str, Any], steps: tuple[int, int]) -> None:
    """Issue 10.3: float32 τ, dt and slot (off by ~6e-8 of themselves) are whole numbers of steps."""
    config = ConsensusConfig(**kwargs)
    assert (config.tau_steps, config.slot_steps) == steps
    env = cnet_env.parallel_env(**kwargs)
    env.reset(seed=0)
    env.step(dict.fromkeys(env.agents, 1))


@pytest.mark.parametrize(
    "kwargs",
    [
        {"tau": 0.105, "dt": 0.01},  # 10.5 steps
        {"tau": np.float32(0.105), "dt": np.float32(0.01)},
        {"tau": 0.1001, "dt": 0.01},  # 10.01 steps
        {"mac": "tdma", "tau": 0.1, "dt": 0.01, "slot": np.float32(0.155)},
    ],
)
def test_fractions_of_a_step_are_still_refused(kwargs: dict[str, Any]) -> None:
    with pytest.raises(ValueError, match=r"(tau|slot) must be a positive whole number of steps"):
        ConsensusConfig(**kwargs)


def test_whole_steps_tolerance_is_the_documented_one() -> None:
    """Just inside the relative tolerance is accepted, just outside refused; the cap holds at large counts."""
    assert WHOLE_STEPS_RTOL == 1e-6 and WHOLE_STEPS_MAX_DEVIATION == 0.25
    assert whole_steps("tau", 10 * (1 + 0.9 * WHOLE_STEPS_RTOL), 1.0) == 10
    assert whole_steps("tau", 10 * (1 - 0.9 * WHOLE_STEPS_RTOL), 1.0) == 10
    with pytest.raises(ValueError, match=r"tau must be a positive whole number of steps of dt=1\.0"):
        whole_steps("tau", 10 * (1 + 1.1 * WHOLE_STEPS_RTOL), 1.0)
    # at 10^6 steps the relative tolerance would be a whole step: the cap keeps it below half a step
    assert whole_steps("tau", 999_999.8, 1.0) == 1_000_000
    with pytest.raises(ValueError, match="whole number of steps"):
        whole_steps("tau", 999_999.6, 1.0)


# ---------------------------------------------------------------------------------------------- 4. size limits
@pytest.mark.parametrize(
    "kwargs, pattern",
    [
        ({"dt": 1e-300}, r"tau/dt must be at most MAX_STEPS=1000000 steps, got tau=0\.1, dt=1e-300"),
        ({"tau": 1e6}, r"tau/dt must be at most MAX_STEPS=1000000 steps, got tau=1000000\.0, dt=0\.01"),
        ({"tau": 1e10, "dt": 1e-300}, r"tau/dt must be at most MAX_STEPS"),  # the ratio overflows to inf
        ({"mac": "tdma", "tau": 0.1, "slot": 1e5}, r"slot/dt must be at most MAX_STEPS"),
        (
            {"mac": "tdma", "n_agents": 11, "tau": 0.1, "dt": 1e-6},
            r"TDMA frame n_agents·slot/dt must be at most MAX_STEPS=1000000 steps, got n_agents=11, slot=0\.1",
        ),
    ],
)
def test_oversized_step_counts_are_refused_at_construction(kwargs: dict[str, Any], pattern: str) -> None:
    """Issue 10.4: no 10⁸-slot ring, no numpy "Maximum allowed dimension exceeded" at reset."""
    assert MAX_STEPS == 10**6
    with pytest.raises(ValueError, match=pattern):
        cnet_env.parallel_env(**kwargs)
    with pytest.raises(ValueError, match=pattern):
        ConsensusConfig.from_kwargs(**kwargs)


def test_step_counts_up_to_the_limit_are_accepted() -> None:
    assert ConsensusConfig(tau=1.0, dt=1e-6).tau_steps == MAX_STEPS
    frame = ConsensusConfig(mac="tdma", n_agents=10, tau=0.1, dt=1e-6)
    assert frame.n_agents * frame.slot_steps == MAX_STEPS
    # the frame limit is TDMA's: other channels have no frame
    assert ConsensusConfig(mac="aloha", n_agents=11, tau=0.1, dt=1e-6).tau_steps == 100_000


def test_parallel_step_dicts_are_fresh_every_step() -> None:
    """The step dicts are built from prebuilt ones (speed): each step hands out new dicts, so a caller that changes
    its own (RLlib adds ``"__all__"``) changes nothing the env hands out later; the last step truncates everyone."""
    env = cnet_env.parallel_env(max_cycles=3)
    env.reset(seed=0)
    seen: list[Any] = []
    for _ in range(3):
        out = env.step(dict.fromkeys(env.agents, 0))
        assert all(list(d) == env.possible_agents for d in out)
        assert all(d is not earlier for d in out for step in seen for earlier in step)
        for d in out[1:4]:
            d["__all__"] = True  # what RLlib's ParallelPettingZooEnv does to terminations and truncations
        seen.append(out)
    assert [list(step[3].values())[:-1] for step in seen] == [[False] * 3, [False] * 3, [True] * 3]
    assert not any(v for step in seen for v in list(step[2].values())[:-1])  # never a termination


def test_group_info_spells_out_the_group_keys_in_order() -> None:
    """``group_info`` lists its keys by hand (cheaper than a loop): they are ``cost`` and GROUP_INFO_KEYS in order,
    each the StepResult array's entry of that copy as a Python number."""
    from cnet_env.envs.pettingzoo_env import GROUP_INFO_KEYS, group_info

    core = cnet_env.ConsensusCore(ConsensusConfig(n_agents=4, mac="aloha"), n_copies=3)
    core.reset(seed=1)
    results = [core.step(np.random.default_rng(k).random((3, 4)) < 0.5) for k in range(30)]
    for result in results:
        for copy_index in range(3):
            info = group_info(result, copy_index)
            assert list(info) == ["cost", *GROUP_INFO_KEYS]
            for key, value in info.items():
                assert type(value) is type(getattr(result, key)[copy_index].item())
                assert value == getattr(result, key)[copy_index]
    assert sum(group_info(r, 0)["starts"] + group_info(r, 0)["losses"] for r in results) > 0


# ---------------------------------------------------------------------------------------------- 5. reset infos
@pytest.mark.parametrize("mac", MAC_NAMES)
def test_parallel_reset_infos_have_the_step_keys(mac: str) -> None:
    """Issue 10.5: reset infos carry every step-info key (zeros, False), one dict per agent."""
    env = cnet_env.parallel_env(**channel_config(mac))
    _, reset_infos = env.reset(seed=0)
    _, _, _, _, step_infos = env.step(dict.fromkeys(env.agents, 1))
    for agent in env.possible_agents:
        assert reset_infos[agent].keys() == step_infos[agent].keys() == STEP_INFO_KEYS
        assert [type(reset_infos[agent][k]) for k in step_infos[agent]] == [type(v) for v in step_infos[agent].values()]
        assert reset_infos[agent]["cost"] == 0.0 and not any(reset_infos[agent][k] for k in STEP_INFO_KEYS)
    reset_infos["agent_0"]["cost"] = 1.0
    assert reset_infos["agent_1"]["cost"] == 0.0  # not one shared dict


def test_aec_and_gymnasium_reset_infos_have_the_step_keys() -> None:
    aec = cnet_env.env()
    aec.reset(seed=0)
    assert aec.infos["agent_0"].keys() == STEP_INFO_KEYS
    gym_env = gymnasium.make(ENV_ID, n_agents=4)
    _, reset_info = gym_env.reset(seed=0)
    _, _, _, _, step_info = gym_env.step(np.ones(4, dtype=np.int8))
    assert reset_info.keys() == step_info.keys() == STEP_INFO_KEYS
    for key in AGENT_FLAGS:
        assert reset_info[key].dtype == step_info[key].dtype == bool and reset_info[key].shape == (4,)
        assert not reset_info[key].any()


def test_vec_env_reset_infos_have_the_step_keys() -> None:
    pytest.importorskip("stable_baselines3", reason="ConsensusVecEnv needs stable-baselines3 (the train extra)")
    from cnet_env.envs.vec_env import ConsensusVecEnv

    env = ConsensusVecEnv(2, n_agents=3)
    env.reset()
    _, _, _, infos = env.step(np.zeros(env.num_envs, dtype=np.int64))
    assert len(env.reset_infos) == env.num_envs
    for reset_info, info in zip(env.reset_infos, infos, strict=True):
        assert reset_info.keys() == info.keys()
        assert reset_info["TimeLimit.truncated"] is False and reset_info["cost"] == 0.0
    assert len({id(info) for info in env.reset_infos}) == env.num_envs


# ---------------------------------------------------------------------------------------------- 6. PettingZoo 1.26
def test_import_without_pettingzoo_registry() -> None:
    """Issue 10.6: PettingZoo 1.26 has no registry; ``import cnet_env`` and both envs must still work.

    Emulated in a fresh interpreter by removing the registry from this PettingZoo before the import (the
    oldest-versions venv of ``.ci/run`` runs this file under the real PettingZoo 1.26).
    """
    script = (
        "import pettingzoo\n"
        "for name in ('parallel_registry', 'aec_registry', 'register', 'make'):\n"
        "    if hasattr(pettingzoo, name): delattr(pettingzoo, name)\n"
        "import cnet_env\n"
        "par = cnet_env.parallel_env(); par.reset(seed=0); par.step(dict.fromkeys(par.agents, 1))\n"
        "aec = cnet_env.env(); aec.reset(seed=0); aec.step(1)\n"
        "import gymnasium; gymnasium.make(cnet_env.ENV_ID).reset(seed=0)\n"
        "print('ok')\n"
    )
    done = subprocess.run([sys.executable, "-c", script], cwd=REPO_ROOT, capture_output=True, text=True, timeout=60)
    assert done.returncode == 0 and done.stdout.strip() == "ok", done.stderr


@pytest.mark.skipif(not hasattr(pettingzoo, "aec_registry"), reason="this PettingZoo (< 1.27) has no registry")
def test_pettingzoo_registry_entry_points() -> None:
    """The registered entry points name the renamed module (``cnet_env.envs.pettingzoo_env``)."""
    for registry, factory in ((pettingzoo.parallel_registry, "parallel_env"), (pettingzoo.aec_registry, "env")):
        assert registry[ENV_ID].entry_point == f"cnet_env.envs.pettingzoo_env:{factory}"
    assert isinstance(pettingzoo.make("aec", ENV_ID), OrderEnforcingWrapper)


# ---------------------------------------------------------------------------------------------- 8. render mode
def test_render_accepts_its_own_mode_again() -> None:
    """Issue 10.8: RLlib calls ``par_env.render(self.render_mode)``; PettingZoo's own call passes nothing."""
    env = cnet_env.parallel_env(render_mode="ansi")
    env.reset(seed=0)
    env.step(dict.fromkeys(env.agents, 1))
    line = env.render()
    assert line.startswith("step      1") and env.render("ansi") == line and env.render(None) == line
    refused = r"render mode must be None or the render_mode given at construction \('ansi'\), got 'rgb_array'"
    with pytest.raises(ValueError, match=refused):
        env.render("rgb_array")
    quiet = cnet_env.parallel_env()
    quiet.reset(seed=0)
    with pytest.raises(ValueError, match=r"construction \(None\), got 'human'"):
        quiet.render("human")
    aec = cnet_env.env(render_mode="ansi")
    aec.reset(seed=0)
    assert aec.render().startswith("step      0")


class _RLlibStyleWrapper:
    """What RLlib's ``ParallelPettingZooEnv.render`` does: its own ``render_mode`` (None unless set) is passed."""

    render_mode: str | None = None

    def __init__(self, par_env: cnet_env.ConsensusParallelEnv) -> None:
        self.par_env = par_env

    def render(self) -> Any:
        return self.par_env.render(self.render_mode)


def test_rllib_style_render_call() -> None:
    env = cnet_env.parallel_env(render_mode="rgb_array")
    env.reset(seed=0)
    frame = _RLlibStyleWrapper(env).render()
    assert frame.dtype == np.uint8 and frame.ndim == 3


# ---------------------------------------------------------------------------------------------- 9. unknown keywords
@pytest.mark.parametrize(
    "make",
    [
        cnet_env.parallel_env,
        cnet_env.env,
        cnet_env.raw_env,
        lambda **kw: gymnasium.make(ENV_ID, **kw),
        ConsensusConfig.from_kwargs,
    ],
    ids=["parallel_env", "env", "raw_env", "gymnasium.make", "from_kwargs"],
)
def test_unknown_keyword_uses_pythons_wording(make: Callable[..., Any]) -> None:
    """Issue 10.9: TorchRL's GymEnv drops ``frameskip`` only on "unexpected keyword argument 'frameskip'"."""
    with pytest.raises(TypeError, match=r"got an unexpected keyword argument 'frameskip'; allowed keywords: \["):
        make(frameskip=4)
    with pytest.raises(TypeError) as raised:
        make(foo=1, frameskip=4)
    message = str(raised.value)
    assert "unexpected keyword argument 'foo'" in message and "unexpected keyword argument 'frameskip'" in message
    assert "'n_agents', 'mac', 'tau', 'dt'" in message  # the allowed keywords, in field order


# ---------------------------------------------------------------------------------------------- 10. vec env infos
def test_vec_env_infos_are_one_dict_per_sub_environment() -> None:
    """Issue 10.10: a wrapper writing into one agent's info on a non-final step writes into that info only."""
    pytest.importorskip("stable_baselines3", reason="ConsensusVecEnv needs stable-baselines3 (the train extra)")
    from cnet_env.envs.vec_env import ConsensusVecEnv

    env = ConsensusVecEnv(2, n_agents=3, max_cycles=5)
    env.reset()
    for _ in range(5):
        _, _, dones, infos = env.step(np.ones(env.num_envs, dtype=np.int64))
        assert len({id(info) for info in infos}) == env.num_envs
        infos[0]["written"] = True
        assert ["written" in info for info in infos] == [True] + [False] * 5
        assert infos[1]["starts"] == infos[0]["starts"] and infos[3]["cost"] != infos[0]["cost"]
    assert dones.all()


# ---------------------------------------------------------------------------------------------- 11. docs and metadata
@pytest.mark.parametrize("factory", [cnet_env.parallel_env, cnet_env.env, cnet_env.raw_env])
def test_factories_carry_the_env_card(factory: Callable[..., Any]) -> None:
    """Issue 10.11: ``help(cnet_env.parallel_env)`` shows the env card, not one line."""
    doc = inspect.getdoc(factory)
    assert doc is not None and len(doc.splitlines()) > 40
    for section in ("## Description", "## Action space", "## Observation space", "## Rewards", "## Arguments"):
        assert section in doc
    assert "| 0     | noise_since_start" in doc  # the table is dedented with the rest


def test_pyproject_metadata() -> None:
    """Issue 10.11: ``pip show`` has a homepage and authors; the license is an SPDX string; no dead entry point."""
    tomllib = pytest.importorskip("tomllib", reason="tomllib is Python >= 3.11")
    project = tomllib.loads((REPO_ROOT / "pyproject.toml").read_text())
    meta = project["project"]
    assert meta["license"] == "MIT"
    assert meta["authors"] == [{"name": "cnet_env developers"}]
    assert {"Homepage", "Repository", "Issues"} <= set(meta["urls"])
    assert "License :: OSI Approved :: MIT License" not in meta["classifiers"]  # SPDX license: no license classifier
    assert any(c.startswith("Programming Language :: Python :: 3") for c in meta["classifiers"])
    assert {"reinforcement-learning", "pettingzoo", "gymnasium"} <= set(meta["keywords"])
    assert "gymnasium.envs" not in meta.get("entry-points", {})  # Gymnasium 1.x never loads it (issue 10.7)
    setuptools_floor = next(r for r in project["build-system"]["requires"] if r.startswith("setuptools"))
    assert setuptools_floor == "setuptools>=77"  # the first setuptools that takes an SPDX license string
    dependencies = set(meta["dependencies"])
    assert {"pettingzoo>=1.26", "gymnasium>=1.0,<2", "numpy>=1.24"} <= dependencies


# ---------------------------------------------------------------------------------------------- issue 9.8
def test_no_public_function_hides_a_submodule() -> None:
    """Issue 9.8: ``cnet_env.env`` was both a function and (hidden) the module ``cnet_env/env.py``."""
    submodules = {info.name for info in pkgutil.iter_modules(cnet_env.__path__)}
    assert "envs" in submodules and "env" not in submodules  # the faces live in cnet_env/envs/
    public = {name: getattr(cnet_env, name) for name in dir(cnet_env) if not name.startswith("_")}
    clashes = sorted(name for name, value in public.items() if callable(value) and name in submodules)
    assert not clashes, f"public callables named like submodules: {clashes}"
    module = importlib.import_module("cnet_env.envs.pettingzoo_env")
    assert module.ConsensusParallelEnv is cnet_env.ConsensusParallelEnv


def test_env_and_raw_env_follow_pettingzoo_conventions() -> None:
    """``env()`` is the order-enforced AEC env; ``raw_env()`` the unwrapped AEC env (not the parallel env)."""
    raw = cnet_env.raw_env(n_agents=2)
    assert type(raw) is parallel_to_aec_wrapper and isinstance(raw, pettingzoo.AECEnv)
    assert isinstance(raw.env, cnet_env.ConsensusParallelEnv) and raw.env.config.n_agents == 2
    wrapped = cnet_env.env(n_agents=2)
    assert type(wrapped) is OrderEnforcingWrapper and type(wrapped.env) is parallel_to_aec_wrapper
    with pytest.raises(AttributeError, match="cannot be accessed before reset"):
        wrapped.agent_selection  # noqa: B018 (the order enforcement is there)
    raw.reset(seed=0)
    raw.step(1)
    assert raw.agent_selection == "agent_1"
