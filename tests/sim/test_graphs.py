"""General communication graphs: validation, the per-receiver model, and hand-built scenarios with exact outcomes.

The scenarios drive :class:`ConsensusCore` with ``dt = 1`` and ``τ = 3`` steps so that step numbers read as times:
a request at step k starts at k and its receptions come due at the end of step k + 2 (time k + 3). They check
what docs/model.md promises on a graph: a broadcast reaches each neighbour separately; interference is per
receiver (half duplex and hidden terminals); the side channel, the busy bit and the arrival time are local; a
reception mixes the sender's stale state into the receiver's; the sender does not move; the spatial-reuse TDMA
schedule never collides; Bernoulli loss is per reception.
"""

from __future__ import annotations

import pickle

import numpy as np
import pytest
from conftest import CHANNEL_CONFIGS, per_copy_counts

from cnet_env import MAC_NAMES, ConsensusConfig, ConsensusCore
from cnet_env.evaluation import choose_estimator
from cnet_env.policies import EventTriggered, TimeTriggered
from cnet_env.sim.core import OBS_BUSY, OBS_CAN_START, OBS_E, OBS_TIME_SINCE_ARRIVAL, OBS_TIME_SINCE_START
from cnet_env.sim.graphs import distance2_coloring, family_edges
from cnet_env.sim.topology import GraphTopology

nx = pytest.importorskip("networkx")

LINE4 = [[0, 1, 0, 0], [1, 0, 1, 0], [0, 1, 0, 1], [0, 0, 1, 0]]


def make_core(n_copies: int = 1, **config) -> ConsensusCore:
    defaults = {"n_agents": 4, "graph": "line", "tau": 3.0, "dt": 1.0}
    return ConsensusCore(ConsensusConfig(**{**defaults, **config}), n_copies=n_copies)


def drive(core: ConsensusCore, schedule: dict[int, list[int]], n_steps: int, seed: int = 0) -> dict[str, list]:
    """Reset and step ``core``; ``schedule[k]`` lists the agents requesting at step k (every copy alike)."""
    trace: dict[str, list] = {"results": [], "x_before": [], "x_after": [], "inc": [], "obs": [core.reset(seed=seed)]}
    for k in range(n_steps):
        actions = np.zeros((core.n_copies, core.n_agents), dtype=bool)
        actions[:, schedule.get(k, [])] = True
        trace["x_before"].append(core.x.copy())
        trace["results"].append(core.step(actions))
        trace["inc"].append(core.last_increment.copy())
        trace["x_after"].append(core.x.copy())
        trace["obs"].append(core.observe())
    return trace


def per_step(trace: dict[str, list], name: str) -> list[int]:
    return [int(getattr(r, name)[0]) for r in trace["results"]]


def events(n_steps: int, at: dict[int, int]) -> list[int]:
    return [at.get(k, 0) for k in range(n_steps)]


# ============================================================================================= configuration
def test_named_families_have_the_expected_edges() -> None:
    assert ConsensusConfig(n_agents=5, graph="ring").graph_edges == ((0, 1), (0, 4), (1, 2), (2, 3), (3, 4))
    assert ConsensusConfig(n_agents=4, graph="line").graph_edges == ((0, 1), (1, 2), (2, 3))
    assert ConsensusConfig(n_agents=4, graph="star").graph_edges == ((0, 1), (0, 2), (0, 3))
    grid = ConsensusConfig(n_agents=6, graph="grid", graph_shape=(2, 3))
    assert grid.graph_edges == ((0, 1), (0, 3), (1, 2), (1, 4), (2, 5), (3, 4), (4, 5))
    assert len(ConsensusConfig(n_agents=16, graph="grid").graph_edges) == 24  # 4×4 by default
    geometric = ConsensusConfig(n_agents=16, graph="random_geometric", radius=0.45, graph_seed=3)
    assert geometric.graph_edges == ConsensusConfig(n_agents=16, graph="random_geometric", radius=0.45,
                                                    graph_seed=3).graph_edges  # a function of its own seed
    assert geometric.graph_edges != ConsensusConfig(n_agents=16, graph="random_geometric", radius=0.45,
                                                    graph_seed=4).graph_edges


def test_explicit_forms_are_normalised_and_the_config_stays_hashable() -> None:
    by_matrix = ConsensusConfig(n_agents=4, graph=np.array(LINE4))
    by_list = ConsensusConfig(n_agents=4, graph=LINE4)
    by_networkx = ConsensusConfig(n_agents=4, graph=nx.path_graph(4))
    by_string = ConsensusConfig(n_agents=4, graph="edges:2-3, 1-0,1-2")
    assert by_matrix == by_list == by_networkx == by_string
    assert by_matrix.graph == "edges:0-1,1-2,2-3" and by_matrix.graph_edges == ((0, 1), (1, 2), (2, 3))
    assert hash(by_matrix) == hash(by_string)
    assert pickle.loads(pickle.dumps(by_matrix)) == by_matrix
    # every graph holding all pairs is the complete graph, whatever its form
    for graph in (np.ones((4, 4)) - np.eye(4), nx.complete_graph(4), "edges:0-1,0-2,0-3,1-2,1-3,2-3"):
        config = ConsensusConfig(n_agents=4, graph=graph)
        assert config.graph == "complete" and config.graph_edges is None and config == ConsensusConfig(n_agents=4)
    assert ConsensusConfig(n_agents=3, graph="ring").graph == "complete"


