"""PPO on the batched core (``training.train --algo ppo``): a relaxed searched-rule family, learned by policy gradient.

The rollout runs on :class:`cnet_env.sim.core.ConsensusCore` itself (R copies × N agents, parameter sharing, no
per-copy or per-agent Python loop); the policy is a stochastic relaxation of
:class:`cnet_env.policies.shaped.ShapedThreshold` at a temperature annealed towards 0 (:func:`relaxed_logit`),
whose limit the run deploys, calibrated to the budget (:func:`training.ppo_run.final_check`,
:func:`training.search.calibrate_rule`); the critic is centralised (one value per copy); the loss is TorchRL's
``ClipPPOLoss``, the advantages its ``vec_generalized_advantage_estimate``. docs/learned-triggers.md ("PPO on the
deployed rule's relaxation") describes the policy, the critic, the budget's price and the results.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import nn

from cnet_env.evaluation import cost_normalization
from cnet_env.experiments.references import et_log_delta_step
from cnet_env.policies.rules import et_delta_for_load
from cnet_env.policies.shaped import ShapedThreshold, knots_for_budget
from cnet_env.sim.config import ConsensusConfig
from cnet_env.sim.core import (
    OBS_BUSY,
    OBS_E,
    OBS_E_STEP_START,
    OBS_TIME_SINCE_ARRIVAL,
    OBS_TIME_SINCE_START,
    ConsensusCore,
)
from cnet_env.sim.streams import SeedLike, seed_sequence
from training.search import population_scores

__all__ = ["LearnerOptions", "RelaxedShapedThreshold", "ShapedActor", "CopyCritic", "BatchedPPO", "ROLLOUT_KEYS"]

#: The per-agent arrays a rollout records for the actor's loss (the first six are the logit's inputs).
ROLLOUT_KEYS: tuple[str, ...] = ("e", "e_start", "uncorrected", "knot_index", "knot_weight", "lost", "fired", "mask")
#: The logit's inputs among them.
ACTOR_KEYS: tuple[str, ...] = ROLLOUT_KEYS[:6]
# a |e + β·c| below this is taken as this in the log (a log of 0 would give an infinite logit)
_TINY = 1e-6
# rows whose behaviour probability is this close to 0 or 1 carry no gradient worth a row of the minibatch
_DECISIVE = 1e-4


@dataclass(frozen=True)
class LearnerOptions:
    """The learner's settings (a subset of :class:`training.train_config.TrainConfig`, resolved)."""

    copies: int = 512
    """Copies R stepped together."""
    steps: int = 64
    """Steps per copy per rollout."""
    epochs: int = 4
    """PPO epochs over each rollout."""
    minibatch: int = 16384
    """Rows per minibatch (the actor's per-agent decisions; the critic's per-copy steps)."""
    learning_rate: float = 0.01
    """Adam step of the rule's parameters."""
    critic_learning_rate: float = 1e-3
    """Adam step of the critic."""
    gamma: float = 0.99
    """Discount per step."""
    gae_lambda: float = 0.95
    """GAE's λ."""
    clip_range: float = 0.2
    """PPO's clip ε."""
    ent_coef: float = 0.0
    """Entropy bonus (ClipPPOLoss's entropy_coeff)."""
    max_grad_norm: float = 0.5
    """Gradient clipping of either network."""
    temperature: float = 0.1
    """T at the start."""
    final_temperature: float = 0.02
    """T at the end of the budget (geometric in between)."""
    price: float | None = None
    """The price μ of load (normalised cost per unit of load); None: measured at the start, −dJ/dload of the
    deterministic start rule calibrated to the budget, never negative (:func:`measured_price`)."""
    price_updates: int = 2
    """Where μ is measured (``price`` None): how many times it is measured again, on the rule being trained, at
    evenly spaced rollouts of the budget. The budget's multiplier is the price at the constrained optimum, not at
    the start: at N = 12, L = 0.6 flat ET-CS prices load at 0.9, the searched rule's neighbourhood at about 1.4."""
    backoff: float = 0.0
    """ET-CS's backoff window of the rule (time, a whole number of steps)."""
    hidden: tuple[int, ...] = (32, 32)
    """The critic's hidden layers."""
    critic_epochs: int = 1
    """Minibatches of the critic's fit per rollout, each drawn from the rollout's copy-steps."""


