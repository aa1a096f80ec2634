"""BenchMARL face: the batched TorchRL env (:class:`~cnet_env.envs.torchrl_env.ConsensusTorchRLEnv`) as a task.

BenchMARL's own pattern for a new environment (its ``examples/extending/task`` and the VMAS tasks): an enum
:class:`CnetTask` of tasks and their class :class:`CnetTaskClass`, whose ``get_env_fun`` builds one
:class:`~cnet_env.envs.torchrl_env.ConsensusTorchRLEnv` of ``num_envs`` copies. The task's config is the system's
(every :class:`~cnet_env.sim.config.ConsensusConfig` keyword) plus :data:`TASK_KEYS` (``target_load``, a load
budget: :class:`LoadPrice`). It is not in BenchMARL's hydra registry: build it in Python,
``CnetTask.CONSENSUS.get_task(config={"n_agents": 6, "mac": "aloha"})``, and hand it to
``benchmarl.experiment.Experiment`` (``python -m training.benchmarl`` does). What the networks see and are
rewarded with (:meth:`CnetTaskClass.get_env_transforms`), and the ``[benchmarl]`` extra's pins: docs/torchrl.md,
"BenchMARL". ``import cnet_env`` never imports this module.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Callable
from typing import Any

import torch
from benchmarl.environments.common import Task, TaskClass
from benchmarl.experiment.callback import Callback
from tensordict import TensorDictBase
from torchrl.data import Composite, Unbounded
from torchrl.envs import Compose, EnvBase, RewardScaling, Transform, TransformedEnv

from cnet_env.envs.benchmarl_features import policy_features, reward_scale
from cnet_env.envs.torchrl_env import GROUP, ConsensusTorchRLEnv
from cnet_env.sim.config import ConsensusConfig
from cnet_env.theory.checks import check_real

#: The task config's own keys (all others are :class:`~cnet_env.sim.config.ConsensusConfig`'s).
TASK_KEYS: tuple[str, ...] = ("target_load", "load_price_lr", "load_price_init")
#: Default dual step of the load price: μ moves by this per unit of load error per million agent-steps (as
#: ``training.train``'s ``load_price_lr``).
LOAD_PRICE_LR = 20.0


def split_config(config: dict[str, Any]) -> tuple[ConsensusConfig, dict[str, Any]]:
    """The system and the task's own settings of a task config.

    :param config: the task's config (``ConsensusConfig`` keywords and :data:`TASK_KEYS`)
    :return: ``(system, {"target_load", "load_price_lr", "load_price_init"})`` (``target_load`` ``None``: no budget)
    :raises ValueError: a budget outside (0, 1], a negative initial price, a budget with a nonzero ``comm_cost``
    :raises TypeError: an unknown keyword
    """
    env_kwargs = {key: value for key, value in config.items() if key not in TASK_KEYS}
    system = ConsensusConfig.from_kwargs(**env_kwargs)
    target = config.get("target_load")
    if target is not None:
        check_real("target_load", target, low=0.0, high=1.0, low_open=True)
        if system.comm_cost:
            raise ValueError(f"give either target_load (the price per start is then learned) or comm_cost (a fixed "
                             f"price), not both: comm_cost={system.comm_cost!r}")
    lr = config.get("load_price_lr", LOAD_PRICE_LR)
    check_real("load_price_lr", lr, low=0.0, low_open=True)
    init = config.get("load_price_init", 0.0)
    check_real("load_price_init", init, low=0.0)
    return system, {"target_load": None if target is None else float(target), "load_price_lr": float(lr),
                    "load_price_init": float(init)}


class PolicyFeatures(Transform):
    """Replace ``("agents", "observation")`` by :func:`policy_features` (at reset and every step).

    :param config: the system (τ, dt)
    """

    def __init__(self, config: ConsensusConfig) -> None:
        key = (GROUP, "observation")
        super().__init__(in_keys=[key], out_keys=[key])
        self.system = config

    def _apply_transform(self, obs: torch.Tensor) -> torch.Tensor:
        return torch.from_numpy(policy_features(obs.cpu().numpy(), self.system)).to(obs.device)

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return self._call(tensordict_reset)

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        """Features are unbounded in the spec (|e| is; the clocks are clipped)."""
        spec = observation_spec[GROUP, "observation"]
        observation_spec[GROUP, "observation"] = Unbounded(shape=spec.shape, dtype=spec.dtype, device=spec.device)
        return observation_spec


class LoadPrice(Transform):
    """The Lagrangian of a load budget: every start costs μ in the scaled reward, and :meth:`dual_step` moves μ
    against the load error after each batch (μ ← μ + lr·(load − target)·agent-steps/10⁶, as ``training.train``).

    With the rewards in units of the normalised cost rate (:func:`reward_scale`), a start costs μ·τ/dt: the
    reward is then −(J + μ·load) per unit time, the Lagrangian of min J subject to load = target.

    :param config: the system
    :param target_load: the budget
    :param lr: the dual step
    :param price: the initial μ
    """

    def __init__(self, config: ConsensusConfig, target_load: float, lr: float = LOAD_PRICE_LR,
                 price: float = 0.0) -> None:
        super().__init__(in_keys=[(GROUP, "reward")], out_keys=[(GROUP, "reward")])
        self.system = config
        self.target_load = float(target_load)
        self.lr = float(lr)
        self.price = float(price)
        self._per_start = config.tau / config.dt

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        if self.price:
            starts = next_tensordict.get((GROUP, "info", "starts"))
            reward = next_tensordict.get((GROUP, "reward"))
            charge = (self.price * self._per_start) * starts.unsqueeze(-1).to(reward.dtype)
            next_tensordict.set((GROUP, "reward"), reward - charge)
        return next_tensordict

    def dual_step(self, load: float, agent_steps: int) -> float:
        """One dual-ascent step; NaN load (no step counted) keeps μ. μ stays >= 0 (a budget is an upper bound on
        the channel's use only where it binds; a negative price would pay for transmissions).

        :return: the new μ
        """
        if math.isfinite(load):
            self.price = max(0.0, self.price + self.lr * (load - self.target_load) * agent_steps / 1e6)
        return self.price


def batch_load(batch: TensorDictBase, config: ConsensusConfig) -> float:
    """The load of a collected batch: starts per unit time × τ (as :func:`cnet_env.evaluation.evaluate` reports
    it), from its ``("next", "agents", "info", "starts")`` counts (each copy's, repeated over its agents)."""
    starts = batch.get(("next", GROUP, "info", "starts"))[..., 0]
    steps = starts.numel()
    if steps == 0:
        return float("nan")
    return float(starts.sum()) / (steps * config.dt) * config.tau


class CnetTaskClass(TaskClass):
    """The consensus system as a BenchMARL task (module docstring). ``config``: the system's
    :class:`~cnet_env.sim.config.ConsensusConfig` keywords and :data:`TASK_KEYS`."""

    def __init__(self, name: str, config: dict[str, Any] | None) -> None:
        super().__init__(name, config)
        self.system, self.settings = split_config(self.config)

    def get_env_fun(self, num_envs: int, continuous_actions: bool, seed: int | None,
                    device: Any) -> Callable[[], EnvBase]:
        """A builder of one env of ``num_envs`` copies (BenchMARL's contract; discrete actions only)."""
        if continuous_actions:
            raise ValueError("the consensus task has discrete actions (transmit or not) only")
        env_kwargs = {key: value for key, value in copy.deepcopy(self.config).items() if key not in TASK_KEYS}

        def make() -> EnvBase:
            env = ConsensusTorchRLEnv(num_envs, device=device, categorical_actions=True, **env_kwargs)
            if seed is not None:
                env.set_seed(seed)
            return env

        return make

    def supports_continuous_actions(self) -> bool:
        """No: an agent transmits or does not."""
        return False

    def supports_discrete_actions(self) -> bool:
        """Yes: 0 silent, 1 transmit."""
        return True

    def has_render(self, env: EnvBase) -> bool:
        """No (render one copy with ``cnet_env.parallel_env(render_mode=...)``)."""
        return False

    def max_steps(self, env: EnvBase) -> int:
        """The episode length ``max_cycles``."""
        return int(self.system.max_cycles)

    def group_map(self, env: EnvBase) -> dict[str, list[str]]:
        """One group, ``"agents"``, of the PettingZoo face's agent names."""
        return {GROUP: [f"agent_{i}" for i in range(self.system.n_agents)]}

    def observation_spec(self, env: EnvBase) -> Composite:
        """The env's observation spec without the info entries (as BenchMARL's VMAS tasks)."""
        spec = env.full_observation_spec_unbatched.clone()
        del spec[(GROUP, "info")]
        return spec

    def info_spec(self, env: EnvBase) -> Composite | None:
        """The info entries (cost, counters, flags)."""
        spec = env.full_observation_spec_unbatched.clone()
        del spec[(GROUP, "observation")]
        return spec

    def state_spec(self, env: EnvBase) -> Composite | None:
        """None: MAPPO's critic sees every agent's observation."""
        return None

    def action_spec(self, env: EnvBase) -> Composite:
        """The env's action spec (categorical 0/1 per agent)."""
        return env.full_action_spec_unbatched

    def action_mask_spec(self, env: EnvBase) -> Composite | None:
        """None: every action is allowed (a start the channel refuses is the channel's business)."""
        return None

    def get_env_transforms(self, env: EnvBase) -> list[Transform]:
        """:class:`PolicyFeatures`, the reward scaling and, with a budget, :class:`LoadPrice` (after the scaling:
        its price is in scaled units)."""
        transforms: list[Transform] = [
            PolicyFeatures(self.system),
            RewardScaling(loc=0.0, scale=reward_scale(self.system), in_keys=[(GROUP, "reward")])]
        if self.settings["target_load"] is not None:
            transforms.append(LoadPrice(self.system, self.settings["target_load"], self.settings["load_price_lr"],
                                        self.settings["load_price_init"]))
        return transforms

    def log_info(self, batch: TensorDictBase) -> dict[str, float]:
        """The batch's load and normalised cost rate (logged by BenchMARL beside its returns)."""
        cost = batch.get(("next", GROUP, "info", "cost"))[..., 0]
        return {"cnet/load": batch_load(batch, self.system),
                "cnet/normalized_cost": float(cost.double().mean()) * reward_scale(self.system)}

    @staticmethod
    def env_name() -> str:
        """The environment's name (BenchMARL's ``conf/task/<name>`` folder, unused here)."""
        return "cnet_env"


class CnetTask(Task):
    """The cnet_env tasks (one: the consensus system, configured by its config dict)."""

    CONSENSUS = None

    @staticmethod
    def associated_class() -> type[CnetTaskClass]:
        """The task class."""
        return CnetTaskClass


def find_transform(env: Any, kind: type[Transform]) -> Transform | None:
    """The first transform of type ``kind`` in a (possibly nested) ``TransformedEnv``, or None."""
    while isinstance(env, TransformedEnv):
        transforms = env.transform if isinstance(env.transform, Compose) else [env.transform]
        for transform in transforms:
            if isinstance(transform, kind):
                return transform
        env = env.base_env
    return None


def set_transmit_prob(actor_mlp: torch.nn.Module, prob: float) -> None:
    """Bias an actor's last layer so that it transmits with probability ``prob`` whatever its input's
    contribution (the two logits' biases 0 and log(p/(1 − p))).

    :param actor_mlp: the actor's network (its last parameter named ``*bias`` is the output layer's)
    :param prob: in (0, 1)
    """
    check_real("prob", prob, low=0.0, high=1.0, low_open=True, high_open=True)
    bias = [parameter for name, parameter in actor_mlp.named_parameters() if name.endswith("bias")][-1]
    with torch.no_grad():
        bias[..., 0] = 0.0
        bias[..., 1] = math.log(prob / (1.0 - prob))


class TaskCallback(Callback):
    """A BenchMARL callback for the consensus task: at setup, the actor's initial transmit probability
    (:func:`set_transmit_prob`: an actor that starts at 1/2 floods the channel at every step); after each batch,
    its load into :attr:`history` and, with a budget, the dual step of :class:`LoadPrice`.

    :param config: the system (for the load)
    :param init_transmit_prob: the initial probability (None: BenchMARL's initialisation)
    """

    def __init__(self, config: ConsensusConfig, init_transmit_prob: float | None = None) -> None:
        super().__init__()
        self.system = config
        self.init_transmit_prob = init_transmit_prob
        #: one entry per batch: ``frames`` (collected so far), ``load``; with a budget ``price_used`` and ``price``
        self.history: list[dict[str, float]] = []

    def on_setup(self) -> None:
        """Set the initial transmit probability of the (shared) actor."""
        if self.init_transmit_prob is not None:
            set_transmit_prob(self.experiment.policy[0].module[0], self.init_transmit_prob)

    def on_batch_collected(self, batch: TensorDictBase) -> None:
        """Record the batch's load; move the price of a budget."""
        load = batch_load(batch, self.system)
        entry = {"frames": float(self.experiment.total_frames), "load": load}
        price = find_transform(self.experiment.collector.env, LoadPrice)
        if isinstance(price, LoadPrice):
            entry["price_used"] = price.price
            entry["price"] = price.dual_step(load, batch.numel() * self.system.n_agents)
        self.history.append(entry)


def consensus_task(config: dict[str, Any]) -> CnetTaskClass:
    """``CnetTask.CONSENSUS.get_task(config=config)``: the task for a config dict (module docstring)."""
    task: CnetTaskClass = CnetTask.__members__["CONSENSUS"].get_task(config=config)
    return task