@pytest.mark.parametrize(
    ("kwargs", "error", "match"),
    [
        ({"graph": "torus"}, ValueError, "graph must be one of"),
        ({"graph": LINE4}, ValueError, "graph has 4 nodes but n_agents=3"),
        ({"n_agents": 4, "graph": [[0, 1, 0, 0], [0, 0, 1, 0], [0, 1, 0, 1], [0, 0, 1, 0]]}, ValueError,
         "not symmetric"),
        ({"n_agents": 2, "graph": [[1, 1], [1, 0]]}, ValueError, "self-loops"),
        ({"n_agents": 2, "graph": [[0, 2], [2, 0]]}, ValueError, "only 0 and 1"),
        ({"n_agents": 4, "graph": [[0, 1, 0, 0], [1, 0, 0, 0], [0, 0, 0, 1], [0, 0, 1, 0]]}, ValueError,
         "connected, got 2 components"),
        ({"n_agents": 4, "graph": "edges:0-1,2-3"}, ValueError, "connected"),
        ({"n_agents": 4, "graph": "edges:0-1,1-7"}, ValueError, "names node 7"),
        ({"n_agents": 4, "graph": "edges:0-1,1-1"}, ValueError, "self-loops"),
        ({"n_agents": 16, "graph": "random_geometric", "radius": 0.1}, ValueError, "use a larger radius"),
        ({"n_agents": 6, "graph": "grid", "graph_shape": (2, 2)}, ValueError, "rows·cols = n_agents=6"),
        ({"n_agents": 6, "graph": "ring", "graph_shape": (2, 3)}, ValueError, "graph_shape is used only"),
        ({"n_agents": 6, "graph": "ring", "radius": 0.3}, ValueError, "radius is used only"),
        ({"n_agents": 6, "graph": "random_geometric", "radius": -1.0}, ValueError, "radius must be > 0"),
        ({"graph_seed": -1}, ValueError, "graph_seed"),
        ({"graph": 3}, TypeError, "graph must be"),
        ({"mixing": 0.0}, ValueError, "mixing must be in"),
        ({"mixing": 1.5}, ValueError, "mixing must be in"),
        ({"cost_graph": "ring"}, ValueError, "cost_graph must be one of"),
        ({"tdma_reuse": "yes"}, TypeError, "tdma_reuse must be a bool"),
        ({"n_agents": 4, "graph": nx.DiGraph([(0, 1), (1, 2), (2, 3)])}, ValueError, "undirected"),
        ({"n_agents": 4, "graph": nx.relabel_nodes(nx.path_graph(4), {0: "a"})}, ValueError, "nodes must be"),
    ],
)
def test_invalid_graphs_are_refused_by_name(kwargs: dict, error: type, match: str) -> None:
    with pytest.raises(error, match=match):
        ConsensusConfig(**kwargs)


# ============================================================================================= complete graph
def _run(core: ConsensusCore, actions: np.ndarray, seed: int) -> dict[str, np.ndarray]:
    out: dict[str, list] = {"obs": [core.reset(seed=seed)], "x": []}
    for step_actions in actions:
        result = core.step(step_actions)
        out["obs"].append(core.observe())
        out["x"].append(core.x.copy())
        for name in ("cost", "reward", "starts", "deliveries", "losses", "collisions", "receptions",
                     "missed_receptions", "delivered", "lost", "refusals", "deferrals"):
            out.setdefault(name, []).append(np.array(getattr(result, name)))
    return {key: np.stack(value) for key, value in out.items()}


# the channel settings of the determinism tests: τ = 3 steps, so that every channel's events happen
CHANNELS = CHANNEL_CONFIGS


@pytest.mark.parametrize("mac", MAC_NAMES)
def test_complete_graph_as_explicit_adjacency_is_bit_identical_to_the_default(mac: str) -> None:
    n, r = 5, 3
    actions = np.random.default_rng(1).random((300, r, n)) < 0.15
    default = _run(ConsensusCore(ConsensusConfig(n_agents=n, **CHANNELS[mac]), r), actions, seed=4)
    for graph in (np.ones((n, n), dtype=int) - np.eye(n, dtype=int), nx.complete_graph(n)):
        explicit = _run(ConsensusCore(ConsensusConfig(n_agents=n, graph=graph, **CHANNELS[mac]), r), actions, seed=4)
        for key, value in default.items():
            np.testing.assert_array_equal(explicit[key], value, err_msg=key)
    assert default["starts"].sum() > 0


def _general_engine_core(config: ConsensusConfig, n_copies: int) -> ConsensusCore:
    """A core that runs the per-receiver engine (:class:`GraphTopology`) on the complete graph."""
    core = ConsensusCore(config, n_copies)
    core.topology = GraphTopology(config.n_agents, family_edges("complete", config.n_agents))
    core.channel = config.channel(config, core.topology)
    core.medium = core.channel.medium
    return core