def relaxed_logit(vector: torch.Tensor, temperature: float | torch.Tensor, dt: float, e: torch.Tensor,
                  e_start: torch.Tensor, uncorrected: torch.Tensor, knot_index: torch.Tensor, knot_weight: torch.Tensor,
                  lost: torch.Tensor) -> torch.Tensor:
    """The logit of the relaxed rule's firing probability ``p = 1 − (1 − σ(z))·(1 − b)``.

    ``z = (log|e + β·c| − log Δ(s, lost))/T`` relaxes the end-of-step test ``|e| >= Δ``, and ``b`` is the
    deterministic rule's own Brownian-bridge exit probability from (−Δ, Δ) over the step (the four leading terms of
    the image series, :func:`cnet_env.policies.bridge_exit_prob_small_step`; 1 outside), so that as T → 0 the
    relaxed rule *is* the deployed one, bridge test included. One function for the rollout (numpy arrays seen as
    tensors) and the loss (the parameters with their gradient).
    """
    shape = vector[1:-2]
    g = shape[knot_index] * (1.0 - knot_weight) + shape[knot_index + 1] * knot_weight
    log_delta = vector[0] + g + vector[-2] * lost
    delta = torch.exp(log_delta)
    b = e + vector[-1] * uncorrected
    a = e_start + vector[-1] * uncorrected
    z = (torch.log(torch.clamp(b.abs(), min=_TINY)) - log_delta) / temperature
    m = -2.0 / dt
    diff = b - a
    bridge = (torch.exp(torch.clamp(m * (delta - a) * (delta - b), -40.0, 0.0))
              + torch.exp(torch.clamp(m * (delta + a) * (delta + b), -40.0, 0.0))
              - torch.exp(torch.clamp(m * 2.0 * delta * (2.0 * delta - diff), -40.0, 0.0))
              - torch.exp(torch.clamp(m * 2.0 * delta * (2.0 * delta + diff), -40.0, 0.0)))
    bridge = torch.where((a.abs() >= delta) | (b.abs() >= delta), torch.ones_like(bridge), bridge)
    bridge = torch.clamp(bridge, 0.0, 1.0 - 1e-15)
    log_stay = -torch.nn.functional.softplus(z) + torch.log1p(-bridge)  # log(1 − p)
    return torch.log(-torch.expm1(log_stay)) - log_stay


class RelaxedShapedThreshold(ShapedThreshold):
    """:class:`~cnet_env.policies.shaped.ShapedThreshold` whose trigger test is a Bernoulli draw of probability
    σ(:func:`relaxed_logit`), recording the inputs of each draw for the learner (:data:`ROLLOUT_KEYS`, each
    ``(R, N)``, in :attr:`record` after each :meth:`act`).

    :param vector: the rule's parameters ``[log_delta, *log_factors, lost_log_factor, carry]``
    :param backoff: ET-CS's backoff window
    :param knots_tau: the knots
    :param temperature: T > 0
    """

    def __init__(self, vector: np.ndarray, backoff: float | None, knots_tau: tuple[float, ...],
                 temperature: float) -> None:
        v = np.asarray(vector, dtype=np.float64)
        super().__init__(v[0], v[1:-2], v[-2], v[-1], backoff, knots_tau)
        self.temperature = float(temperature)
        self.record: dict[str, np.ndarray] = {}
        self._vector = torch.as_tensor(v.copy())

    def set_vector(self, vector: np.ndarray) -> None:
        """Replace the parameters (after an update), keeping the policy's state (pending requests, carry)."""
        v = np.asarray(vector, dtype=np.float64).reshape(1, -1)
        self._set_params(v, 1)
        self._vector = torch.as_tensor(v[0].copy())
        if self.config is not None:
            rows = np.repeat(v, self.n_copies, axis=0)
            self._base, self._shape, self._lost, self._carry = rows[:, :1], rows[:, 1:-2], rows[:, -2:-1], rows[:, -1:]

    def _triggers(self, obs: np.ndarray) -> np.ndarray:
        assert self.config is not None
        dt = self.config.dt
        index, weight, lost = self.knot_inputs(obs)
        e_now = self.track_uncorrected(obs)  # the uncorrected noise, as the deterministic rule keeps it
        record = {"e": e_now, "e_start": obs[:, :, OBS_E_STEP_START].astype(np.float64),
                  "uncorrected": self._uncorrected.copy(), "knot_index": index, "knot_weight": weight,
                  "lost": lost.astype(np.float64)}
        with torch.no_grad():
            logit = relaxed_logit(self._vector, self.temperature, dt,
                                  *(torch.from_numpy(record[key]) for key in ACTOR_KEYS))
            prob = torch.sigmoid(logit).numpy()
        fired = self.rng.random(prob.shape) < prob
        self.record = {**record, "fired": fired, "mask": ~self.pending, "prob": prob}
        return fired


