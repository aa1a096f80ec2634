"""Train one shared triggering policy with PPO (or A2C) on the batched consensus core.

Every agent of every copy runs the same network on its own local observation (parameter sharing) and
decides each ``dt`` whether to transmit; the team reward is −∫ xᵀLx dt − λ·(transmissions started). The
environment is :class:`cnet_env.vec_env.ConsensusVecEnv` (R copies × N agents in one core), wrapped as

    ConsensusVecEnv → VecMonitor (raw episode returns) → VecObsTransform (features) → VecScaleReward → VecNormalize

Usage (every field of :class:`TrainConfig` is a flag; ``--help`` lists them with their docs)::

    python -m training.train --n-agents 2 --mac aloha --comm-cost 0.02 --total-timesteps 2000000 \
        --output-dir runs/aloha_l0.02
    python -m training.train --output-dir runs/aloha_l0.02 --resume      # continue after an interruption
    tensorboard --logdir runs/aloha_l0.02/tb

A run folder holds ``config.json`` (this config and the env's), ``tb/`` (TensorBoard), ``checkpoints/``
(periodic: model, VecNormalize statistics and a progress JSON; ``latest.json`` names the newest complete one),
``final/`` (the same for the end of training) and ``summary.json`` (timings, including the environment's share
of the wall time). SIGINT/SIGTERM stop training at the next step and save a checkpoint first.
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import inspect
import json
import math
import os
import shutil
import signal
import sys
import tempfile
import time
import types
import typing
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from stable_baselines3 import A2C, PPO
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.vec_env import VecEnv, VecEnvWrapper, VecMonitor, VecNormalize

from cnet_env.config import ConsensusConfig
from cnet_env.vec_env import FEATURE_MAPS, ConsensusVecEnv, VecObsTransform, feature_map

#: Fields that may differ from the saved config when a run is resumed (everything else must match).
RESUMABLE_FIELDS: frozenset[str] = frozenset(
    {"total_timesteps", "checkpoint_every", "keep_checkpoints", "progress_bar", "torch_threads", "resume",
     "output_dir", "eval_after", "eval_copies", "eval_rel_stderr"}
)
ALGOS: tuple[str, ...] = ("ppo", "a2c")


@dataclass
class TrainConfig:
    """Everything a training run depends on; the command line overrides any field (``--field-name``)."""

    # ---- the system (see cnet_env.config.ConsensusConfig)
    n_agents: int = 2
    """Number of agents N (>= 2)."""
    mac: str = "aloha"
    """Channel: tdma, aloha, slotted_aloha, bernoulli or ideal."""
    tau: float = 0.1
    """Transmission time τ (a whole number of steps of dt)."""
    dt: float = 0.01
    """Decision period dt."""
    slot: float | None = None
    """TDMA slot length (None: τ)."""
    loss_prob: float = 0.1
    """Loss probability of the bernoulli channel."""
    comm_cost: float = 0.0
    """Communication penalty λ >= 0 per transmission started (sets the learned policy's load)."""
    max_cycles: int = 2000
    """Episode length in steps; all copies truncate together (then SB3 bootstraps from the value function)."""

    # ---- the run
    n_copies: int = 64
    """Copies R of the system stepped together; PPO sees R·N sub-environments."""
    total_timesteps: int = 2_000_000
    """Training budget in agent-steps (SB3 timesteps: one per sub-environment per step)."""
    seed: int = 0
    """Seed of everything: the environment's streams, torch, and SB3's sampling."""
    output_dir: str = "runs/train"
    """Run folder (config, TensorBoard logs, checkpoints, final model)."""
    resume: bool = False
    """Continue the run in output_dir from its latest checkpoint (model, VecNormalize stats, num_timesteps)."""
    checkpoint_every: int = 1_000_000
    """Save a checkpoint after every this many agent-steps (0: only at the end and on interruption)."""
    keep_checkpoints: int = 2
    """Number of most recent checkpoints kept on disk."""
    progress_bar: bool = True
    """Show a tqdm progress bar."""
    torch_threads: int = 2
    """torch.set_num_threads: on an idle 2-core machine 2 threads trained ~10 % faster than 1 (42.6k/43.9k vs
    36.8k/40.5k agent-steps/s, 64 copies); use 1 when other jobs share the cores."""

    # ---- the learner
    algo: str = "ppo"
    """Algorithm: ppo or a2c."""
    net_arch: tuple[int, ...] = (64, 64)
    """Hidden layer sizes of the policy and of the value network (tanh activations)."""
    learning_rate: float = 3e-4
    """Adam (PPO) / RMSprop (A2C) learning rate."""
    n_steps: int = 64
    """Steps per sub-environment per rollout (a rollout has n_steps·R·N agent-steps)."""
    batch_size: int = 2048
    """PPO minibatch size (agent-steps)."""
    n_epochs: int = 4
    """PPO epochs over each rollout."""
    gamma: float = 0.99
    """Discount factor per step (horizon about dt/(1−γ) time units)."""
    gae_lambda: float = 0.95
    """GAE λ."""
    clip_range: float = 0.2
    """PPO clipping parameter."""
    ent_coef: float = 0.0
    """Entropy bonus coefficient."""
    vf_coef: float = 0.5
    """Value loss coefficient."""
    max_grad_norm: float = 0.5
    """Gradient clipping norm."""
    features: str = "bounded"
    """What the network sees (cnet_env.vec_env.feature_map): raw (the observation), folded (|e|, sign(e)·e_step_start:
    the problem is symmetric under e → −e), bounded (folded, time since start clipped at time_cap, time since
    arrival replaced by a lost-packet flag, so no input can leave the training range), clipped (folded, both clocks
    clipped at time_cap)."""
    time_cap: float | None = None
    """Clipping bound of the clocks for features=bounded/clipped (None: 20·τ)."""
    norm_obs: bool = True
    """Normalise observations with VecNormalize's running statistics."""
    norm_reward: bool = True
    """Normalise rewards by VecNormalize's running return standard deviation."""
    reward_scale: float | None = None
    """Multiply rewards by this before VecNormalize (None: 1/(τN(N−1)dt), so a step's reward is about the
    normalised cost rate; matters only without norm_reward)."""
    init_transmit_prob: float | None = 0.01
    """Initial probability of transmitting per agent per step, set through the action layer's bias (None: SB3's
    default 0.5, which floods the channel at the start)."""

    # ---- evaluation at the end
    eval_after: bool = True
    """Evaluate the final policy with cnet_env.evaluation.evaluate and write final/evaluation.json."""
    eval_copies: int = 64
    """Copies used by that evaluation."""
    eval_rel_stderr: float = 0.01
    """Target relative standard error of that evaluation."""

    def __post_init__(self) -> None:
        if self.features not in FEATURE_MAPS:
            raise ValueError(f"features must be one of {FEATURE_MAPS}, got {self.features!r}")
        if self.time_cap is not None and not self.time_cap > 0:
            raise ValueError(f"time_cap must be > 0 or None, got {self.time_cap}")
        if self.algo not in ALGOS:
            raise ValueError(f"algo must be one of {ALGOS}, got {self.algo!r}")
        for name in ("n_copies", "total_timesteps", "n_steps", "batch_size", "n_epochs", "keep_checkpoints", "torch_threads",
                     "eval_copies"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.checkpoint_every < 0:
            raise ValueError(f"checkpoint_every must be >= 0, got {self.checkpoint_every}")
        if not self.net_arch or any(size < 1 for size in self.net_arch):
            raise ValueError(f"net_arch must be one or more positive layer sizes, got {self.net_arch}")
        if not 0.0 < self.gamma <= 1.0:
            raise ValueError(f"gamma must be in (0, 1], got {self.gamma}")
        if self.init_transmit_prob is not None and not 0.0 < self.init_transmit_prob < 1.0:
            raise ValueError(f"init_transmit_prob must be in (0, 1) or None, got {self.init_transmit_prob}")
        if self.reward_scale is not None and not self.reward_scale > 0:
            raise ValueError(f"reward_scale must be > 0 or None, got {self.reward_scale}")
        self.net_arch = tuple(int(size) for size in self.net_arch)
        self.env_config()  # validate the system's fields now

    def env_kwargs(self) -> dict[str, Any]:
        """Keyword arguments of :class:`~cnet_env.config.ConsensusConfig` (and ConsensusVecEnv)."""
        return {name: getattr(self, name) for name in
                ("n_agents", "mac", "tau", "dt", "slot", "loss_prob", "comm_cost", "max_cycles")}

    def env_config(self) -> ConsensusConfig:
        """The validated :class:`~cnet_env.config.ConsensusConfig` of the system."""
        return ConsensusConfig.from_kwargs(**self.env_kwargs())

    def effective_reward_scale(self) -> float:
        """``reward_scale``, or 1/(τN(N−1)dt) where it is None."""
        if self.reward_scale is not None:
            return float(self.reward_scale)
        return 1.0 / (self.tau * self.n_agents * (self.n_agents - 1) * self.dt)

    def to_json(self) -> dict[str, Any]:
        """A JSON-ready dict of the fields."""
        out = dataclasses.asdict(self)
        out["net_arch"] = list(self.net_arch)
        return out

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> TrainConfig:
        """Rebuild from :meth:`to_json` output (unknown keys are an error)."""
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - names)
        if unknown:
            raise ValueError(f"unknown TrainConfig field(s) {unknown}")
        data = dict(data)
        if "net_arch" in data:
            data["net_arch"] = tuple(data["net_arch"])
        return cls(**data)


# ======================================================================================== command line
def field_docs(cls: type) -> dict[str, str]:
    """The docstring written under each field of a dataclass (read from its source, as tyro does).

    :param cls: the dataclass
    :return: ``{field name: docstring}``
    """
    tree = ast.parse(inspect.getsource(cls))
    body = tree.body[0].body  # type: ignore[attr-defined]
    docs: dict[str, str] = {}
    for node, following in zip(body, body[1:]):
        if (isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name)
                and isinstance(following, ast.Expr) and isinstance(following.value, ast.Constant)
                and isinstance(following.value.value, str)):
            docs[node.target.id] = " ".join(following.value.value.split())
    return docs