@pytest.mark.parametrize("mac", ["aloha", "slotted_aloha", "csma", "tdma"])
def test_the_per_receiver_engine_on_the_complete_graph_is_the_paper_rule(mac: str) -> None:
    """Where packets never overlap in flight, the per-receiver rule on all pairs is the group reset: the same
    events and observations, the same states up to round-off (the fast path also rewrites the sender by its
    own noise, x_j(s) + w_j, which is x_j up to rounding). One observation differs by definition: the time since
    the agent last *received* a packet does not restart for the sender of the packet, whereas the group reset
    counts an arrival for everyone."""
    n, r = 5, 3
    config = ConsensusConfig(n_agents=n, **CHANNELS[mac])
    actions = np.random.default_rng(2).random((300, r, n)) < 0.15
    fast = _run(ConsensusCore(config, r), actions, seed=6)
    general = _run(_general_engine_core(config, r), actions, seed=6)
    fast["obs"][..., OBS_TIME_SINCE_ARRIVAL] = general["obs"][..., OBS_TIME_SINCE_ARRIVAL] = 0.0
    fast["collisions"] = fast["collisions"] * (n - 1)  # per packet there, per reception on a general graph
    for key in fast:
        if key in ("x", "obs", "cost", "reward"):
            np.testing.assert_allclose(general[key], fast[key], rtol=1e-9, atol=1e-9, err_msg=key)
        else:
            np.testing.assert_array_equal(general[key], fast[key], err_msg=key)
    assert fast["deliveries"].sum() > 10


# ============================================================================================= hidden terminals
def test_hidden_terminals_on_a_line() -> None:
    """Line 0–1–2–3 on pure ALOHA. 0 and 2 start together at W: 1 hears both and loses both, 3 hears only 2 and
    receives its packet. Later 0 and 3 start together at V: nobody hears both; both packets are received."""
    W, V, n = 4, 12, 20
    trace = drive(make_core(mac="aloha"), {W: [0, 2], V: [0, 3]}, n)
    assert per_step(trace, "starts") == events(n, {W: 2, V: 2})
    due, later = W + 2, V + 2
    assert per_step(trace, "receptions") == events(n, {due: 1, later: 2})
    assert per_step(trace, "missed_receptions") == events(n, {due: 2})
    assert per_step(trace, "collisions") == events(n, {due: 2})  # both misses are interference
    assert per_step(trace, "losses") == events(n, {due: 2})  # each packet missed by agent 1
    assert per_step(trace, "deliveries") == events(n, {later: 2})
    np.testing.assert_array_equal(trace["results"][due].lost[0], [1, 0, 1, 0])
    np.testing.assert_array_equal(trace["results"][later].delivered[0], [1, 0, 0, 1])
    # the states: at W+2 only 3 moves, to x_2(W) + its noise since W; 0, 1, 2 drift by their noise
    x_w = trace["x_before"][W]
    noise_3 = sum(trace["inc"][k][0, 3] for k in range(W, due + 1))
    after = trace["x_after"][due][0]
    assert after[3] == pytest.approx(x_w[0, 2] + noise_3, abs=1e-12)
    np.testing.assert_array_equal(after[:3], trace["x_before"][due][0, :3] + trace["inc"][due][0, :3])
    # at V+2: 1 takes x_0(V) + w_1, 2 takes x_3(V) + w_2; the senders 0 and 3 do not move
    x_v = trace["x_before"][V][0]
    after = trace["x_after"][later][0]
    noise = sum(trace["inc"][k][0] for k in range(V, later + 1))
    assert after[1] == pytest.approx(x_v[0] + noise[1], abs=1e-12)
    assert after[2] == pytest.approx(x_v[3] + noise[2], abs=1e-12)
    np.testing.assert_array_equal(after[[0, 3]], trace["x_before"][later][0, [0, 3]] + trace["inc"][later][0, [0, 3]])


def test_half_duplex_and_a_later_overlap() -> None:
    """Line 0–1–2–3 on pure ALOHA: 0 starts at W, 1 at W+1. 1 transmits while 0's packet arrives (half duplex),
    0 while 1's does: both miss; 2 hears only 1 and receives it. 3 hears neither start."""
    W, n = 4, 12
    trace = drive(make_core(mac="aloha"), {W: [0], W + 1: [1]}, n)
    assert per_step(trace, "receptions") == events(n, {W + 3: 1})
    assert per_step(trace, "missed_receptions") == events(n, {W + 2: 1, W + 3: 1})
    assert per_step(trace, "collisions") == per_step(trace, "missed_receptions")
    assert per_step(trace, "losses") == events(n, {W + 2: 1, W + 3: 1})
    after = trace["x_after"][W + 3][0]
    noise_2 = sum(trace["inc"][k][0, 2] for k in range(W + 1, W + 4))
    assert after[2] == pytest.approx(trace["x_before"][W + 1][0, 1] + noise_2, abs=1e-12)
    # 3 heard nothing: its e and its time since the last start run on from the episode start
    for k in range(n):
        obs = trace["obs"][k + 1][0]
        assert obs[3, OBS_TIME_SINCE_START] == k + 1
        heard = W if k + 1 <= W + 1 else W + 1
        if k + 1 > W:
            assert obs[0, OBS_TIME_SINCE_START] == k + 1 - heard
            assert obs[2, OBS_TIME_SINCE_START] == (k + 1 - (W + 1) if k + 1 > W + 1 else k + 1)