class ShapedActor(nn.Module):
    """The relaxed rule's logits in torch, from the inputs a rollout recorded: the parameters are the rule's own.

    :param vector: the initial ``[log_delta, *log_factors, lost_log_factor, carry]``
    """

    temperature: torch.Tensor  # a buffer (register_buffer): saved with the weights, not trained

    def __init__(self, vector: np.ndarray, dt: float) -> None:
        super().__init__()
        self.vector = nn.Parameter(torch.as_tensor(np.asarray(vector, dtype=np.float64), dtype=torch.float64))
        self.register_buffer("temperature", torch.tensor(1.0, dtype=torch.float64))
        self.dt = float(dt)

    def forward(self, e: torch.Tensor, e_start: torch.Tensor, uncorrected: torch.Tensor, knot_index: torch.Tensor,
                knot_weight: torch.Tensor, lost: torch.Tensor) -> torch.Tensor:
        """The logit of firing, one per row (:func:`relaxed_logit`)."""
        return relaxed_logit(self.vector, self.temperature, self.dt, e, e_start, uncorrected, knot_index,
                             knot_weight, lost)


def critic_features(core: ConsensusCore, obs: np.ndarray, scale: float) -> np.ndarray:
    """``(R, 5 + N)`` float32: the copy's state for the centralised critic.

    :param core: the core (its states)
    :param obs: its observations
    :param scale: the threshold the |e| are measured in (the rule's Δ at the start)
    """
    config = core.config
    centred = core.x - core.x.mean(axis=1, keepdims=True)
    n = config.n_agents
    disagreement = n * np.einsum("ij,ij->i", centred, centred) / (config.tau * n * (n - 1))
    since_start = obs[:, 0, OBS_TIME_SINCE_START] / config.tau
    since_arrival = obs[:, 0, OBS_TIME_SINCE_ARRIVAL] / config.tau
    sorted_e = np.sort(np.abs(obs[:, :, OBS_E]), axis=1) / scale
    return np.column_stack([disagreement, np.minimum(since_start, 10.0), np.minimum(since_arrival, 10.0),
                            obs[:, 0, OBS_BUSY], np.minimum(since_arrival, since_start), sorted_e]).astype(np.float32)


class CopyCritic(nn.Module):
    """V(copy's state): an MLP on :func:`critic_features`."""

    def __init__(self, width: int, hidden: tuple[int, ...]) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        last = width
        for size in hidden:
            layers += [nn.Linear(last, size), nn.ReLU()]
            last = size
        layers.append(nn.Linear(last, 1))
        self.net = nn.Sequential(*layers)

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        """``(..., 1)`` values."""
        return self.net(features)


def start_vector(config: ConsensusConfig, target_load: float | None, knots: tuple[float, ...]) -> np.ndarray:
    """The warm start: the flat shape (plain ET-CS) at ET's threshold for the load (0.5 without a budget)."""
    delta = et_delta_for_load(target_load or 0.5, config.n_agents, config.tau, config.dt)
    vector = np.zeros(len(knots) + 3)
    vector[0] = math.log(delta)
    return vector


