"""Write ``trajectories.npz``: reference trajectories of every channel that existed before the architecture rework.

Run once, from the commit whose behaviour is pinned (``python tests/sim/golden/make_golden.py``); the test
``tests/sim/test_golden.py`` replays the same seeds and actions on the current code and demands the same
observations, costs, rewards, counters, per-agent masks, estimator records and PettingZoo infos: discrete arrays
exactly, floating-point arrays to a few ulps (a float's last bits depend on the CPU's BLAS kernels).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

import cnet_env
from cnet_env import ConsensusConfig, ConsensusCore

OUT = Path(__file__).with_name("trajectories.npz")
N_STEPS = 400
# τ = 3 steps, a slot of 5: collisions, deferrals, refusals and overlapping packets all happen
CHANNELS = {
    "tdma": {"mac": "tdma", "tau": 0.03, "dt": 0.01, "slot": 0.05},
    "aloha": {"mac": "aloha", "tau": 0.03, "dt": 0.01},
    "slotted_aloha": {"mac": "slotted_aloha", "tau": 0.03, "dt": 0.01},
    "bernoulli": {"mac": "bernoulli", "tau": 0.03, "dt": 0.01, "loss_prob": 0.4},
    "ideal": {"mac": "ideal", "tau": 0.03, "dt": 0.01},
}
CORE_FIELDS = ("cost", "reward", "attempts", "starts", "refusals", "deliveries", "losses", "collisions",
               "started", "refused", "delivered", "lost")
RECORD_FIELDS = ("cost_symmetrized", "start_gap", "start_piece", "start_backlog", "start_losses")
INFO_KEYS = ("cost", "attempts", "starts", "deliveries", "losses", "collisions", "refusals",
             "started", "refused", "delivered", "lost")
N_COPIES, N_AGENTS = 5, 4


def core_actions(mac: str) -> np.ndarray:
    return np.random.default_rng(7).random((N_STEPS, N_COPIES, N_AGENTS)) < 0.15


def env_actions() -> np.ndarray:
    return np.random.default_rng(11).random((N_STEPS, 3)) < 0.2


def core_run(mac: str, symmetrized: bool) -> dict[str, np.ndarray]:
    core = ConsensusCore(ConsensusConfig(n_agents=N_AGENTS, comm_cost=0.3, **CHANNELS[mac]), N_COPIES,
                         symmetrized=symmetrized)
    out: dict[str, list] = {"obs": [core.reset(seed=123)], "state": [core.state()]}
    for actions in core_actions(mac):
        result = core.step(actions)
        out["obs"].append(core.observe())
        out["state"].append(core.state())
        for name in CORE_FIELDS:
            out.setdefault(name, []).append(np.array(getattr(result, name)))
        if symmetrized:
            for name in RECORD_FIELDS:
                out.setdefault(name, []).append(np.array(getattr(result, name)))
            out.setdefault("backlog", []).append(core.backlog.copy())
    return {key: np.stack(values) for key, values in out.items()}


def env_run(mac: str) -> dict[str, np.ndarray]:
    env = cnet_env.parallel_env(n_agents=3, max_cycles=N_STEPS, **CHANNELS[mac])
    obs, _ = env.reset(seed=5)
    rows = {"obs": [np.stack([obs[a] for a in env.possible_agents])], "reward": []}
    for actions in env_actions():
        obs, rewards, _, _, infos = env.step({a: int(v) for a, v in zip(env.possible_agents, actions)})
        rows["obs"].append(np.stack([obs[a] for a in env.possible_agents]))
        rows["reward"].append(rewards["agent_0"])
        for key in INFO_KEYS:
            rows.setdefault(f"info_{key}", []).append([infos[a][key] for a in env.possible_agents])
    return {key: np.array(values) for key, values in rows.items()}


def main() -> None:
    arrays = {}
    for mac in CHANNELS:
        for key, value in core_run(mac, symmetrized=False).items():
            arrays[f"{mac}/core/{key}"] = value
        for key, value in core_run(mac, symmetrized=True).items():
            if key in RECORD_FIELDS + ("backlog",):  # the physics is the same as the plain run's
                arrays[f"{mac}/sym/{key}"] = value
        for key, value in env_run(mac).items():
            arrays[f"{mac}/env/{key}"] = value
    np.savez_compressed(OUT, **arrays)
    print(f"wrote {OUT} ({OUT.stat().st_size} bytes, {len(arrays)} arrays)")


if __name__ == "__main__":
    main()
