"""The policy protocol: what :func:`cnet_env.evaluation.evaluate` calls on a triggering policy and what it reads.

A policy acts on all copies × agents at once: ``reset(config, n_copies, seed)`` before an episode, then
``act(obs, state=None)`` every step. Everything else the evaluation needs to know about it is a declaration of
:class:`BatchedPolicy` (``time_model``, ``estimator_contract``, ``observes_state``, ``stateful``,
``continuous_gap_law()``, ``gap_survival(config)``), with a default that is always safe: a policy defined on its
decision grid, averaged plainly, that sees only its agents' observations. What each changes in the answer, and why
``time_model`` and ``estimator_contract`` are never inherited (a subclass that does not state them in its own body
is averaged plainly, and an inherited ``"event"`` becomes ``"extrapolate"``), is docs/extending.md, "The
declarations, and what they change in the answer". An object that is not a :class:`BatchedPolicy` but has
``reset`` and ``act(obs)`` is accepted by :func:`as_policy` as a grid policy that declares nothing; one that
carries any of the declarations without subclassing is refused.

This module imports nothing heavy (numpy for the type hints only), so any module can import it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, ClassVar, Literal, Protocol, runtime_checkable

if TYPE_CHECKING:
    import numpy as np

    from cnet_env.sim.config import ConsensusConfig
    from cnet_env.sim.streams import SeedLike

__all__ = ["BatchedPolicy", "EstimatorContract", "GapLaw", "PLAIN_CONTRACT", "TimeModel", "TIME_MODELS", "DECLARATIONS",
           "as_policy", "policy_name"]


@dataclass(frozen=True)
class EstimatorContract:
    """What a policy class guarantees about its decisions, so that a reduced estimator stays unbiased."""

    noise_sign_invariant: bool = False
    """The decisions stay the same when an agent's noise path since the last start is negated (``e`` and
    ``noise_at_step_start`` together): what the sign-symmetrised cost needs."""
    renews_at_starts: bool = False
    """The decisions depend only on the noise and the time since the last start and on fresh own randomness
    (never on the channel state or older history), so that on a channel that admits every request at once the
    inter-start intervals are i.i.d.: what the renewal control variates need."""


#: The contract of a policy that declares none: plain averaging only.
PLAIN_CONTRACT = EstimatorContract()


@runtime_checkable
class GapLaw(Protocol):
    """The continuous-time law of a renewing rule's gaps between starts, and of the state at a gap's end."""

    def draw(self, rng: np.random.Generator, shape: tuple[int, ...], n_agents: int
             ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(T, E[Σᵢeᵢ(T)² | T], E[Σᵢeᵢ(T)⁴ | T]/6)``: i.i.d. gaps of ``shape`` and the conditional means of the
        squared piece each completes and of its own ∫|e|² dt."""

    def mean_gap(self, n_agents: int) -> float:
        """E[T]."""


#: Values of :attr:`BatchedPolicy.time_model`.
TimeModel = Literal["exact", "event", "extrapolate"]

#: What each ``time_model`` means for the answer of :func:`cnet_env.evaluation.evaluate` (``None``: the grid).
TIME_MODELS: dict[str | None, str] = {
    None: "defined on its decision grid (a learned policy): the answer is the grid system's, at config.dt",
    "exact": "every event falls on the grid (time-triggered sending): the grid answer is the continuous-time one, "
             "unless the channel's own delays are drawn in steps (then extrapolated)",
    "event": "a renewing rule with a continuous_gap_law(): the continuous-time system simulated event by event, "
             "no grid, where cnet_env.evaluation.continuous.supports (or, slot by slot on slotted ALOHA, "
             "cnet_env.evaluation.continuous_slotted.supports; with carrier sense, "
             "cnet_env.evaluation.continuous_cs.supports) allows (else extrapolated)",
    "extrapolate": "its parameters are times and its grid answers converge as dt -> 0: the limit by Richardson "
                   "extrapolation over three grids",
}

#: The declarations of :class:`BatchedPolicy` that the evaluation reads (a non-subclass carrying one is refused).
DECLARATIONS: tuple[str, ...] = ("time_model", "estimator_contract", "observes_state", "stateful",
                                 "continuous_gap_law", "gap_survival")

#: Declarations that hold for the class that states them only (see the module docstring).
_OWN_CLASS_ONLY: tuple[str, ...] = ("time_model", "estimator_contract")