def measured_price(config: ConsensusConfig, vector: np.ndarray, backoff: float, knots: tuple[float, ...],
                   target_load: float, seed: np.random.SeedSequence, copies: int = 128) -> float:
    """μ = −dJ/dload of the deterministic rule ``vector`` at ``target_load``, the multiplier of the budget.

    The rule's log Δ is first calibrated to the budget (:func:`training.search.population_scores` with
    ``target_load``: ET's Δ for the load is off by 2–4 % of the load on ALOHA); then J and the load are measured at
    Δ·e^−0.05 and Δ·e^0.05 around the calibrated Δ, with common random numbers, and μ is their central difference.
    The budget caps the load, so μ >= 0: where J rises with the load there (flat ET-CS on ALOHA at loads of 0.6–0.8,
    whose collisions cost more than the extra packets give), the price is 0. The earlier measurement, one-sided
    from the uncalibrated Δ and with J/load in place of a non-negative slope, gave 2.4 at loads of 0.8, where the
    searched frontier's slope is 0.3–0.6: a shape trained at that price traded cost for load that the calibration
    then gave back (docs/learned-triggers.md, the RL plane)."""
    calibration_seed, pair_seed = seed.spawn(2)
    calibrated = population_scores(config, vector[None], backoff, copies=copies, warmup_steps=2000, measure_steps=1,
                                   seed=calibration_seed, knots_tau=knots, target_load=target_load)
    pair = np.stack([vector, vector])
    pair[:, 0] = calibrated.log_delta[0] + np.array([-0.05, 0.05])
    scores = population_scores(config, pair, backoff, copies=copies, warmup_steps=2000, measure_steps=3000,
                               seed=pair_seed, knots_tau=knots)
    load_change = float(scores.load[1] - scores.load[0])
    if not load_change < 0:  # a larger Δ sends less; a silent or saturated rule gives no slope
        raise FloatingPointError(f"the price of load at {target_load:g}: the loads {scores.load.tolist()} at Δ·e^∓0.05 "
                                 "do not fall with Δ; pass --ppo-price")
    return max(0.0, -float(scores.cost[1] - scores.cost[0]) / load_change)