def test_the_side_channel_the_busy_bit_and_the_arrival_time_are_local() -> None:
    """Ring of 6, agent 0 sends at W: 0, 1 and 5 hear it (e restarts, busy for τ); 2, 3, 4 hear nothing."""
    W, n = 4, 10
    trace = drive(make_core(n_agents=6, graph="ring", mac="ideal"), {W: [0]}, n)
    hearers, others = [0, 1, 5], [2, 3, 4]
    obs_start = trace["obs"][W + 1][0]  # after the start step
    np.testing.assert_array_equal(obs_start[hearers, OBS_TIME_SINCE_START], 1.0)
    np.testing.assert_array_equal(obs_start[others, OBS_TIME_SINCE_START], W + 1)
    e_after = trace["inc"][W][0]  # e restarted at W, then the step's noise
    np.testing.assert_allclose(obs_start[hearers, OBS_E], e_after[hearers].astype(np.float32))
    assert not np.allclose(obs_start[others, OBS_E], e_after[others].astype(np.float32))
    for k in range(W + 1, W + 4):  # busy on [W, W + 3) for the hearers only
        busy = trace["obs"][k][0, :, OBS_BUSY]
        np.testing.assert_array_equal(busy, [k < W + 3 and i in hearers for i in range(6)])
    obs_arrival = trace["obs"][W + 3][0]
    np.testing.assert_array_equal(obs_arrival[[1, 5], OBS_TIME_SINCE_ARRIVAL], 0.0)
    np.testing.assert_array_equal(obs_arrival[[0, 2, 3, 4], OBS_TIME_SINCE_ARRIVAL], W + 3)
    assert per_step(trace, "receptions") == events(n, {W + 2: 2})
    assert per_step(trace, "deliveries") == events(n, {W + 2: 1})


def test_csma_sensing_is_local_so_hidden_terminals_collide() -> None:
    """Line 0–1–2–3 on CSMA: 0 starts at W; 2 does not hear 0, senses idle and starts at W+1: agent 1 misses both
    packets; 1's own request at W+1 senses busy (it hears 0) and is deferred."""
    W, n = 4, 12
    trace = drive(make_core(mac="csma", backoff=1.0), {W: [0], W + 1: [1, 2]}, n)
    assert per_step(trace, "starts")[W:W + 2] == [1, 1]
    assert per_step(trace, "deferrals")[W + 1] == 1 and trace["results"][W + 1].started[0].tolist() == [0, 0, 1, 0]
    assert trace["obs"][W + 1][0, 1, OBS_CAN_START] == 0 and trace["obs"][W + 1][0, 2, OBS_CAN_START] == 1
    assert per_step(trace, "missed_receptions")[W + 2] == 1 and per_step(trace, "missed_receptions")[W + 3] == 1
    assert per_step(trace, "collisions")[W + 2:W + 4] == [1, 1]
    assert per_step(trace, "receptions")[W + 3] == 1  # 3 receives 2's packet


@pytest.mark.parametrize("mac", ["slotted_aloha", "ideal"])
def test_same_slot_rule_and_no_loss_channel(mac: str) -> None:
    """0 and 2 start in one slot on the line: slotted ALOHA loses both receptions at 1 (3 receives 2's); the
    ideal channel delivers all three, and 1 takes the mean of the two broadcast states plus its noise."""
    W, n = 3, 10  # slot start (τ = 3 steps)
    trace = drive(make_core(mac=mac), {W: [0, 2]}, n)
    due = W + 2
    if mac == "slotted_aloha":
        assert per_step(trace, "missed_receptions")[due] == 2 and per_step(trace, "receptions")[due] == 1
    else:
        assert per_step(trace, "missed_receptions")[due] == 0 and per_step(trace, "receptions")[due] == 3
        x_w = trace["x_before"][W][0]
        noise = sum(trace["inc"][k][0] for k in range(W, due + 1))
        after = trace["x_after"][due][0]
        assert after[1] == pytest.approx(0.5 * (x_w[0] + x_w[2]) + noise[1], abs=1e-12)
        assert after[3] == pytest.approx(x_w[2] + noise[3], abs=1e-12)
        # 0 and 2 are senders whose neighbours sent nothing: they drift by their noise only
        np.testing.assert_array_equal(after[[0, 2]], trace["x_before"][due][0, [0, 2]] + trace["inc"][due][0, [0, 2]])


@pytest.mark.parametrize("mixing", [1.0, 0.5, 0.2])
def test_reception_mixes_the_stale_state(mixing: float) -> None:
    """x_i ← (1 − γ)·x_i + γ·(x_j(s) + w_i) for each neighbour i of the sender j; the sender and non-neighbours
    drift by their noise only."""
    W, n = 4, 9
    trace = drive(make_core(n_agents=5, graph="star", mac="ideal", mixing=mixing), {W: [2]}, n)
    due = W + 2
    x_s = trace["x_before"][W][0]
    noise = sum(trace["inc"][k][0] for k in range(W, due + 1))
    before = trace["x_before"][due][0] + trace["inc"][due][0]  # what 0 would hold without the reception
    after = trace["x_after"][due][0]
    assert after[0] == pytest.approx((1 - mixing) * before[0] + mixing * (x_s[2] + noise[0]), abs=1e-12)
    np.testing.assert_array_equal(after[[1, 2, 3, 4]], before[[1, 2, 3, 4]])


