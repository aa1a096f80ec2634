"""Rendering: the three modes produce what they promise, and rendering never changes the trajectory."""

from __future__ import annotations

from typing import Any

import gymnasium
import numpy as np
import pytest

import cnet_env
from cnet_env import ENV_ID, MAC_NAMES

CONFIG: dict[str, Any] = {"n_agents": 3, "tau": 0.03, "dt": 0.01}


def requests(k: int, n_agents: int) -> np.ndarray:
    """A fixed request pattern with sends, collisions (on ALOHA) and refusals (on TDMA)."""
    return np.array([(k + i) % (4 + i) == 0 for i in range(n_agents)])


def run_parallel(mac: str, render_mode: str | None, n_steps: int, render_every: int = 1) -> tuple[list, list]:
    env = cnet_env.parallel_env(mac=mac, render_mode=render_mode, max_cycles=n_steps, **CONFIG)
    obs, _ = env.reset(seed=3)
    rewards, frames = [], []
    for k in range(n_steps):
        obs, reward, _, _, infos = env.step(dict(zip(env.possible_agents, requests(k, 3).astype(int), strict=True)))
        rewards.append((reward["agent_0"], infos["agent_0"], {a: o.copy() for a, o in obs.items()}))
        if render_mode is not None and (k + 1) % render_every == 0:
            frames.append(env.render())
    env.close()
    return rewards, frames


def distinct_colours(image: np.ndarray) -> int:
    return len(np.unique(image.reshape(-1, 3), axis=0))


@pytest.mark.parametrize("mac", ["aloha", "tdma"])
def test_rgb_array_frames(mac: str) -> None:
    rewards, frames = run_parallel(mac, "rgb_array", n_steps=60, render_every=30)
    assert sum(info["starts"] for _, info, _ in rewards) > 0
    for frame in frames:
        assert isinstance(frame, np.ndarray) and frame.dtype == np.uint8
        assert frame.ndim == 3 and frame.shape[2] == 3 and frame.shape[0] > 50 and frame.shape[1] > 50
        # not blank: background, axes, text, three trajectories and the send/deliver/lose markers
        assert distinct_colours(frame) >= 8
    assert not np.array_equal(frames[0], frames[1])  # the picture follows the episode


def test_rgb_array_at_reset_is_an_image() -> None:
    env = cnet_env.parallel_env(render_mode="rgb_array")
    env.reset(seed=0)
    frame = env.render()
    assert frame.dtype == np.uint8 and frame.ndim == 3 and frame.shape[2] == 3


@pytest.mark.parametrize("mac", MAC_NAMES)
def test_ansi_returns_a_line_per_step(mac: str) -> None:
    _, lines = run_parallel(mac, "ansi", n_steps=25)
    assert len(lines) == 25
    for line in lines:
        assert isinstance(line, str) and line and "\n" not in line
    assert len(set(lines)) == 25  # each step has its own line


def test_ansi_symbols() -> None:
    """The documented per-agent symbols (render.ansi_line): S started, R refused (TDMA), x lost, + arrived."""
    env = cnet_env.parallel_env(mac="tdma", render_mode="ansi", n_agents=3, tau=0.02, dt=0.01, slot=0.02)
    env.reset(seed=0)
    env.step({"agent_0": 1, "agent_1": 1, "agent_2": 0})  # step 0: agent_0 owns the slot, agent_1 is refused
    assert "[SR.]" in env.render()
    env.step(dict.fromkeys(env.agents, 0))  # agent_0's packet arrives at the end of step 1
    assert "[+..]" in env.render()
    lossy = cnet_env.parallel_env(mac="aloha", render_mode="ansi", n_agents=2, tau=0.01, dt=0.01)
    lossy.reset(seed=0)
    lossy.step({"agent_0": 1, "agent_1": 1})  # τ = 1 step: both start, collide and are due at once
    assert "[xx]" in lossy.render()


def test_human_prints(capsys: pytest.CaptureFixture[str]) -> None:
    env = cnet_env.parallel_env(mac="aloha", render_mode="human", max_cycles=5, **CONFIG)
    env.reset(seed=0)
    capsys.readouterr()
    for _ in range(5):
        env.step(dict.fromkeys(env.agents, 1))
    printed_by_steps = capsys.readouterr().out.splitlines()
    assert len(printed_by_steps) == 5
    assert env.render() is None
    assert capsys.readouterr().out.strip()


def test_render_without_mode_warns_and_returns_none() -> None:
    env = cnet_env.parallel_env()
    env.reset(seed=0)
    with pytest.warns(UserWarning, match="render_mode"):
        assert env.render() is None


@pytest.mark.parametrize("mac", MAC_NAMES)
def test_rendering_does_not_change_the_trajectory(mac: str, capsys: pytest.CaptureFixture[str]) -> None:
    plain, _ = run_parallel(mac, None, n_steps=40)
    for mode, every in (("ansi", 1), ("human", 1), ("rgb_array", 40)):
        rendered, _ = run_parallel(mac, mode, n_steps=40, render_every=every)
        for (r0, i0, o0), (r1, i1, o1) in zip(plain, rendered, strict=True):
            assert r0 == r1 and i0 == i1
            for agent in o0:
                np.testing.assert_array_equal(o0[agent], o1[agent])
    capsys.readouterr()


@pytest.mark.parametrize("mode", ["ansi", "rgb_array", "human"])
def test_gym_render(mode: str, capsys: pytest.CaptureFixture[str]) -> None:
    actions = [requests(k, 3).astype(np.int8) for k in range(30)]
    plain = gymnasium.make(ENV_ID, mac="aloha", **CONFIG)
    rendered = gymnasium.make(ENV_ID, mac="aloha", render_mode=mode, **CONFIG)
    plain.reset(seed=1)
    rendered.reset(seed=1)
    for k, action in enumerate(actions):
        obs0, r0, *_ = plain.step(action)
        obs1, r1, *_ = rendered.step(action)
        assert r0 == r1
        np.testing.assert_array_equal(obs0, obs1)
        if mode != "rgb_array" or k == len(actions) - 1:
            out = rendered.render()
    if mode == "ansi":
        assert isinstance(out, str) and out
    elif mode == "rgb_array":
        assert out.dtype == np.uint8 and out.ndim == 3 and out.shape[2] == 3 and distinct_colours(out) >= 8
    else:
        assert out is None and capsys.readouterr().out.strip()