class BatchedPPO:
    """The learner: rollouts on one core, PPO updates of the rule's parameters and the critic.

    :param config: the system
    :param options: the settings
    :param target_load: the load budget (None: transmissions are priced at ``config.comm_cost``, fixed)
    :param seed: seed of the core, the policy's draws and the networks' initialisation
    :param total_iterations: the rollouts of the whole budget (for the temperature's schedule)
    :param price: μ, where it is known (a resumed run's); None: ``options.price`` or measured
    """

    def __init__(self, config: ConsensusConfig, options: LearnerOptions, target_load: float | None, seed: SeedLike,
                 total_iterations: int, price: float | None = None) -> None:
        from tensordict.nn import TensorDictModule
        from torchrl.modules import ProbabilisticActor
        from torchrl.objectives import ClipPPOLoss

        self.config, self.options, self.target_load = config, options, target_load
        self.total_iterations = max(1, int(total_iterations))
        self.iteration = 0
        root = seed_sequence(seed)
        core_seed, policy_seed, torch_seed = root.spawn(3)
        self.knots = knots_for_budget(target_load)
        vector = start_vector(config, target_load, self.knots)
        self.start = vector.copy()  # the final check's alternative (training.ppo_run.final_check)
        self.scale = math.exp(vector[0])
        self.core = ConsensusCore(config, options.copies)
        self.obs = self.core.reset(seed=core_seed)
        self.policy = RelaxedShapedThreshold(vector, options.backoff, self.knots, options.temperature)
        self.policy.reset(config, options.copies, policy_seed)
        torch.manual_seed(int(torch_seed.generate_state(1)[0]))
        self.actor = ShapedActor(vector, config.dt)
        self.critic = CopyCritic(5 + config.n_agents, options.hidden)
        self.actor_module = ProbabilisticActor(
            TensorDictModule(self.actor, in_keys=list(ACTOR_KEYS), out_keys=["logits"]),
            in_keys=["logits"], distribution_class=torch.distributions.Bernoulli, return_log_prob=True,
            log_prob_key="action_log_prob")
        self.loss = ClipPPOLoss(self.actor_module, None, clip_epsilon=options.clip_range,
                                entropy_coeff=options.ent_coef,
                                entropy_bonus=options.ent_coef > 0, critic_coeff=None, normalize_advantage=True,
                                functional=False)
        self.loss.set_keys(sample_log_prob="action_log_prob")
        self.actor_optim = torch.optim.Adam(self.actor.parameters(), lr=options.learning_rate)
        self.critic_optim = torch.optim.Adam(self.critic.parameters(), lr=options.critic_learning_rate)
        self.norm = cost_normalization(config)
        if target_load is None:
            self.price = config.comm_cost / (config.tau * self.norm)  # λ per start, as μ per unit of load
        else:
            self.price = price if price is not None else options.price if options.price is not None else measured_price(
                config, vector, options.backoff, self.knots, target_load, seed=root.spawn(1)[0])
        self._torch_gen = torch.Generator().manual_seed(int(torch_seed.generate_state(2)[1]))
        # the price's later measurements: their rollouts, and a seed per rollout that a resumed run derives alike
        self._price_entropy = int(root.generate_state(1)[0])
        updates = options.price_updates if target_load is not None and options.price is None else 0
        self.price_iterations = frozenset(round(k * self.total_iterations / (updates + 1))
                                          for k in range(1, updates + 1)) - {0}
        self._set_temperature()

    def restart(self, seed: SeedLike) -> None:
        """Reset the core and the policy's memory with a new seed (a resumed run's rollouts go on from x = 0)."""
        core_seed, policy_seed = seed_sequence(seed).spawn(2)
        self.obs = self.core.reset(seed=core_seed)
        self.policy.reset(self.config, self.options.copies, policy_seed)
        self.policy.set_vector(self.vector())

    def state_dict(self) -> dict[str, Any]:
        """What a checkpoint holds (tensors and plain numbers, read back with ``torch.load(weights_only=True)``)."""
        return {"iteration": self.iteration, "price": self.price, "actor": self.actor.state_dict(),
                "critic": self.critic.state_dict(), "actor_optim": self.actor_optim.state_dict(),
                "critic_optim": self.critic_optim.state_dict()}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Continue from :meth:`state_dict` (the rollouts restart: call :meth:`restart`)."""
        self.iteration = int(state["iteration"])
        self.price = float(state["price"])
        self.actor.load_state_dict(state["actor"])
        self.critic.load_state_dict(state["critic"])
        self.actor_optim.load_state_dict(state["actor_optim"])
        self.critic_optim.load_state_dict(state["critic_optim"])
        self.policy.set_vector(self.vector())
        self._set_temperature()

    # ------------------------------------------------------------------ schedule
    def temperature_at(self, iteration: int) -> float:
        """T at the start of rollout ``iteration``: geometric from the first to the final temperature."""
        o = self.options
        frac = min(1.0, iteration / max(1, self.total_iterations - 1))
        return o.temperature * (o.final_temperature / o.temperature) ** frac

    def _set_temperature(self) -> None:
        t = self.temperature_at(self.iteration)
        self.policy.temperature = t
        self.actor.temperature.fill_(t)

    def vector(self) -> np.ndarray:
        """The rule's current parameters."""
        return self.actor.vector.detach().numpy().copy()

    @property
    def agent_steps_per_iteration(self) -> int:
        """Agent-steps of one rollout: steps·R·N."""
        return self.options.steps * self.options.copies * self.config.n_agents

    # ------------------------------------------------------------------ one iteration
    def rollout(self) -> dict[str, Any]:
        """Step every copy ``steps`` times with the relaxed rule; return the recorded arrays."""
        o, config = self.options, self.config
        t_steps, r, n = o.steps, o.copies, config.n_agents
        width = 5 + n
        features = np.empty((t_steps + 1, r, width), dtype=np.float32)
        reward = np.empty((t_steps, r))
        starts_total = 0.0
        kinds = {"knot_index": np.int64, "fired": bool, "mask": bool}
        records = {key: np.empty((t_steps, r, n), dtype=kinds.get(key, np.float64)) for key in (*ROLLOUT_KEYS, "prob")}
        rate = (1.0 - o.gamma) / (config.dt * self.norm)
        start_price = self.price * config.tau * self.norm  # μ·load per start, in the cost's units
        obs = self.obs
        for t in range(t_steps):
            features[t] = critic_features(self.core, obs, self.scale)
            result = self.core.step(self.policy.act(obs))
            for key, value in self.policy.record.items():
                records[key][t] = value
            reward[t] = -rate * (result.cost + start_price * result.starts)
            starts_total += float(result.starts.sum())
            obs = self.core.observe()
        self.obs = obs
        features[t_steps] = critic_features(self.core, obs, self.scale)
        load = starts_total * config.tau / (t_steps * r * config.dt)
        return {"features": features, "reward": reward, "load": load, **records}

    def update(self, batch: dict[str, Any]) -> dict[str, float]:
        """GAE on the copies' values, then PPO epochs on the actor's decisive rows and the critic's per-copy rows."""
        from tensordict import TensorDict
        from torchrl.objectives.value.functional import vec_generalized_advantage_estimate

        o = self.options
        t_steps, r = batch["reward"].shape
        features = torch.from_numpy(batch["features"])
        with torch.no_grad():
            values = self.critic(features).squeeze(-1).to(torch.float64)  # (T+1, R)
        # (R, T, 1): time on dim −2
        value = values[:-1].T.unsqueeze(-1)
        next_value = values[1:].T.unsqueeze(-1)
        reward = torch.from_numpy(batch["reward"]).T.unsqueeze(-1)
        done = torch.zeros_like(reward, dtype=torch.bool)
        advantage, value_target = vec_generalized_advantage_estimate(o.gamma, o.gae_lambda, value, next_value, reward,
                                                                     done, done, time_dim=-2)
        advantage = advantage.squeeze(-1).T  # (T, R)
        value_target = value_target.squeeze(-1).T.to(torch.float32)

        # the actor's rows: decisions that matter (not pending) and could have gone either way
        prob = batch["prob"]
        keep = batch["mask"] & (prob > _DECISIVE) & (prob < 1.0 - _DECISIVE)
        t_index, copy_index, _ = np.nonzero(keep)
        rows = {key: torch.from_numpy(np.ascontiguousarray(batch[key][keep])) for key in ACTOR_KEYS}
        action = torch.from_numpy(batch["fired"][keep]).to(torch.float64)
        copy_advantage = advantage.reshape(-1)
        row_advantage = copy_advantage[torch.from_numpy(t_index * r + copy_index)].unsqueeze(-1)
        with torch.no_grad():
            logits = self.actor(**rows)
            old_log_prob = torch.distributions.Bernoulli(logits=logits).log_prob(action)
        n_rows = action.shape[0]
        data = TensorDict({**rows, "action": action, "action_log_prob": old_log_prob, "advantage": row_advantage},
                          batch_size=[n_rows])
        critic_x = features[:-1].reshape(t_steps * r, -1)
        critic_y = value_target.reshape(-1, 1)
        stats = {"actor_loss": 0.0, "critic_loss": 0.0, "rows": float(n_rows)}
        for _ in range(o.epochs):
            if n_rows:
                order = torch.randperm(n_rows, generator=self._torch_gen)
                for start in range(0, n_rows, o.minibatch):
                    part = data[order[start:start + o.minibatch]]
                    out = self.loss(part)
                    loss = out["loss_objective"] + (out["loss_entropy"] if "loss_entropy" in out.keys() else 0.0)
                    self.actor_optim.zero_grad()
                    loss.backward()
                    if self.target_load is not None:  # log Δ is the load's (see iterate)
                        assert self.actor.vector.grad is not None
                        self.actor.vector.grad[0] = 0.0
                    nn.utils.clip_grad_norm_(self.actor.parameters(), o.max_grad_norm)
                    self.actor_optim.step()
                    stats["actor_loss"] = float(out["loss_objective"].detach())
        # the critic: one minibatch of the rollout's copy-steps per epoch (its backward pass is the update's largest
        # cost; the next rollouts bring fresh samples)
        for _ in range(o.critic_epochs):
            index = torch.randperm(critic_x.shape[0], generator=self._torch_gen)[:o.minibatch]
            loss = ((self.critic(critic_x[index]) - critic_y[index]) ** 2).mean()
            self.critic_optim.zero_grad()
            loss.backward()
            nn.utils.clip_grad_norm_(self.critic.parameters(), o.max_grad_norm)
            self.critic_optim.step()
            stats["critic_loss"] = float(loss.detach())
        return stats

    def iterate(self) -> dict[str, float]:
        """One rollout and one update; the Newton step on log Δ; the temperature of the next rollout; μ measured
        again on the rule where this rollout is one of :attr:`price_iterations`."""
        batch = self.rollout()
        stats = self.update(batch)
        if self.target_load is not None:
            # the load budget: log Δ follows the load error by a damped Newton step (the search's calibration's);
            # its policy gradient is not used
            step = et_log_delta_step(math.log(max(batch["load"], 1e-3) / self.target_load), self.target_load, 0.2)
            with torch.no_grad():
                self.actor.vector[0] += 0.5 * float(step)
        self.policy.set_vector(self.vector())
        self.iteration += 1
        self._set_temperature()
        if self.iteration in self.price_iterations:
            assert self.target_load is not None
            self.price = measured_price(self.config, self.vector(), self.options.backoff, self.knots,
                                        self.target_load, np.random.SeedSequence([self._price_entropy, self.iteration]))
        return {**stats, "load": float(batch["load"]), "price": self.price, "temperature": self.policy.temperature,
                "cost": float(-batch["reward"].mean() / (1.0 - self.options.gamma)) - self.price * float(batch["load"])}
