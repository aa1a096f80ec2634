"""The medium the topology builds for a channel (cnet_env.sim.topology.Medium), and the channel's parameter block.

* the shared medium applies the loss rule a channel declares (``loss_model``), the per-receiver medium its
  ``reception_loss``, with no loss code in the channel: a channel that only declares a rule gets it;
* busy sensing is the medium's: one bit per copy where a packet has one fate, one per agent on a general graph;
* nothing outside ``sim/topology.py`` and ``sim/graphs.py`` asks which graph it is on, and the configuration
  carries its resolved channel class and parameter block (``config.channel``, ``config.params``).
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

from cnet_env.sim.channels import (
    CHANNELS,
    BackoffParams,
    IdealChannel,
    LossParams,
    ScheduleParams,
    register_channel,
    unregister_channel,
)
from cnet_env.sim.config import ConsensusConfig
from cnet_env.sim.core import ConsensusCore
from cnet_env.sim.graphs import family_edges
from cnet_env.sim.topology import CompleteGraph, GraphTopology, ReceiverMedium, SharedMedium, Starts

ROOT = Path(__file__).resolve().parents[2]


def _starts(topology: CompleteGraph | GraphTopology, rows: list[list[bool]]) -> tuple[Starts, np.ndarray]:
    started = np.array(rows, dtype=bool)
    return topology.expand_starts(started), started.sum(axis=1).astype(np.int64)


@pytest.mark.parametrize("rule, lost_first, lost_second, spoiled", [
    ("none", None, None, None),
    # one start per copy at step 0; at step 1 copy 0 starts again while the first packet flies
    ("overlap", [[False, False], [False, False]], [[True, False], [False, False]], [True, False]),
    ("same_step", [[False, False], [False, False]], [[False, False], [False, False]], None),
])
def test_the_shared_medium_applies_the_declared_rule(rule: str, lost_first: list[list[bool]] | None,
                                                     lost_second: list[list[bool]] | None,
                                                     spoiled: list[bool] | None) -> None:
    """Pure ALOHA's overlap loses the late start and spoils the packet in flight; the same-step rule loses only
    starts of one step; ``none`` loses nothing. Busy is one bit per copy, free again τ after the last start."""
    topology = CompleteGraph(2)
    medium = topology.medium(rule, "none", None, tau_steps=3)
    assert isinstance(medium, SharedMedium)
    medium.reset(2)
    starts0, n0 = _starts(topology, [[True, False], [False, True]])
    lost, collided = medium.lose(starts0, n0, 0, None)
    assert collided is None
    assert (lost is None and lost_first is None) or np.array_equal(lost, lost_first)
    np.testing.assert_array_equal(medium.busy(), [[True], [True]])
    starts1, n1 = _starts(topology, [[True, False], [False, False]])
    lost, _ = medium.lose(starts1, n1, 1, None)
    assert (lost is None and lost_second is None) or np.array_equal(lost, lost_second)
    np.testing.assert_array_equal(medium.free_wait(1), [[3], [2]])  # copy 0 started again at step 1
    released = medium.release(0, starts0, n0)
    assert (released is None and spoiled is None) or np.array_equal(released, spoiled)
    np.testing.assert_array_equal(medium.in_flight, [1, 0])
    np.testing.assert_array_equal(medium.busy(), [[True], [False]])


def test_two_starts_in_one_step_collide_under_every_collision_rule() -> None:
    topology = CompleteGraph(3)
    for rule in ("overlap", "same_slot", "same_step"):
        medium = topology.medium(rule, "none", None, tau_steps=2)
        medium.reset(1)
        starts, n = _starts(topology, [[True, True, False]])
        lost, _ = medium.lose(starts, n, 0, None)
        np.testing.assert_array_equal(lost, [[True, True, False]], err_msg=rule)


def test_independent_coins_are_per_packet_or_per_reception() -> None:
    """The ``independent`` rule reads the channel's uniforms: one per sender on the shared medium, one per arc
    (sender → receiver) on a general graph, each below ``loss_prob`` losing its packet or reception."""
    complete = CompleteGraph(3)
    shared = complete.medium("independent", "independent", 0.5, tau_steps=1)
    shared.reset(1)
    starts, n = _starts(complete, [[True, True, True]])
    lost, _ = shared.lose(starts, n, 0, np.array([[0.1, 0.9, 0.5]]))
    np.testing.assert_array_equal(lost, [[True, False, False]])
    line = GraphTopology(3, family_edges("line", 3))  # arcs 0→1, 1→0, 1→2, 2→1
    per_receiver = line.medium("independent", "independent", 0.5, tau_steps=1)
    assert isinstance(per_receiver, ReceiverMedium)
    per_receiver.reset(1)
    starts, n = _starts(line, [[False, True, False]])  # agent 1 reaches 0 and 2: arcs 1 and 2
    lost, collided = per_receiver.lose(starts, n, 0, np.array([[0.0, 0.2, 0.7, 0.0]]))
    np.testing.assert_array_equal(lost, [True, False])
    assert collided is None
    with pytest.raises(ValueError, match="'independent' must give its independent_loss_prob"):
        complete.medium("independent", "none", None, tau_steps=1)


def test_the_receiver_medium_senses_locally_and_finds_hidden_terminals() -> None:
    """On a line 0–1–2, agents 0 and 2 do not hear each other: both may start, and agent 1 misses both
    receptions (interference); busy is per agent, the sender's and its neighbours'."""
    line = GraphTopology(3, family_edges("line", 3))
    medium = line.medium("overlap", "interference", None, tau_steps=2)
    medium.reset(1)
    starts, n = _starts(line, [[True, False, False]])
    medium.lose(starts, n, 0, None)
    np.testing.assert_array_equal(medium.busy(), [[True, True, False]])  # agent 2 hears nothing
    np.testing.assert_array_equal(medium.free_wait(1), [[1, 1, 0]])
    hidden, n2 = _starts(line, [[False, False, True]])
    lost, collided = medium.lose(hidden, n2, 1, None)
    np.testing.assert_array_equal(lost, [True])  # 2 → 1 collides with 0's packet at 1
    np.testing.assert_array_equal(medium.release(0, starts, n), [True])  # and spoils 0 → 1


def test_a_channel_that_only_declares_a_rule_gets_it() -> None:
    """A channel with the ideal admission and ``loss_model = "same_step"`` loses exactly the packets of the steps
    in which two or more start: the medium applies the declaration, the channel has no loss code."""

    class SameStep(IdealChannel):
        name = "test_same_step"
        loss_model = "same_step"
        collides = True
        event_form = False

    register_channel(SameStep)
    try:
        core = ConsensusCore(ConsensusConfig(n_agents=3, mac="test_same_step", tau=0.02, dt=0.01), n_copies=1)
        core.reset(seed=0)
        core.step(np.array([[1, 1, 0]]))
        result = core.step(np.array([[0, 0, 0]]))
        assert int(result.losses[0]) == 2 and int(result.collisions[0]) == 2
        core.step(np.array([[0, 0, 1]]))
        result = core.step(np.array([[0, 0, 0]]))
        assert int(result.deliveries[0]) == 1 and int(result.losses[0]) == 0
    finally:
        unregister_channel("test_same_step")


def test_the_config_carries_its_channel_and_its_parameter_block() -> None:
    """``config.channel`` is the registered class; ``config.params`` its block, built from the top-level keywords
    it shares (the package's channels have no others), equal and hashable with the config."""
    assert ConsensusConfig(mac="csma").channel is CHANNELS["csma"]
    assert ConsensusConfig(mac="bernoulli", loss_prob=0.3).params == LossParams(loss_prob=0.3)
    assert ConsensusConfig(mac="csma", backoff=0.05).params == BackoffParams(backoff=0.05)
    assert ConsensusConfig(mac="tdma", tau=0.1, slot=0.2).params == ScheduleParams(slot=0.2, tdma_reuse=False)
    assert ConsensusConfig(mac="tdma", tau=0.1).params.slot == 0.1  # resolved: None is τ
    assert hash(ConsensusConfig(mac="tdma")) == hash(ConsensusConfig(mac="tdma"))
    with pytest.raises(ValueError, match=r"mac_params holds \['loss_prob'\], which mac='bernoulli' does not take"):
        ConsensusConfig(mac="bernoulli", mac_params={"loss_prob": 0.2})  # a keyword of the configuration


@pytest.mark.parametrize("block, name, value, error, message", [
    (LossParams, "loss_prob", 1.5, ValueError, r"loss_prob must be in \[0, 1\), got 1.5"),
    (BackoffParams, "backoff", "0.1", TypeError, r"backoff must be a real number or None, got str '0.1'"),
    (ScheduleParams, "slot", True, TypeError, r"slot must be a real number or None, got bool True"),
    (ScheduleParams, "tdma_reuse", 1, TypeError, r"tdma_reuse must be a bool, got int 1"),
])
def test_each_shared_keyword_is_checked_by_the_block_that_declares_it(
        block: type, name: str, value: object, error: type[Exception], message: str) -> None:
    """The block refuses its own parameter out of range, and the configuration refuses it through that block with
    the same words on every channel (``loss_prob`` on ``aloha`` too), as it did when it held the checks."""
    with pytest.raises(error, match=message):
        block(**{name: value})
    for mac in ("aloha", "tdma"):
        with pytest.raises(error, match=message):
            ConsensusConfig(mac=mac, **{name: value})
    assert ScheduleParams(slot=1, tdma_reuse=np.bool_(True)) == ScheduleParams(slot=1.0, tdma_reuse=True)


PATTERN = re.compile(r"graph is None|graph is not None|isinstance\([^)]*GraphTopology|shared_medium|complete_graph"
                     r"|isinstance\(starts, GraphStarts\)")


def test_nothing_outside_the_topology_asks_which_graph_it_is_on() -> None:
    """The must-show grep of issue 29 over the four package folders: only sim/topology.py and sim/graphs.py."""
    allowed = {ROOT / "cnet_env" / "sim" / "topology.py", ROOT / "cnet_env" / "sim" / "graphs.py"}
    found = [f"{path.relative_to(ROOT)}:{number}" for folder in ("cnet_env", "baselines", "training", "benchmarks")
             for path in sorted((ROOT / folder).rglob("*.py")) if path not in allowed
             for number, line in enumerate(path.read_text().splitlines(), 1) if PATTERN.search(line)]
    assert not found, found
    resolved_again = [str(path.relative_to(ROOT)) for folder in ("cnet_env", "baselines", "training", "benchmarks")
                      for path in sorted((ROOT / folder).rglob("*.py"))
                      if re.search(r"channel_class\([\w.]*config\.mac\)", path.read_text())]
    assert not resolved_again, resolved_again  # the configuration carries its class: config.channel


def test_a_channel_block_of_its_own_travels_in_mac_params() -> None:
    """A registered channel's own parameter comes in through ``mac_params``, is checked by its block, compares
    and hashes with the config, and is kept by ``config_kwargs`` (where a built-in channel's None is left out)."""
    from dataclasses import dataclass

    from cnet_env.experiments.cli import config_kwargs
    from cnet_env.sim.channels import ChannelParams

    @dataclass(frozen=True)
    class Width(ChannelParams):
        width: int = 2

        def __post_init__(self) -> None:
            if not isinstance(self.width, int) or self.width < 1:
                raise ValueError(f"width must be an integer >= 1, got {self.width!r}")

    class Wide(IdealChannel):
        name = "test_wide"
        Params = Width

    register_channel(Wide)
    try:
        config = ConsensusConfig(mac="test_wide", mac_params={"width": 3})
        assert config.params == Width(3) and config.channel is Wide
        assert config != ConsensusConfig(mac="test_wide")
        assert hash(config) == hash(ConsensusConfig(mac="test_wide", mac_params={"width": 3}))
        assert config_kwargs(config)["mac_params"] == {"width": 3}
        assert ConsensusConfig(**config_kwargs(config)) == config
        assert "mac_params" not in config_kwargs(ConsensusConfig(mac="test_wide"))
        with pytest.raises(ValueError, match="width must be an integer >= 1, got 0"):
            ConsensusConfig(mac="test_wide", mac_params={"width": 0})
    finally:
        unregister_channel("test_wide")