def _optional(kind: Any) -> tuple[Any, bool]:
    """``(inner type, True)`` for ``X | None``, else ``(kind, False)``."""
    args = typing.get_args(kind)
    if (typing.get_origin(kind) in (typing.Union, types.UnionType)) and type(None) in args:
        inner = [a for a in args if a is not type(None)]
        return inner[0], True
    return kind, False


def _parse_optional(inner: type):
    def parse(text: str):
        return None if text.lower() == "none" else inner(text)

    parse.__name__ = f"{inner.__name__}_or_none"
    return parse


def build_parser(cls: type = TrainConfig, description: str | None = None) -> argparse.ArgumentParser:
    """An argparse parser with one ``--field-name`` option per field of ``cls``, defaults suppressed.

    Only the options given on the command line appear in the parsed namespace, so a resumed run can tell
    explicit overrides from defaults.

    :param cls: the config dataclass
    :param description: the parser's description
    :return: the parser
    """
    parser = argparse.ArgumentParser(description=description, argument_default=argparse.SUPPRESS,
                                     formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    docs = field_docs(cls)
    hints = typing.get_type_hints(cls)
    defaults = cls()
    for f in dataclasses.fields(cls):
        kind, optional = _optional(hints[f.name])
        flag = "--" + f.name.replace("_", "-")
        default = getattr(defaults, f.name)
        help_text = f"{docs.get(f.name, '')} (default: {default})".replace("%", "%%")
        if kind is bool:
            parser.add_argument(flag, action=argparse.BooleanOptionalAction, help=help_text)
        elif typing.get_origin(kind) is tuple:
            parser.add_argument(flag, type=typing.get_args(kind)[0], nargs="+", help=help_text)
        else:
            parser.add_argument(flag, type=_parse_optional(kind) if optional else kind, help=help_text)
    return parser


def parse_config(argv: list[str] | None = None) -> tuple[TrainConfig, set[str]]:
    """Parse the command line into a config.

    :param argv: arguments (default ``sys.argv[1:]``)
    :return: the config and the names of the fields given explicitly
    """
    namespace = build_parser(TrainConfig, __doc__.split("\n\n")[0]).parse_args(argv)
    given = vars(namespace)
    if "net_arch" in given:
        given["net_arch"] = tuple(given["net_arch"])
    return TrainConfig(**given), set(given)


# ======================================================================================== environment
class VecScaleReward(VecEnvWrapper):
    """Multiply rewards by a constant (the raw per-step rewards are of order τN(N−1)dt, tiny).

    :param venv: the VecEnv to wrap
    :param scale: the factor (> 0)
    """

    def __init__(self, venv: VecEnv, scale: float) -> None:
        super().__init__(venv)
        self.scale = np.float32(scale)

    def reset(self):
        """Reset the wrapped env."""
        return self.venv.reset()

    def step_wait(self):
        """Step the wrapped env and scale its rewards."""
        obs, rewards, dones, infos = self.venv.step_wait()
        return obs, rewards * self.scale, dones, infos


class VecStepTimer(VecEnvWrapper):
    """Outermost wrapper: accumulates the wall time of the whole environment stack's steps and resets.

    :param venv: the VecEnv stack to time
    """

    def __init__(self, venv: VecEnv) -> None:
        super().__init__(venv)
        self.seconds = 0.0

    def reset(self):
        """Reset the stack (timed)."""
        started = time.perf_counter()
        obs = self.venv.reset()
        self.seconds += time.perf_counter() - started
        return obs

    def step_wait(self):
        """Step the stack (timed)."""
        started = time.perf_counter()
        out = self.venv.step_wait()
        self.seconds += time.perf_counter() - started
        return out


def make_env(cfg: TrainConfig) -> tuple[ConsensusVecEnv, VecNormalize]:
    """Build the training environment stack (without the outer :class:`VecStepTimer`).

    :param cfg: the run's config
    :return: ``(raw ConsensusVecEnv, VecNormalize at the top of the stack)``
    """
    raw = ConsensusVecEnv(cfg.n_copies, **cfg.env_kwargs())
    monitored = VecMonitor(raw)
    transform = feature_map(cfg.features, raw.config, cfg.time_cap)
    featured = monitored if transform is None else VecObsTransform(monitored, transform)
    scaled = VecScaleReward(featured, cfg.effective_reward_scale())
    normalized = VecNormalize(scaled, norm_obs=cfg.norm_obs, norm_reward=cfg.norm_reward, gamma=cfg.gamma)
    return raw, normalized


# ======================================================================================== checkpoints
def _write_json(path: Path, data: Any) -> None:
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(data, indent=2, default=float))
    os.replace(tmp, path)


