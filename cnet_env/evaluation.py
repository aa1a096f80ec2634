"""One evaluation loop for every policy (baselines and learned), on the batched core.

A policy is anything with the :class:`BatchedPolicy` methods. :func:`evaluate` runs ``n_copies`` independent
copies side by side until the normalised cost's standard error (between copies) falls below a target, and
reports the quantities of the paper's cost-versus-load plane, so baseline and learned numbers come out of the
same code and are comparable to the digit.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass
from typing import Any, Callable, Protocol, runtime_checkable

import numpy as np

from cnet_env.config import ConsensusConfig
from cnet_env.core import ConsensusCore
from cnet_env.estimators import ESTIMATORS, CostEstimator
from cnet_env.streams import SeedLike, seed_sequence

#: The stopping rule's margin under control variates: the estimate before the drain of the last intervals
#: must be within this fraction of the target (the drain typically moves the standard error by < 10 %).
_DRAIN_MARGIN = 0.9

#: Values of :func:`evaluate`'s ``variance_reduction``.
VARIANCE_REDUCTION: tuple[str, ...] = ("auto",) + ESTIMATORS


@runtime_checkable
class BatchedPolicy(Protocol):
    """A triggering policy acting on all copies × agents at once.

    Optional attributes let :func:`evaluate` average the run with less variance (:mod:`cnet_env.estimators`):
    ``noise_sign_invariant`` and ``renews_at_starts`` (bools, see :class:`cnet_env.policies.BaselinePolicy`) and
    ``gap_survival(config)`` (the exact law of the gap between starts). A policy without them, e.g. a learned
    one, is averaged plainly.
    """

    def reset(self, config: ConsensusConfig, n_copies: int, seed: SeedLike = None) -> None:
        """Prepare for a new episode of ``n_copies`` copies of ``config`` (own randomness seeded by ``seed``)."""

    def act(self, obs: np.ndarray) -> np.ndarray:
        """Map observations ``(R, N, OBS_DIM)`` float32 to actions ``(R, N)`` (bool or 0/1 ints)."""


@dataclass
class EvaluationResult:
    """Outcome of :func:`evaluate`; costs are time averages after the warm-up."""

    normalized_cost: float
    """J / (τ N (N−1)), mean over copies, from ``estimator``."""
    stderr: float
    """Standard error of ``normalized_cost`` (standard deviation between copies / √R)."""
    estimator: str
    """How the step costs were averaged (:data:`cnet_env.estimators.ESTIMATORS`)."""
    normalized_cost_plain: float
    """The plain time average of the same run (equal to ``normalized_cost`` for ``plain``)."""
    stderr_plain: float
    """Its standard error."""
    cost: float
    """J, the time-averaged ∫ xᵀLx per unit time."""
    load: float
    """Achieved network load: transmissions started per unit time × τ."""
    attempt_load: float
    """Requests (actions = 1) per unit time × τ (differs from ``load`` on TDMA and slotted ALOHA)."""
    loss_rate: float
    """Fraction of the packets that came due and were lost."""
    collision_rate: float
    """Fraction of the packets that came due and were lost by collision."""
    n_copies: int
    steps: int
    """Steps per copy after the warm-up."""
    sim_time: float
    """Simulated time per copy after the warm-up."""
    wall_time: float
    """Seconds spent."""

    def as_dict(self) -> dict[str, Any]:
        """The result as a plain dict (for JSON)."""
        return asdict(self)


def evaluate(
    policy: BatchedPolicy,
    config: ConsensusConfig,
    *,
    n_copies: int = 128,
    seed: SeedLike = 0,
    target_rel_stderr: float = 0.005,
    chunk_steps: int = 1000,
    warmup_steps: int | None = None,
    max_steps: int = 1_000_000,
    min_steps: int | None = None,
    progress: Callable[[int], None] | None = None,
    variance_reduction: str = "auto",
) -> EvaluationResult:
    """Simulate ``policy`` on ``n_copies`` copies until the normalised cost is known to ``target_rel_stderr``.

    :param policy: the triggering policy
    :param config: the system; its ``max_cycles`` is ignored (the evaluation is one long run)
    :param n_copies: independent copies (the standard error is estimated between them; use >= 32)
    :param seed: seed of the simulator (the policy gets an independent child of it)
    :param target_rel_stderr: stop once stderr <= target × normalised cost
    :param chunk_steps: steps between checks of the stopping rule
    :param warmup_steps: steps discarded first (default: 10 TDMA frames or 100·τ, at least one chunk)
    :param max_steps: stop after this many steps per copy even if the target is not reached
    :param min_steps: run at least this many steps (default: one chunk)
    :param progress: called with the number of steps done after each chunk
    :param variance_reduction: how to average the run (:mod:`cnet_env.estimators`): ``"plain"``;
        ``"symmetrized"`` (needs a policy with ``noise_sign_invariant``); ``"symmetrized+controls"`` (also
        needs ``renews_at_starts`` and a channel that admits every request at once); ``"auto"``: the most
        reduced one the policy and channel allow (plain for a policy that declares nothing, e.g. a learned one)
    :return: the evaluation result
    """
    if n_copies < 2:
        raise ValueError(f"n_copies must be >= 2 to estimate a standard error, got {n_copies}")
    if not target_rel_stderr > 0:
        raise ValueError(f"target_rel_stderr must be > 0, got {target_rel_stderr}")
    estimator = choose_estimator(policy, config, variance_reduction)
    started_at = time.perf_counter()
    sim_seed, policy_seed = seed_sequence(seed).spawn(2)
    core = ConsensusCore(config, n_copies=n_copies, symmetrized=estimator != "plain")
    obs = core.reset(seed=sim_seed)
    policy.reset(config, n_copies, policy_seed)
    if warmup_steps is None:
        frame = config.slot_steps * config.n_agents if config.mac == "tdma" else 100 * config.tau_steps
        warmup_steps = max(10 * frame, chunk_steps)
    min_steps = chunk_steps if min_steps is None else min_steps

    law = getattr(policy, "gap_survival", None)
    averager = CostEstimator(core, estimator, config.tau * config.n_agents * (config.n_agents - 1),
                             law(config) if callable(law) and estimator == "symmetrized+controls" else None)
    for _ in range(warmup_steps):
        averager.warmup_step(core.step(policy.act(obs)))
        obs = core.observe()

    counts = {key: np.zeros(n_copies, dtype=np.int64) for key in ("attempts", "starts", "deliveries", "losses", "collisions")}
    steps = 0
    while True:
        for _ in range(chunk_steps):
            result = core.step(policy.act(obs))
            obs = core.observe()
            averager.step(result)
            for key, total in counts.items():
                total += getattr(result, key)
        steps += chunk_steps
        averager.end_block()
        if progress is not None:
            progress(steps)
        estimate = averager.estimate()
        mean, stderr = estimate.mean, estimate.stderr
        # with controls, closing the last intervals (below) moves the error a little: stop with a margin
        margin = _DRAIN_MARGIN if estimate.estimator == "symmetrized+controls" else 1.0
        if steps >= min_steps and (stderr <= margin * target_rel_stderr * mean or steps >= max_steps):
            break

    if averager.draining:
        # close the intervals that started inside the window (the controls need their lengths); a rule with
        # renews_at_starts starts again within a few mean intervals, the cap is only a guard
        for _ in range(max(100 * chunk_steps, 100_000)):
            averager.drain_step(core.step(policy.act(obs)))
            obs = core.observe()
            if not averager.draining:
                break
        else:
            averager.drop_controls()  # some copy stopped sending: its interval's length is unknown
        averager.finish()
        estimate = averager.estimate()
        mean, stderr = estimate.mean, estimate.stderr

    sim_time = steps * config.dt
    due = counts["deliveries"].sum() + counts["losses"].sum()
    return EvaluationResult(
        normalized_cost=mean,
        stderr=stderr,
        estimator=estimate.estimator,
        normalized_cost_plain=estimate.plain_mean,
        stderr_plain=estimate.plain_stderr,
        cost=mean * averager.norm,
        load=float(counts["starts"].sum() / (n_copies * sim_time) * config.tau),
        attempt_load=float(counts["attempts"].sum() / (n_copies * sim_time) * config.tau),
        loss_rate=float(counts["losses"].sum() / due) if due else float("nan"),
        collision_rate=float(counts["collisions"].sum() / due) if due else float("nan"),
        n_copies=n_copies,
        steps=steps,
        sim_time=sim_time,
        wall_time=time.perf_counter() - started_at,
    )


def choose_estimator(policy: object, config: ConsensusConfig, variance_reduction: str = "auto") -> str:
    """The estimator :func:`evaluate` uses for ``policy`` on ``config`` (see its ``variance_reduction``).

    :raises ValueError: for an unknown name, or an estimator the policy or channel does not allow
    """
    from cnet_env.channels import make_channel

    if variance_reduction not in VARIANCE_REDUCTION:
        raise ValueError(f"variance_reduction must be one of {VARIANCE_REDUCTION}, got {variance_reduction!r}")
    symmetric = bool(getattr(policy, "noise_sign_invariant", False))
    renewal = bool(getattr(policy, "renews_at_starts", False)) and make_channel(config).admits_immediately
    allowed = ["plain"] + (["symmetrized"] if symmetric else []) + (["symmetrized+controls"] if symmetric and renewal else [])
    if variance_reduction == "auto":
        return allowed[-1]
    if variance_reduction not in allowed:
        why = (
            "the policy does not declare noise_sign_invariant"
            if not symmetric
            else "it needs a policy with renews_at_starts on a channel that admits every request at once "
            f"(aloha, bernoulli, ideal), got {type(policy).__name__} on {config.mac!r}"
        )
        raise ValueError(f"variance_reduction={variance_reduction!r} is not valid here: {why}")
    return variance_reduction