def test_complete_graph_with_mixing_uses_the_per_receiver_rule() -> None:
    core = make_core(n_agents=4, graph="complete", mac="ideal", mixing=0.5)
    assert isinstance(core.topology, GraphTopology) and core.topology.name == "graph"
    trace = drive(core, {4: [1]}, 8)
    assert per_step(trace, "receptions")[6] == 3


# ============================================================================================= TDMA with reuse
GRAPHS = {
    "ring": {"n_agents": 16, "graph": "ring"},
    "grid": {"n_agents": 16, "graph": "grid"},
    "star": {"n_agents": 8, "graph": "star"},
    "random_geometric": {"n_agents": 16, "graph": "random_geometric", "radius": 0.4, "graph_seed": 2},
    "line": {"n_agents": 7, "graph": "line"},
}


@pytest.mark.parametrize("name", sorted(GRAPHS))
def test_distance2_coloring_is_valid(name: str) -> None:
    config = ConsensusConfig(**GRAPHS[name])
    colours = distance2_coloring(config.n_agents, config.graph_edges)
    graph = nx.Graph(config.graph_edges)
    lengths = dict(nx.all_pairs_shortest_path_length(graph, cutoff=2))
    for a in range(config.n_agents):
        for b, d in lengths[a].items():
            assert d == 0 or colours[a] != colours[b], (a, b)
    assert colours[0] == 0 and set(colours.tolist()) == set(range(colours.max() + 1))
    expected = {"ring": 4, "grid": 5, "star": 8, "line": 3}
    if name in expected:
        assert colours.max() + 1 == expected[name]