def save_snapshot(folder: Path, model, vec_normalize, progress: dict[str, Any]) -> Path:
    """Save model, VecNormalize statistics and a progress JSON into ``folder``, atomically.

    Everything is written into a temporary sibling folder which is then renamed, so an interruption never
    leaves a half-written snapshot under the final name.

    :param folder: destination
    :param model: the SB3 model
    :param vec_normalize: its VecNormalize wrapper
    :param progress: JSON-ready progress record (num_timesteps, wall time, …)
    :return: ``folder``
    """
    folder.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=folder.name + ".", dir=folder.parent))
    model.save(tmp / "model.zip")
    vec_normalize.save(str(tmp / "vecnormalize.pkl"))
    _write_json(tmp / "progress.json", progress)
    if folder.exists():
        shutil.rmtree(folder)
    os.replace(tmp, folder)
    return folder


def latest_checkpoint(run_dir: Path) -> Path | None:
    """The newest complete checkpoint of a run (``checkpoints/latest.json``), or None."""
    pointer = run_dir / "checkpoints" / "latest.json"
    if not pointer.exists():
        return None
    folder = run_dir / "checkpoints" / json.loads(pointer.read_text())["folder"]
    return folder if (folder / "model.zip").exists() else None


def _save_checkpoint(run_dir: Path, model, vec_normalize, progress: dict[str, Any], keep: int) -> Path:
    checkpoints = run_dir / "checkpoints"
    folder = save_snapshot(checkpoints / f"step_{progress['num_timesteps']:012d}", model, vec_normalize, progress)
    _write_json(checkpoints / "latest.json", {"folder": folder.name, "num_timesteps": progress["num_timesteps"]})
    old = sorted(p for p in checkpoints.glob("step_*") if p.is_dir() and p != folder)
    for stale in old[: max(0, len(old) - (keep - 1))]:
        shutil.rmtree(stale, ignore_errors=True)
    return folder


