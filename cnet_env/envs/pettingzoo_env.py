"""PettingZoo faces of the simulator: the parallel env (the core with one copy) and its AEC forms.

Factories (also exported by :mod:`cnet_env`): :func:`parallel_env` (the parallel env), :func:`env` (the AEC
env wrapped in PettingZoo's ``OrderEnforcingWrapper``, what PettingZoo's own environments return from
``env()``) and :func:`raw_env` (the unwrapped AEC env, PettingZoo's ``parallel_to_aec_wrapper``).

The module is not called ``env``: the function :func:`cnet_env.env` would hide it.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from typing import Any

import numpy as np
from gymnasium import spaces
from pettingzoo import AECEnv, ParallelEnv
from pettingzoo.utils.conversions import parallel_to_aec_wrapper
from pettingzoo.utils.wrappers import OrderEnforcingWrapper

from cnet_env.envs.render import CopyRenderer
from cnet_env.sim.config import ConsensusConfig
from cnet_env.sim.core import COUNTER_KEYS, OBS_DIM, ConsensusCore, StepResult
from cnet_env.sim.streams import EpisodeSeeds

#: keys of every agent's info dict that count events of the whole group in the step
GROUP_INFO_KEYS: tuple[str, ...] = COUNTER_KEYS

#: keys of every agent's info dict that say what the agent itself did in the step
AGENT_FLAG_KEYS: tuple[str, ...] = ("started", "refused", "delivered", "lost")


def reset_group_info() -> dict[str, Any]:
    """The group part of an info before any step: ``cost`` 0.0 and every count of :data:`GROUP_INFO_KEYS` 0.

    Reset infos carry the same keys as step infos (with these values), so a wrapper that builds its info
    layout from the reset (TorchRL's ``PettingZooWrapper`` does) keeps every key.
    """
    info: dict[str, Any] = {"cost": 0.0}
    info.update(dict.fromkeys(GROUP_INFO_KEYS, 0))
    return info


def reset_infos(agents: list[str]) -> dict[str, dict[str, Any]]:
    """PettingZoo-style reset infos: per agent, the keys of :func:`step_infos` with zero counts and False flags.

    :param agents: agent names
    :return: ``{agent: info}``, one dict per agent
    """
    template = reset_group_info()
    template.update(dict.fromkeys(AGENT_FLAG_KEYS, False))
    return {agent: template.copy() for agent in agents}


def group_info(result: StepResult, copy: int) -> dict[str, Any]:
    """The unpenalised ``cost`` and the group counts of :data:`GROUP_INFO_KEYS` of one copy of a batched step."""
    # ndarray.item(i) hands back the Python number without building a numpy scalar first; the keys are spelt out
    # (a third cheaper than a loop over GROUP_INFO_KEYS; tests/envs/test_faces_edge_cases.py checks they are those)
    r, c = result, copy
    return {"cost": r.cost.item(c), "attempts": r.attempts.item(c), "starts": r.starts.item(c),
            "deliveries": r.deliveries.item(c), "losses": r.losses.item(c), "collisions": r.collisions.item(c),
            "refusals": r.refusals.item(c), "deferrals": r.deferrals.item(c), "receptions": r.receptions.item(c),
            "missed_receptions": r.missed_receptions.item(c)}


#: each agent flag of :data:`AGENT_FLAG_KEYS` and the group count that says whether any agent has it
_FLAG_COUNTS: tuple[tuple[str, str], ...] = (("started", "starts"), ("refused", "refusals"),
                                             ("delivered", "deliveries"), ("lost", "losses"))


def step_infos(result: StepResult, copy: int, agents: list[str]) -> dict[str, dict[str, Any]]:
    """Build PettingZoo-style per-agent info dicts for one copy of a batched step.

    :param result: the batched step
    :param copy: which copy
    :param agents: agent names, in index order
    :return: ``{agent: info}``: :func:`group_info` and the agent's own flags of :data:`AGENT_FLAG_KEYS`
    """
    info = group_info(result, copy)
    info.update(started=False, refused=False, delivered=False, lost=False)
    fresh = info.copy
    infos = {agent: fresh() for agent in agents}
    # only the few agents that did something need their own flags set (copying one template is much cheaper);
    # the group counts say which masks have any entry at all
    for flag, count in _FLAG_COUNTS:
        if info[count]:
            for i in getattr(result, flag)[copy].nonzero()[0].tolist():
                infos[agents[i]][flag] = True
    return infos


_INTEGER_TYPES = (int, bool, np.int64, np.int32, np.bool_, np.uint8, np.int8)
_INTEGER_TYPE_SET = frozenset(_INTEGER_TYPES)


def _binary_row(values: Iterable[Any]) -> np.ndarray | None:
    """The actions as a read-only ``(1, N)`` bool row if each is an integer or bool of :data:`_INTEGER_TYPES` equal
    to 0 or 1; ``None`` otherwise (then :func:`parse_action` checks them one by one, with a clear error).

    ``bytes`` turns the integers into one byte each in C (``ValueError`` outside 0..255, ``TypeError`` for
    ``np.bool_``, which has no ``__index__``); deleting the bytes 0 and 1 leaves nothing iff all are 0 or 1.
    """
    if not _INTEGER_TYPE_SET.issuperset(map(type, values)):
        return None
    try:
        codes = bytes(values)
    except (TypeError, ValueError):
        return None
    if codes.translate(None, b"\x00\x01"):
        return None
    return np.frombuffer(codes, dtype=bool)[None]


def parse_action(agent: str, action: Any) -> bool:
    """Validate one agent's action (0 = silent, 1 = transmit) and return it as a bool."""
    if type(action) in _INTEGER_TYPES and (action == 0 or action == 1):  # fast path for Discrete samples
        return bool(action)
    value = np.asarray(action)
    if value.shape != () or not (np.issubdtype(value.dtype, np.number) or value.dtype == bool):
        raise TypeError(f"action of {agent} must be a scalar 0 or 1, got {action!r}")
    if value not in (0, 1):
        raise ValueError(f"action of {agent} must be 0 (silent) or 1 (transmit), got {action!r}")
    return bool(value)


class ConsensusParallelEnv(ParallelEnv):
    """Consensus of N single integrators over a shared channel: when should agents talk?

    ## Description
    N agents with dynamics dxᵢ = uᵢ dt + dvᵢ (vᵢ independent standard Brownian motions, x(0) = 0) decide every
    ``dt`` whether to broadcast their state. A packet takes τ to arrive; when a packet agent j started at s
    arrives, every other agent jumps by xⱼ(s) − xᵢ(s). The channel (``mac``) decides what starts and what is
    lost: ``tdma``, pure ``aloha``, ``slotted_aloha``, ``bernoulli`` (iid loss), ``ideal`` or ``csma``
    (non-persistent carrier sensing; see ``cnet_env.MAC_NAMES``). Every agent learns at once that a transmission started
    (the paper's one-bit side channel), but not whether it collided. On another communication graph (``graph``)
    receptions, interference and the side channel are per receiver. See ``docs/model.md`` and Meister, Dürr,
    Allgöwer, "Shared Network Effects in Time- versus Event-Triggered Consensus of a Single-Integrator Multi-Agent
    System".

    ## Agents
    ``agent_0 … agent_{N-1}``, all alive for the whole episode.

    ## Action space
    ``Discrete(2)`` per agent: 0 stay silent, 1 transmit (a request: TDMA refuses it outside the agent's slot
    start, slotted ALOHA defers it to the next slot start).

    ## Observation space
    ``Box(9,)`` float32 per agent, local knowledge only:

    | index | name                | meaning                                                        | bounds      |
    |-------|---------------------|----------------------------------------------------------------|-------------|
    | 0     | noise_since_start   | eᵢ, own noise since the last transmission start heard          | (−inf, inf) |
    | 1     | noise_at_step_start | eᵢ at the start of the last step (after any reset then)        | (−inf, inf) |
    | 2     | time_since_start    | time since the last transmission start (or episode start)      | [0, inf)    |
    | 3     | channel_busy        | 1 while a transmission occupies the channel                    | {0, 1}      |
    | 4     | time_since_arrival  | time since the last packet arrived (or episode start)          | [0, inf)    |
    | 5     | own_in_flight       | 1 while a packet of this agent is in transmission              | {0, 1}      |
    | 6     | access_wait         | time to own next start chance (TDMA own slot, slotted ALOHA)   | [0, N·slot] |
    | 7     | can_start           | 1 if a start now is possible (always 1 on aloha/bernoulli/ideal) | {0, 1}    |
    | 8     | pending             | 1 if a deferred request waits for the next slot (slotted ALOHA) | {0, 1}     |

    ``state()`` (``state_space``: ``Box(N + 9N,)``) is the states centred on their mean followed by every
    agent's observation.

    ## Rewards
    Team reward, the same for every agent: −∫ xᵀLx dt over the step − ``comm_cost`` · (transmissions started in
    the step), L = N·I − 11ᵀ. The integral is the Brownian-bridge expectation given the step's end points, so
    its time average is an unbiased estimate of the paper's cost J for any dt.

    ## Info
    Every agent's info has ``cost`` (unpenalised step cost), group counts ``attempts``, ``starts``,
    ``deliveries``, ``losses``, ``collisions``, ``refusals``, ``deferrals``, ``receptions``,
    ``missed_receptions`` (per packet and receiver), and its own ``started``, ``refused``, ``delivered``,
    ``lost``. Reset infos have the same keys (cost 0.0, counts 0, flags False).

    ## Starting state
    x = 0 (consensus), nothing in flight, time 0.

    ## Episode end
    Truncation after ``max_cycles`` steps; never termination (the task is continuing).

    ## Arguments
    The keywords of ``ConsensusConfig`` (``docs/model.md``, "Configuration"): ``n_agents`` (≥ 2, default 3), ``mac``
    (default ``"aloha"``), ``tau`` (> 0, whole steps of ``dt``, default 0.1), ``dt`` (default 0.01), ``slot`` (TDMA,
    default τ), ``loss_prob`` (bernoulli, default 0.1), ``backoff`` (csma, default τ), ``comm_cost`` (λ ≥ 0, default
    0), ``max_cycles`` (default 1000), ``render_mode`` (``None``, ``"human"``, ``"ansi"``, ``"rgb_array"``),
    ``graph`` (default ``"complete"``; ``graph_shape``, ``radius``, ``graph_seed`` for its families), ``mixing``
    (γ ∈ (0, 1], default 1), ``cost_graph`` and ``tdma_reuse``. An unknown keyword raises ``TypeError``.

    ## Making it
    ``cnet_env.parallel_env(**kwargs)`` (this class), ``cnet_env.env(**kwargs)`` / ``cnet_env.raw_env(**kwargs)``
    (AEC, order-enforcing / unwrapped), ``pettingzoo.make("parallel", "cnet_env/Consensus-v0")`` (PettingZoo >=
    1.27); the centralised Gymnasium view: ``gymnasium.make("cnet_env:cnet_env/Consensus-v0")`` (:mod:`cnet_env`).

    ## Version history
    * v0 (0.1.0): initial release: TDMA, ALOHA, slotted ALOHA, Bernoulli loss, ideal channel.
    * v0 (0.2.0): CSMA, general graphs, ``mixing``, ``cost_graph`` and ``tdma_reuse`` added as new options. The id
      stays v0 because nothing a v0 user can make changed: with the 0.1.0 keywords the five channels give 0.1.0's
      observations, rewards and ends bit for bit (compared on seeded runs of both versions; the golden
      trajectories of ``tests/sim/test_golden.py`` pin them from here on). A change there would be v1.
    """

    metadata = {"name": "cnet_consensus_v0", "render_modes": ["human", "ansi", "rgb_array"], "render_fps": 10,
                "is_parallelizable": True}

    def __init__(self, **config: Any) -> None:
        self.config = ConsensusConfig.from_kwargs(**config)
        self.render_mode = self.config.render_mode
        self.max_cycles = self.config.max_cycles
        self.core = ConsensusCore(self.config, n_copies=1)
        n = self.config.n_agents
        self.possible_agents = [f"agent_{i}" for i in range(n)]
        self.agents: list[str] = []
        low, high = self.core.obs_bounds()
        self._observation_spaces = {a: spaces.Box(low, high, (OBS_DIM,), np.float32) for a in self.possible_agents}
        self._action_spaces = {a: spaces.Discrete(2) for a in self.possible_agents}
        s_low, s_high = self.core.state_bounds()
        self.state_space = spaces.Box(s_low, s_high, s_low.shape, np.float32)
        self._seeds = EpisodeSeeds()
        self._renderer = CopyRenderer(self.core, self.render_mode)
        self._all_false = dict.fromkeys(self.possible_agents, False)
        self._all_true = dict.fromkeys(self.possible_agents, True)

    def observation_space(self, agent: str) -> spaces.Box:
        """The (cached, always the same object) observation space of ``agent``."""
        return self._observation_spaces[agent]

    def action_space(self, agent: str) -> spaces.Discrete:
        """The (cached, always the same object) action space of ``agent``."""
        return self._action_spaces[agent]

    def reset(self, seed: int | None = None, options: dict[str, Any] | None = None
              ) -> tuple[dict[str, np.ndarray], dict[str, dict[str, Any]]]:
        """Start an episode; ``seed`` makes it reproducible (see :class:`~cnet_env.sim.streams.EpisodeSeeds`)."""
        obs = self.core.reset(seed=self._seeds.next(seed))[0]
        self.agents = self.possible_agents[:]
        # a frozenset, not a dict_keys view: the env must stay picklable (copy.deepcopy, subprocess workers)
        self._live_keys = frozenset(self.agents)
        self._renderer.start()
        return dict(zip(self.agents, obs, strict=True)), reset_infos(self.agents)

    def step(self, actions: dict[str, Any]) -> tuple[dict[str, np.ndarray], dict[str, float], dict[str, bool],
                                                     dict[str, bool], dict[str, dict[str, Any]]]:
        """Advance one decision period; ``actions`` must name every live agent exactly once.

        :param actions: a dict ``{agent: 0 or 1}`` with one entry per live agent
        :return: ``(observations, rewards, terminations, truncations, infos)``, each a dict keyed by agent
        """
        if type(actions) is not dict and not isinstance(actions, Mapping):
            raise TypeError(
                f"actions must be a dict keyed by agent name ({self.possible_agents}), mapping each to 0 or 1; "
                f"got {type(actions).__name__} {actions!r}")
        agents = self.agents
        if not agents:
            raise RuntimeError("step() called before reset() or after the episode ended; call reset()")
        values: Iterable[Any]
        if list(actions) == agents:  # the usual dict, keyed in agent order: its values are in index order
            values = actions.values()
        else:
            if actions.keys() != self._live_keys:
                unknown = set(actions) - set(agents)
                if unknown:
                    raise KeyError(f"actions for unknown agent(s) {sorted(unknown)}; agents are {agents}")
                missing = [a for a in agents if a not in actions]
                raise KeyError(f"actions missing for agent(s) {missing}")
            values = [actions[a] for a in self.possible_agents]
        want = _binary_row(values)
        if want is None:  # unusual action types or invalid values: per-agent checks with clear errors
            want = np.array([[parse_action(a, v) for a, v in zip(self.possible_agents, values, strict=True)]])
        result = self.core.step(want)
        reward = result.reward.item(0)
        truncated = self.core.step_count >= self.max_cycles
        # iterating the (N, OBS_DIM) array yields the same row views as indexing it, at less cost per agent
        observations = dict(zip(agents, self.core.observe()[0], strict=True))
        rewards = dict.fromkeys(agents, reward)
        # copies of prebuilt dicts (a fresh dict every step: callers may change theirs, RLlib adds "__all__"); while
        # the episode runs agents is possible_agents, so the prebuilt ones have the right keys
        terminations = self._all_false.copy()
        truncations = (self._all_true if truncated else self._all_false).copy()
        infos = step_infos(result, 0, agents)
        self._renderer.record(result)
        if truncated:
            self.agents = []
        return observations, rewards, terminations, truncations, infos

    def render(self, mode: str | None = None) -> np.ndarray | str | None:
        """``ansi``: the last step as a text line; ``rgb_array``: an image; ``human``: prints the line.

        :param mode: ``None`` or the ``render_mode`` given at construction (PettingZoo fixes the mode then; the
            argument exists for callers such as RLlib's ``ParallelPettingZooEnv`` that pass it again)
        :return: the rendering, or ``None`` (``human``, or no render mode)
        """
        if mode is not None and mode != self.render_mode:
            raise ValueError(
                f"render mode must be None or the render_mode given at construction ({self.render_mode!r}), "
                f"got {mode!r}; create the env with render_mode={mode!r} instead")
        if self.render_mode is None:
            import gymnasium

            gymnasium.logger.warn("render() called without a render_mode; pass render_mode=... to the env")
            return None
        return self._renderer.render()

    def state(self) -> np.ndarray:
        """Global state (see the class docstring), shape ``state_space.shape``."""
        if self.core.step_count < 0:
            raise RuntimeError("state() called before reset()")
        return self.core.state()[0]

    def close(self) -> None:
        """Nothing to release (rendering uses off-screen matplotlib figures)."""


def _with_card(summary: str) -> str:
    """A factory's docstring: its one-line summary followed by the env card (the class docstring)."""
    card = ConsensusParallelEnv.__doc__ or ""
    lines = card.splitlines()
    # dedent the card's body (its first line has no indentation)
    body = "\n".join(line[4:] if line.startswith("    ") else line for line in lines[1:])
    return f"{summary}\n\n{lines[0]}\n{body}"


def parallel_env(**config: Any) -> ConsensusParallelEnv:
    """Create the PettingZoo parallel environment (replaced by the env card below)."""
    return ConsensusParallelEnv(**config)


def raw_env(**config: Any) -> AECEnv:
    """Create the unwrapped AEC environment (replaced by the env card below)."""
    return parallel_to_aec_wrapper(parallel_env(**config))


def env(**config: Any) -> AECEnv:
    """Create the AEC environment (replaced by the env card below)."""
    return OrderEnforcingWrapper(raw_env(**config))


parallel_env.__doc__ = _with_card(
    "Create the PettingZoo parallel environment, a :class:`ConsensusParallelEnv`; keywords under Arguments.")
raw_env.__doc__ = _with_card(
    "Create the unwrapped AEC form (PettingZoo's ``parallel_to_aec_wrapper`` of :func:`parallel_env`), "
    "PettingZoo's ``raw_env`` convention; keywords under Arguments.")
env.__doc__ = _with_card("Create the AEC form: PettingZoo's ``OrderEnforcingWrapper`` over :func:`raw_env` (what "
                         "``pettingzoo.utils.conversions.parallel_to_aec`` returns); keywords under Arguments.")