@pytest.mark.parametrize("name", sorted(GRAPHS))
def test_tdma_reuse_never_collides_and_its_frame_is_the_coloring(name: str) -> None:
    config = ConsensusConfig(mac="tdma", tdma_reuse=True, tau=2.0, dt=1.0, slot=3.0, **GRAPHS[name])
    colours = np.array(config.tdma_colors)
    n_colours = colours.max() + 1
    assert config.tdma_slots == n_colours
    core = ConsensusCore(config, n_copies=2)
    assert core.channel.schedule_period == 3 * n_colours
    assert core.obs_bounds()[1][6] == 3.0 * n_colours
    n_steps = 3 * n_colours * 4
    trace = drive(core, {k: list(range(config.n_agents)) for k in range(n_steps)}, n_steps)
    for k, result in enumerate(trace["results"]):
        owners = (colours == (k // 3) % n_colours) if k % 3 == 0 else np.zeros(config.n_agents, bool)
        np.testing.assert_array_equal(result.started[0], owners, err_msg=f"step {k}")
    assert sum(per_step(trace, "collisions")) == 0 and sum(per_step(trace, "missed_receptions")) == 0
    degree = np.bincount(np.array(config.graph_edges).ravel(), minlength=config.n_agents)
    assert sum(per_step(trace, "receptions")) == 4 * degree.sum()  # 4 frames, all due before the run ends
    starts = sum(per_step(trace, "starts"))
    assert starts == 4 * config.n_agents
    assert starts * config.tau / (n_steps * config.dt) == pytest.approx(config.load)


def test_tdma_reuse_with_a_distance1_coloring_would_collide() -> None:
    """The no-collision test above can fail: alternating colours on a ring (a proper but not distance-2
    colouring) make every receiver hear both neighbours in one slot."""
    config = ConsensusConfig(n_agents=8, graph="ring", mac="tdma", tdma_reuse=True, tau=2.0, dt=1.0, slot=2.0)
    core = ConsensusCore(config)
    core.channel.colors = np.arange(8) % 2
    core.channel.n_slots = 2
    core.channel.frame_steps = 4
    trace = drive(core, {k: list(range(8)) for k in range(8)}, 8)
    assert sum(per_step(trace, "collisions")) > 0


def test_tdma_round_robin_on_a_graph_is_the_default() -> None:
    config = ConsensusConfig(n_agents=6, graph="ring", mac="tdma", tau=1.0, dt=1.0)
    assert config.tdma_slots == 6 and config.tdma_colors is None and config.load == 1.0
    trace = drive(ConsensusCore(config), {k: list(range(6)) for k in range(12)}, 12)
    assert per_step(trace, "starts") == [1] * 12 and sum(per_step(trace, "collisions")) == 0


# ============================================================================================= Bernoulli
def test_bernoulli_loss_is_per_reception_and_independent() -> None:
    """Ring of 8, every agent sends every τ (no overlap matters on bernoulli): each reception is lost with p, the
    two receptions of one packet independently (both lost with p²), a packet missed by one or both with
    1 − (1 − p)²; all within 4.5 standard errors."""
    p, r, n_steps = 0.3, 40, 300
    config = ConsensusConfig(n_agents=8, graph="ring", mac="bernoulli", loss_prob=p, tau=1.0, dt=1.0)
    core = ConsensusCore(config, r)
    core.reset(seed=3)
    missed = total = packets = lost_packets = 0
    for _ in range(n_steps):
        result = core.step(np.ones((r, 8), dtype=bool))
        missed += int(result.missed_receptions.sum())
        total += int(result.receptions.sum() + result.missed_receptions.sum())
        packets += int(result.deliveries.sum() + result.losses.sum())
        lost_packets += int(result.losses.sum())
        assert (result.collisions == 0).all()
    rate, rate_se = missed / total, np.sqrt(p * (1 - p) / total)
    assert abs(rate - p) < 4.5 * rate_se
    q = 1 - (1 - p) ** 2
    assert abs(lost_packets / packets - q) < 4.5 * np.sqrt(q * (1 - q) / packets)
    # both receptions lost: missed = lost packets + both-lost packets
    both = missed - lost_packets
    assert abs(both / packets - p * p) < 4.5 * np.sqrt(p * p * (1 - p * p) / packets)


def test_copies_do_not_depend_on_each_other_on_a_graph() -> None:
    config = ConsensusConfig(n_agents=6, graph="ring", mac="bernoulli", loss_prob=0.4, tau=0.03, dt=0.01)
    actions = np.random.default_rng(5).random((200, 3, 6)) < 0.2
    wide = _run(ConsensusCore(config, 3), actions, seed=8)
    single = _run(ConsensusCore(config, 1), actions[:, :1], seed=8)
    np.testing.assert_array_equal(wide["x"][:, :1], single["x"])
    np.testing.assert_array_equal(wide["missed_receptions"][:, :1], single["missed_receptions"])


# ============================================================================================= cost and counters
def test_communication_cost_graph() -> None:
    config = ConsensusConfig(n_agents=6, graph="ring", cost_graph="communication", tau=0.1, dt=0.01)
    core = ConsensusCore(config, 2)
    topology = core.topology
    lap = topology.laplacian()
    np.testing.assert_array_equal(lap, 2 * np.eye(6) - np.roll(np.eye(6), 1, 0) - np.roll(np.eye(6), -1, 0))
    assert topology.cost_normalization(0.1) == pytest.approx(0.1 * 12)
    rng = np.random.default_rng(0)
    a, b = rng.normal(size=(2, 6)), rng.normal(size=(2, 6))
    quad = lambda v: np.einsum("ri,ij,rj->r", v, lap, v)  # noqa: E731
    expected = 0.01 / 3 * (quad(a) + np.einsum("ri,ij,rj->r", a, lap, b) + quad(b)) + 12 * 0.01**2 / 6
    np.testing.assert_allclose(topology.step_cost(a, b, 0.01), expected, rtol=1e-12)
    complete = ConsensusCore(ConsensusConfig(n_agents=6, graph="ring", tau=0.1, dt=0.01), 2).topology
    np.testing.assert_allclose(complete.step_cost(a, b, 0.01),
                               ConsensusCore(ConsensusConfig(n_agents=6), 2).topology.step_cost(a, b, 0.01))


@pytest.mark.parametrize("mac", MAC_NAMES)
def test_counters_add_up_on_a_graph(mac: str) -> None:
    config = ConsensusConfig(n_agents=9, graph="grid", **CHANNELS[mac])
    core = ConsensusCore(config, 4)
    degree = np.bincount(np.array(config.graph_edges).ravel(), minlength=9)
    run = _run(core, np.random.default_rng(3).random((400, 4, 9)) < 0.1, seed=1)
    due = run["receptions"] + run["missed_receptions"]
    assert (run["deliveries"] + run["losses"]).sum() > 0
    # every due packet has one reception per neighbour of its sender
    sent_due = run["delivered"] | run["lost"]
    np.testing.assert_array_equal(due, (sent_due * degree).sum(axis=2))
    assert (run["collisions"] <= run["missed_receptions"]).all()
    assert ((run["losses"] > 0) <= (run["missed_receptions"] > 0)).all()
    if mac in ("ideal", "tdma"):
        assert run["missed_receptions"].sum() == 0
    if mac == "bernoulli":
        assert run["collisions"].sum() == 0 and run["missed_receptions"].sum() > 0
    if mac in ("aloha", "slotted_aloha", "csma"):
        assert run["collisions"].sum() == run["missed_receptions"].sum() > 0


# ============================================================================================= policies, estimators
def test_estimators_are_complete_graph_only() -> None:
    policy = EventTriggered(1.0)
    assert choose_estimator(policy, ConsensusConfig(mac="ideal")) == "symmetrized+controls"
    for config in (ConsensusConfig(n_agents=6, graph="ring", mac="ideal"), ConsensusConfig(mac="ideal", mixing=0.5)):
        assert choose_estimator(policy, config) == "plain"
        assert choose_estimator(policy, config, "plain") == "plain"
        for reduced in ("symmetrized", "symmetrized+controls"):
            with pytest.raises(ValueError, match="complete graph"):
                choose_estimator(policy, config, reduced)


def test_event_trigger_tie_break_is_per_neighbourhood() -> None:
    """Same-step triggers: neighbours never both send; agents out of range may."""
    config = ConsensusConfig(n_agents=6, graph="ring", mac="aloha", tau=0.03, dt=0.01)
    policy = EventTriggered(0.5, bridge_correction=False)
    r = 200
    policy.reset(config, r, seed=1)
    obs = np.zeros((r, 6, 9), dtype=np.float32)
    obs[:, :, OBS_E] = 1.0  # everyone triggers
    send = policy.act(obs)
    adjacency = ConsensusCore(config).topology.adjacency
    assert not ((send.astype(int) @ adjacency.astype(int)) * send).any()  # no two neighbours
    assert (send.sum(axis=1) >= 2).all()  # a maximal independent set on a 6-ring has 2 or 3 agents
    assert len({tuple(row) for row in send.tolist()}) > 3  # a random order, not a fixed choice
    obs[:, [1, 2, 4, 5], OBS_E] = 0.0  # 0 and 3 are two hops apart... and out of range: both send
    np.testing.assert_array_equal(policy.act(obs), np.tile([1, 0, 0, 1, 0, 0], (r, 1)).astype(bool))


def _et_load_on_tdma(config: ConsensusConfig, one_sender: bool, n_copies: int = 16, steps: int = 2000,
                     warmup: int = 250) -> tuple[float, float]:
    """Load of EventTriggered(0.5) on ``config`` (seeded): the mean over copies and its standard error."""
    starts, _, _ = per_copy_counts(EventTriggered(0.5, one_sender_per_step=one_sender), config, n_copies, warmup,
                                   steps, seed=7)
    per_copy = starts * config.tau / (steps * config.dt)
    return float(per_copy.mean()), float(per_copy.std(ddof=1) / np.sqrt(n_copies))


@pytest.mark.parametrize("reuse", [True, False])
def test_tie_break_on_tdma_keeps_the_slot_owners(reuse: bool) -> None:
    """On TDMA the same-step tie-break weighs only the requests that can start (the slot owners): a refused
    request silences nobody, so it must not displace an owner. Before, the tie-break drew among every agent that
    fired, and on the 4×4 grid EventTriggered(0.5) sent at load 1.265 with it against 2.833 without on the reuse
    schedule (0.383 against 0.896 on round robin; this test's seeds, on the code before the fix). Now the loads agree
    within noise: |z| < 4 on the standard error between 16 seeded copies (they are in fact equal: owners of one slot
    never hear each other, so nothing is left to break and no draw is taken)."""
    config = ConsensusConfig(n_agents=16, graph="grid", graph_shape=(4, 4), mac="tdma", tdma_reuse=reuse, tau=1.0,
                             dt=0.2)
    with_tie_break, se_with = _et_load_on_tdma(config, True)
    without, se_without = _et_load_on_tdma(config, False)
    assert without > (2.5 if reuse else 0.8)  # most owners fire at their slot start
    z = (with_tie_break - without) / np.hypot(se_with, se_without)
    print(f"grid, {'reuse' if reuse else 'round robin'}: EventTriggered(0.5) at load {with_tie_break:.3f} ± "
          f"{se_with:.3f} with the tie-break, {without:.3f} ± {se_without:.3f} without (z = {z:+.2f})")
    assert abs(z) < 4, (with_tie_break, without, z)
    # the owner wins even where every agent fires: on round robin at a slot start the owner's neighbours fire too
    policy = EventTriggered(0.5, bridge_correction=False)
    policy.reset(config, 64, seed=1)
    obs = np.zeros((64, 16, 9), dtype=np.float32)
    obs[:, :, OBS_E] = 1.0
    owners = np.array(config.tdma_colors) == 0 if reuse else np.arange(16) == 0
    obs[:, :, OBS_CAN_START] = owners
    send = policy.act(obs).astype(bool)
    assert send[:, owners].all() and send[:, ~owners].all()  # the others are passed on, for the MAC to refuse


def test_time_triggered_follows_the_reuse_schedule() -> None:
    config = ConsensusConfig(n_agents=16, graph="grid", mac="tdma", tdma_reuse=True, tau=0.1, dt=0.1)
    policy = TimeTriggered()
    core = ConsensusCore(config, 2)
    obs = core.reset(seed=0)
    policy.reset(config, 2, seed=0)
    starts = 0
    for _ in range(50):
        result = core.step(policy.act(obs))
        obs = core.observe()
        starts += int(result.starts[0])
        assert result.refusals[0] == 0 and result.collisions[0] == 0
    assert starts == 16 * 10  # 10 frames of 5 slots, every agent once per frame


def test_carrier_sense_trigger_uses_the_local_busy_bit() -> None:
    """ET-CS on a grid over pure ALOHA: nobody starts while itself or a neighbour transmits; agents out of range
    do start while a transmission is in flight elsewhere (the busy bit is local)."""
    from cnet_env.policies import EventTriggeredCarrierSense

    config = ConsensusConfig(n_agents=16, graph="grid", mac="aloha", tau=0.05, dt=0.01)
    r = 8
    core = ConsensusCore(config, r)
    policy = EventTriggeredCarrierSense(0.25)
    obs = core.reset(seed=2)
    policy.reset(config, r, seed=3)
    starts_while_busy_elsewhere = 0
    for _ in range(1500):
        action = policy.act(obs)
        busy_here = obs[:, :, OBS_BUSY] > 0.5
        result = core.step(action)
        assert not (result.started & busy_here).any()
        starts_while_busy_elsewhere += int((result.started & busy_here.any(axis=1, keepdims=True)).sum())
        obs = core.observe()
    assert starts_while_busy_elsewhere > 0


@pytest.mark.parametrize("graph", ["ring", "grid"])
def test_baselines_evaluate_on_graphs(graph: str) -> None:
    """Every baseline runs through :func:`evaluate` on a graph, plainly averaged, with the load it should have."""
    from cnet_env.evaluation import evaluate
    from cnet_env.policies import EventTriggeredCarrierSense, RandomTrigger

    base = {"n_agents": 16, "graph": graph, "tau": 0.1, "dt": 0.02}
    cases = [
        (TimeTriggered(), ConsensusConfig(mac="tdma", **base)),
        (TimeTriggered(), ConsensusConfig(mac="tdma", tdma_reuse=True, **base)),
        (EventTriggered(0.6), ConsensusConfig(mac="aloha", **base)),
        (EventTriggeredCarrierSense(0.6), ConsensusConfig(mac="aloha", **base)),
        (EventTriggered(0.6), ConsensusConfig(mac="csma", **base)),
        (RandomTrigger(0.5), ConsensusConfig(mac="aloha", **base)),
    ]
    for policy, config in cases:
        result = evaluate(policy, config, grid=True, n_copies=8, max_steps=1500, warmup_steps=200,
                          target_rel_stderr=1.0, seed=0)
        assert result.estimator == "plain" and np.isfinite(result.normalized_cost) and result.normalized_cost > 0
        if config.mac == "tdma":
            assert result.load == pytest.approx(config.load, rel=0.02)


def test_copying_receptions_on_a_rotating_schedule_never_agree() -> None:
    """γ = 1 on the ring's reuse schedule: one frame maps five lineages onto each other in a cycle
    (baselines.topologies.lineages), so the disagreement grows without bound; round robin in index order, or
    γ = 0.5 on the same schedule, is stationary (docs/topologies.md)."""
    from baselines.topologies import frame_copy_map, lineages

    base = {"n_agents": 16, "graph": "ring", "mac": "tdma", "tau": 1.0, "dt": 1.0, "slot": 1.0}
    assert lineages(frame_copy_map(ConsensusConfig(tdma_reuse=True, **base))) == [5]
    assert lineages(frame_copy_map(ConsensusConfig(**base))) == [1]

    def window_costs(**extra) -> np.ndarray:
        config = ConsensusConfig(**base, **extra)
        core, policy = ConsensusCore(config, 8), TimeTriggered()
        obs = core.reset(seed=0)
        policy.reset(config, 8, seed=0)
        costs = []
        for _ in range(3000):
            costs.append(core.step(policy.act(obs)).cost.mean())
            obs = core.observe()
        return np.array(costs).reshape(3, 1000).mean(axis=1)

    growing = window_costs(tdma_reuse=True)
    assert growing[2] > 2 * growing[0]
    for extra in ({}, {"tdma_reuse": True, "mixing": 0.5}):
        steady = window_costs(**extra)
        assert steady[2] < 1.5 * steady[0]


def test_tt_is_compared_at_the_load_it_runs_at() -> None:
    """baselines.topologies reports TT at the load it is compared at: a slot of 6 steps runs at 0.833, not at the
    0.8 the generalist's comparison asked for. The slot of the load is used where it is whole (L = 0.5: 10 steps,
    exact); elsewhere the two whole-step slots that bracket it run and their costs are interpolated log-log (on a
    power law, exact to rounding); TT's load is its schedule's. The equal-load table puts each trigger beside TT
    interpolated at the trigger's own load."""
    from baselines.topologies import equal_load_table, log_log_at, tt_at_load

    curve = [(0.2, 50.0, 0.5), (0.5, 20.0, 0.2), (1.0, 10.0, 0.1)]  # cost = 10 / load, 1 % errors
    cost, stderr = log_log_at(curve, 0.8)
    assert cost == pytest.approx(12.5, rel=1e-14) and 0.0 < stderr < 0.125 * 1.0001
    assert log_log_at(curve, 0.5) == (20.0, 0.2) and log_log_at(curve, 1.2) is None
    seeds = np.random.SeedSequence(0).spawn(2)
    at = tt_at_load("grid", "tt_tdma", 0.8, 1.0 / (0.8 * 0.2), 2, 10, 60, seeds)
    assert at["load"] == 0.8 and at["tt_at_load"] == "interpolated log-log between slots 6 (0.833), 7 (0.714)"
    exact = tt_at_load("grid", "tt_tdma", 0.5, 1.0 / (0.5 * 0.2), 2, 10, 60, seeds)
    assert exact["tt_at_load"] == "exact, slot 10" and exact["load"] == pytest.approx(0.5, abs=0.02)
    rows = [{"graph": "grid", "scheme": "tt_tdma", "parameter": 5.0 * k, "load": 1.0 / k, "normalized_cost": 10.0 * k,
             "stderr": 0.1, "drift": 1.0} for k in (1, 2, 5)]
    rows.append({"graph": "grid", "scheme": "et_tdma", "parameter": 1.0, "load": 0.8, "normalized_cost": 25.0,
                 "stderr": 1.0, "drift": 1.0})
    rows.append({"graph": "grid", "scheme": "et_aloha", "parameter": 3.0, "load": 2.0, "normalized_cost": 9.0,
                 "stderr": 1.0, "drift": 1.0})  # above TT's loads: no TT at equal load
    (row,) = equal_load_table(rows)
    assert row["scheme"] == "et_tdma" and row["ratio"] == pytest.approx(2.0, rel=1e-14)