# ======================================================================================== callbacks
class TrainingMonitor(BaseCallback):
    """Times rollouts and updates, logs the system's figures, saves checkpoints, stops on request.

    Checkpoints are taken at the start of a rollout, i.e. right after an update, so the saved weights have
    learned from exactly the ``num_timesteps`` steps recorded with them.

    :param cfg: the run's config
    :param run_dir: the run folder
    :param raw_env: the ConsensusVecEnv (for its tallies and its step timer)
    :param vec_normalize: the VecNormalize wrapper saved with each checkpoint
    :param previous_wall_s: wall time of earlier sessions of this run
    """

    def __init__(self, cfg: TrainConfig, run_dir: Path, raw_env: ConsensusVecEnv, vec_normalize: VecNormalize,
                 previous_wall_s: float = 0.0) -> None:
        super().__init__()
        self.cfg, self.run_dir, self.raw_env, self.vec_normalize = cfg, run_dir, raw_env, vec_normalize
        self.previous_wall_s = previous_wall_s
        self.started = time.perf_counter()
        self.stop_requested = False
        self.steps_at_rollout_start = 0
        self.last_checkpoint = 0
        self.rollout_s = 0.0
        self.update_s = 0.0
        self._mark = 0.0

    def _on_training_start(self) -> None:
        self.steps_at_rollout_start = self.last_checkpoint = self.model.num_timesteps
        self._mark = time.perf_counter()

    def _on_rollout_start(self) -> None:
        now = time.perf_counter()
        self.update_s += now - self._mark
        self._mark = now
        self.steps_at_rollout_start = self.model.num_timesteps
        every = self.cfg.checkpoint_every
        if every and self.model.num_timesteps - self.last_checkpoint >= every:
            self.save()

    def _on_rollout_end(self) -> None:
        now = time.perf_counter()
        self.rollout_s += now - self._mark
        self._mark = now
        for key, value in self.raw_env.pop_stats().items():
            if key != "steps":
                self.logger.record(f"cnet/{key}", value)
        total = self.rollout_s + self.update_s
        if total > 0:
            self.logger.record("time/env_share", self.raw_env.step_seconds / total)
            self.logger.record("time/rollout_share", self.rollout_s / total)

    def _on_step(self) -> bool:
        return not self.stop_requested

    def _on_training_end(self) -> None:
        if not self.stop_requested:  # the last update is not followed by a rollout start
            self.update_s += time.perf_counter() - self._mark

    def save(self, num_timesteps: int | None = None) -> Path:
        """Write a checkpoint (at ``num_timesteps``, default the model's count) and update ``latest.json``."""
        steps = self.model.num_timesteps if num_timesteps is None else num_timesteps
        progress = {"num_timesteps": int(steps), "total_timesteps": self.cfg.total_timesteps,
                    "wall_s": self.previous_wall_s + time.perf_counter() - self.started}
        self.last_checkpoint = steps
        return _save_checkpoint(self.run_dir, self.model, self.vec_normalize, progress, self.cfg.keep_checkpoints)


