"""The learner settings that the SB3 trainer (:mod:`training.train`) and the RLlib one (:mod:`training.rllib`)
share: one declaration, so the two read the same flags the same way."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass
class LearnerSettings:
    """PPO settings and the observation choices common to both trainers (a base of their configs)."""

    net_arch: tuple[int, ...] = (64, 64)
    """Hidden layer sizes of the policy and of the value network (tanh activations)."""
    learning_rate: float = 3e-4
    """Learning rate (Adam; RMSprop for SB3's A2C)."""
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
    """Gradient clipping norm (global)."""
    features: str = "bounded"
    """What the network sees (cnet_env.vec_env.feature_map): raw (the observation), folded (|e|, sign(e)·e_step_start:
    the problem is symmetric under e → −e), bounded (folded, time since start clipped at time_cap, time since
    arrival replaced by a lost-packet flag, so no input can leave the training range), clipped (folded, both clocks
    clipped at time_cap)."""
    time_cap: float | None = None
    """Clipping bound of the clocks for features=bounded/clipped (None: 20·τ)."""
    norm_obs: bool = True
    """Normalise observations with running statistics (shared by all agents)."""
    init_transmit_prob: float | None = 0.01
    """Initial probability of transmitting per agent per step, set through the action layer's bias (None: the
    library's default initialisation, about 0.5, which floods the channel at the start)."""

    def check_learner(self) -> None:
        """Validate these fields (called by the subclasses' ``__post_init__``).

        :raises ValueError: naming the field and its allowed range
        """
        from cnet_env.vec_env import FEATURE_MAPS

        if self.features not in FEATURE_MAPS:
            raise ValueError(f"features must be one of {FEATURE_MAPS}, got {self.features!r}")
        if self.time_cap is not None and not self.time_cap > 0:
            raise ValueError(f"time_cap must be > 0 or None, got {self.time_cap}")
        if not self.net_arch or any(size < 1 for size in self.net_arch):
            raise ValueError(f"net_arch must be one or more positive layer sizes, got {self.net_arch}")
        if not 0.0 < self.gamma <= 1.0:
            raise ValueError(f"gamma must be in (0, 1], got {self.gamma}")
        if self.init_transmit_prob is not None and not 0.0 < self.init_transmit_prob < 1.0:
            raise ValueError(f"init_transmit_prob must be in (0, 1) or None, got {self.init_transmit_prob}")
        self.net_arch = tuple(int(size) for size in self.net_arch)


@dataclass
class RunSettings:
    """How a training run is kept on disk and run on this machine, common to both trainers (a base of their
    configs)."""

    resume: bool = False
    """Continue the run in output_dir from its latest checkpoint (the model, its statistics and its counters)."""
    overwrite: bool = False
    """Delete the run already in output_dir and start a new one (without it, such a folder is refused)."""
    keep_checkpoints: int = 2
    """Number of most recent checkpoints kept on disk."""
    progress_bar: bool = True
    """Show tqdm progress bars (training, final evaluation) on stderr."""
    torch_threads: int = 2
    """torch.set_num_threads of the learner: on an idle 2-core machine 2 threads trained SB3's PPO ~10 % faster than
    1 (42.6k/43.9k vs 36.8k/40.5k agent-steps/s, 64 copies); use 1 when other jobs share the cores."""
    eval_copies: int = 64
    """Copies used by the final evaluation (cnet_env.evaluation.evaluate)."""
    eval_rel_stderr: float = 0.01
    """Target relative standard error of the final evaluation."""
    eval_max_steps: int = 200_000
    """Cap on the steps per copy of the final evaluation (a warning says when it stopped before its target)."""
