"""docs/extending.md's "adding a channel" example is real code that works.

The page's first Python block (a channel class and the registry line) is executed in the namespace of
``cnet_env.channels``; the registry and the list of channel names are then patched the way the edit would change
them, and the new channel runs through PettingZoo's API test and a seeded episode. So the page cannot drift from
the interface it documents.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

import cnet_env
from cnet_env import channels, config

PAGE = Path(__file__).resolve().parents[1] / "docs" / "extending.md"


def example_channel() -> type:
    block = re.search(r"```python\n(.*?)```", PAGE.read_text(), re.S)
    assert block is not None, "docs/extending.md lost its example"
    namespace = dict(vars(channels))
    exec(compile(block.group(1), str(PAGE), "exec"), namespace)  # noqa: S102 (our own documentation)
    registry = namespace["CHANNELS"]
    assert list(registry)[: len(channels.CHANNELS)] == list(channels.CHANNELS)  # the old ones, in order
    (new,) = [cls for name, cls in registry.items() if name not in channels.CHANNELS]
    return new


def test_the_documented_channel_plugs_in(monkeypatch: pytest.MonkeyPatch) -> None:
    from pettingzoo.test import parallel_api_test

    cls = example_channel()
    monkeypatch.setitem(channels.CHANNELS, cls.name, cls)
    monkeypatch.setattr(config, "MAC_NAMES", tuple(channels.CHANNELS))
    env = cnet_env.parallel_env(mac=cls.name, n_agents=3, tau=0.03, dt=0.01, max_cycles=300)
    parallel_api_test(env, num_cycles=300)
    env = cnet_env.parallel_env(mac=cls.name, n_agents=3, tau=0.03, dt=0.01, max_cycles=300)
    env.reset(seed=1)
    rng = np.random.default_rng(0)
    totals = dict.fromkeys(("attempts", "starts", "refusals"), 0)
    while env.agents:
        _, _, _, _, infos = env.step({a: int(rng.random() < 0.3) for a in env.agents})
        for key in totals:
            totals[key] += infos["agent_0"][key]
    # half the requests are dropped, as the example's admit() says
    assert totals["starts"] + totals["refusals"] == totals["attempts"] > 100
    assert 0.35 < totals["starts"] / totals["attempts"] < 0.65