class BatchedPolicy:
    """Base class of every triggering policy: one object acting on all copies × agents at once.

    Subclasses implement :meth:`reset` and :meth:`act` and state, in their own class body, what the evaluation
    may assume (see the module docstring for what each declaration changes in the answer). A learned policy
    (:class:`training.sb3_run.SB3BatchedPolicy`, :class:`training.rllib_scorer.RLlibBatchedPolicy`) declares
    nothing and keeps every default.
    """

    #: What the rule means in continuous time (:data:`TIME_MODELS`): ``"exact"``, ``"event"``, ``"extrapolate"``
    #: or ``None`` (defined on its grid only). Never inherited as ``"event"``.
    time_model: ClassVar[TimeModel | None] = None
    #: What the rule guarantees the variance-reduced estimators
    #: (:class:`EstimatorContract`); ``None``: plain averaging. Never inherited.
    estimator_contract: ClassVar[EstimatorContract | None] = None
    #: ``act`` is given the true states ``x`` ``(R, N)`` of every copy as ``state`` (a centralised reference such
    #: as :class:`cnet_env.policies.CentralizedScheduler`); otherwise ``state`` is always ``None``.
    observes_state: ClassVar[bool] = False
    #: The rule keeps memory per copy (SB3's ``predict`` then needs all rows of whole copies, not one agent's).
    stateful: bool = False

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        own = cls.__dict__
        if "estimator_contract" not in own:
            cls.estimator_contract = None
        if "time_model" not in own and cls.time_model == "event":
            cls.time_model = "extrapolate"
        if cls.time_model not in TIME_MODELS:
            raise TypeError(f"{cls.__name__}.time_model must be one of {tuple(TIME_MODELS)}, got {cls.time_model!r}")
        if cls.estimator_contract is not None and not isinstance(cls.estimator_contract, EstimatorContract):
            raise TypeError(f"{cls.__name__}.estimator_contract must be a cnet_env.evaluation.protocol."
                            f"EstimatorContract or None, got {cls.estimator_contract!r}")

    def reset(self, config: ConsensusConfig, n_copies: int, seed: SeedLike = None) -> None:
        """Prepare for a new episode of ``n_copies`` copies of ``config`` (own randomness seeded by ``seed``)."""
        raise NotImplementedError(f"{type(self).__name__} must implement reset(config, n_copies, seed)")

    def act(self, obs: np.ndarray, state: np.ndarray | None = None) -> np.ndarray:
        """Map observations ``(R, N, OBS_DIM)`` float32 to actions ``(R, N)`` (bool or 0/1 ints).

        :param obs: every copy's and agent's observation
        :param state: the true states ``x`` ``(R, N)``, given by the evaluation only to a policy that declares
            :attr:`observes_state` (``None`` otherwise)
        """
        raise NotImplementedError(f"{type(self).__name__} must implement act(obs, state=None)")

    def continuous_gap_law(self) -> GapLaw | None:
        """The continuous-time law of the gaps between starts of a ``time_model = "event"`` rule
        (:mod:`cnet_env.evaluation.continuous`); ``None``: none (the answer is then extrapolated)."""
        return None

    def gap_survival(self, config: ConsensusConfig) -> np.ndarray | None:
        """The exact law ``P(gap >= k)``, k = 1, 2, …, of the steps between starts on ``config``'s grid, on a
        channel that admits every request at once (the renewal control variates, :mod:`cnet_env.evaluation.estimators`);
        ``None``: not known."""
        return None


class _Undeclared(BatchedPolicy):
    """An object with ``reset`` and ``act(obs)`` that is not a :class:`BatchedPolicy`: a grid policy declaring
    nothing (see :func:`as_policy`)."""

    def __init__(self, policy: Any) -> None:
        self.policy = policy

    def reset(self, config: ConsensusConfig, n_copies: int, seed: SeedLike = None) -> None:
        self.policy.reset(config, n_copies, seed)

    def act(self, obs: np.ndarray, state: np.ndarray | None = None) -> np.ndarray:
        return self.policy.act(obs)

    def __repr__(self) -> str:
        return repr(self.policy)


def as_policy(policy: object) -> BatchedPolicy:
    """``policy`` as a :class:`BatchedPolicy`: itself if it is one; an object with ``reset`` and ``act(obs)`` that
    declares nothing, wrapped as a grid policy that declares nothing.

    :param policy: the policy
    :return: a :class:`BatchedPolicy`
    :raises TypeError: an object without ``reset`` and ``act`` (e.g. a baseline's name), or one that carries a
        declaration of :data:`DECLARATIONS` without subclassing :class:`BatchedPolicy` (it would be ignored)
    """
    if isinstance(policy, BatchedPolicy):
        return policy
    kind = type(policy)
    declared = [name for name in DECLARATIONS if any(name in vars(klass) for klass in kind.__mro__)]
    if declared:
        raise TypeError(f"{kind.__name__} declares {', '.join(declared)} but is not a "
                        "cnet_env.evaluation.protocol.BatchedPolicy: subclass it (or cnet_env.policies.BaselinePolicy) "
                        "so that the evaluation reads them")
    try:
        reset, act = policy.reset, policy.act  # type: ignore[attr-defined]
    except AttributeError:
        reset = act = None
    if not (callable(reset) and callable(act)):
        raise TypeError(
            f"policy must be a BatchedPolicy with reset(config, n_copies, seed) and act(obs), got "
            f"{kind.__name__} {policy!r}; to score a baseline by name, build it with "
            "cnet_env.experiments.sweeps.build_point(name, mac, n_agents, rho) and run "
            "cnet_env.experiments.sweeps.run_point(point)"
        )
    return _Undeclared(policy)


def policy_name(policy: object) -> str:
    """The class name of ``policy`` (of the wrapped object for one :func:`as_policy` wrapped)."""
    return type(policy.policy if isinstance(policy, _Undeclared) else policy).__name__