class TqdmProgress(BaseCallback):
    """A tqdm bar over agent-steps (SB3's own bar also needs ``rich``, which is not a dependency here).

    :param total_timesteps: the run's whole budget (a resumed run starts the bar where it stopped)
    """

    def __init__(self, total_timesteps: int) -> None:
        super().__init__()
        self.total_timesteps = total_timesteps

    def _on_training_start(self) -> None:
        from tqdm.auto import tqdm

        self.bar = tqdm(total=self.total_timesteps, initial=self.model.num_timesteps, unit="step", unit_scale=True,
                        mininterval=2.0, dynamic_ncols=True)

    def _on_step(self) -> bool:
        self.bar.update(self.training_env.num_envs)
        return True

    def _on_training_end(self) -> None:
        self.bar.close()


def _transmit_bias(model, probability: float) -> None:
    """Set the action layer's bias so that the initial policy transmits with ``probability`` per step."""
    with torch.no_grad():
        bias = model.policy.action_net.bias
        bias.zero_()
        bias[1] = math.log(probability / (1.0 - probability))


# ======================================================================================== training
def train(cfg: TrainConfig) -> dict[str, Any]:
    """Train (or resume) one run; return its summary (also written to ``summary.json``).

    :param cfg: the run's config
    :return: the summary: num_timesteps, wall and env times, the env's share, the final evaluation if any
    """
    run_dir = Path(cfg.output_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    torch.set_num_threads(cfg.torch_threads)
    algo_class = {"ppo": PPO, "a2c": A2C}[cfg.algo]

    # ---- resume or start: the config on disk is the run's identity
    checkpoint = latest_checkpoint(run_dir) if cfg.resume else None
    config_path = run_dir / "config.json"
    if cfg.resume and checkpoint is None:
        raise FileNotFoundError(f"--resume: no checkpoint under {run_dir / 'checkpoints'}")
    if cfg.resume:
        saved = TrainConfig.from_json(json.loads(config_path.read_text())["train"])
        changed = sorted(f.name for f in dataclasses.fields(TrainConfig)
                         if f.name not in RESUMABLE_FIELDS and getattr(cfg, f.name) != getattr(saved, f.name))
        if changed:
            raise ValueError(f"resume: {changed} differ from the saved run's config; only {sorted(RESUMABLE_FIELDS)} "
                             "may change")
    if not cfg.resume and (run_dir / "checkpoints").exists():
        raise FileExistsError(f"{run_dir} already holds a run; pass --resume to continue it or choose another output_dir")
    _write_json(config_path, {"train": cfg.to_json(), "env": dataclasses.asdict(cfg.env_config())})

    # ---- environment
    raw_env, vec_normalize = make_env(cfg)

    # ---- seeding (the one place): SB3 seeds python/numpy/torch (its action sampling) and calls env.seed,
    # from which the core spawns one stream per copy. A resumed run continues with a seed derived from
    # (seed, num_timesteps), so its new episodes are reproducible and differ from those already seen.
    if checkpoint is None:
        policy_kwargs = {"net_arch": {"pi": list(cfg.net_arch), "vf": list(cfg.net_arch)}}
        common = dict(learning_rate=cfg.learning_rate, n_steps=cfg.n_steps, gamma=cfg.gamma,
                      gae_lambda=cfg.gae_lambda, ent_coef=cfg.ent_coef, vf_coef=cfg.vf_coef,
                      max_grad_norm=cfg.max_grad_norm, policy_kwargs=policy_kwargs,
                      tensorboard_log=str(run_dir / "tb"), seed=cfg.seed, device="cpu", verbose=0)
        if cfg.algo == "ppo":
            common.update(batch_size=cfg.batch_size, n_epochs=cfg.n_epochs, clip_range=cfg.clip_range)
        timer = VecStepTimer(vec_normalize)
        model = algo_class("MlpPolicy", timer, **common)
        if cfg.init_transmit_prob is not None:
            _transmit_bias(model, cfg.init_transmit_prob)
        previous_wall = 0.0
    else:
        vec_normalize = VecNormalize.load(str(checkpoint / "vecnormalize.pkl"), vec_normalize.venv)
        timer = VecStepTimer(vec_normalize)
        model = algo_class.load(checkpoint / "model.zip", env=timer, device="cpu",
                                tensorboard_log=str(run_dir / "tb"))
        progress = json.loads((checkpoint / "progress.json").read_text())
        if model.num_timesteps != progress["num_timesteps"]:
            raise RuntimeError(f"checkpoint {checkpoint}: model has {model.num_timesteps} steps, progress.json says "
                               f"{progress['num_timesteps']}")
        resume_seed = int(np.random.SeedSequence([cfg.seed, model.num_timesteps]).generate_state(1)[0])
        model.set_random_seed(resume_seed)
        previous_wall = float(progress.get("wall_s", 0.0))

    # ---- learn, with a graceful stop on SIGINT/SIGTERM
    monitor = TrainingMonitor(cfg, run_dir, raw_env, vec_normalize, previous_wall)
    callbacks = [monitor, TqdmProgress(cfg.total_timesteps)] if cfg.progress_bar else [monitor]

    def request_stop(signum, frame):  # noqa: ARG001
        monitor.stop_requested = True

    handlers = {sig: signal.signal(sig, request_stop) for sig in (signal.SIGINT, signal.SIGTERM)}
    start_steps = model.num_timesteps
    remaining = max(0, cfg.total_timesteps - start_steps)
    started = time.perf_counter()
    try:
        if remaining:
            model.learn(total_timesteps=remaining, callback=callbacks, reset_num_timesteps=checkpoint is None,
                        tb_log_name="run")
    finally:
        for sig, handler in handlers.items():
            signal.signal(sig, handler)
    wall = time.perf_counter() - started

    if monitor.stop_requested:
        # the weights have learned only from the steps before the interrupted rollout
        model.num_timesteps = monitor.steps_at_rollout_start
        folder = monitor.save(monitor.steps_at_rollout_start)
        print(f"interrupted: checkpoint {folder} at {model.num_timesteps} steps; rerun with --resume", file=sys.stderr)
        return {"interrupted": True, "num_timesteps": model.num_timesteps, "checkpoint": str(folder)}

    # ---- final model, summary, evaluation
    progress = {"num_timesteps": int(model.num_timesteps), "total_timesteps": cfg.total_timesteps,
                "wall_s": previous_wall + wall}
    save_snapshot(run_dir / "final", model, vec_normalize, progress)
    latest = latest_checkpoint(run_dir)
    if latest is None or json.loads((latest / "progress.json").read_text())["num_timesteps"] != model.num_timesteps:
        # also a checkpoint, so that a later --resume with a larger budget continues from here
        _save_checkpoint(run_dir, model, vec_normalize, progress, cfg.keep_checkpoints)
    learn_s = monitor.rollout_s + monitor.update_s
    summary: dict[str, Any] = {
        "num_timesteps": int(model.num_timesteps),
        "wall_s_this_session": wall,
        "wall_s_total": previous_wall + wall,
        "rollout_s": monitor.rollout_s,
        "update_s": monitor.update_s,
        "env_step_s": raw_env.step_seconds,
        "env_share_of_learn": raw_env.step_seconds / learn_s if learn_s else float("nan"),
        "env_stack_step_s": timer.seconds,
        "env_stack_share_of_learn": timer.seconds / learn_s if learn_s else float("nan"),
        "agent_steps_per_s": (model.num_timesteps - start_steps) / wall if wall else float("nan"),
        "torch_threads": cfg.torch_threads,
    }
    if cfg.eval_after:
        from training.evaluate import evaluate_run

        result = evaluate_run(run_dir, which="final", n_copies=cfg.eval_copies, rel_stderr=cfg.eval_rel_stderr,
                              seed=cfg.seed + 1, max_steps=200_000)
        _write_json(run_dir / "final" / "evaluation.json", result)
        summary["evaluation"] = result
    _write_json(run_dir / "summary.json", summary)
    return summary


def main(argv: list[str] | None = None) -> dict[str, Any]:
    """Command-line entry point: parse, merge with a saved config when resuming, train.

    :param argv: arguments (default ``sys.argv[1:]``)
    :return: the run's summary
    """
    cfg, given = parse_config(argv)
    if cfg.resume:
        config_path = Path(cfg.output_dir) / "config.json"
        if not config_path.exists():
            raise FileNotFoundError(f"--resume: no {config_path}")
        saved = TrainConfig.from_json(json.loads(config_path.read_text())["train"])
        cfg = dataclasses.replace(saved, **{name: getattr(cfg, name) for name in given})
    summary = train(cfg)
    print(json.dumps({k: v for k, v in summary.items() if k != "evaluation"}, indent=2, default=float))
    if "evaluation" in summary:
        print(json.dumps(summary["evaluation"], indent=2, default=float))
    return summary


if __name__ == "__main__":
    main()
