"""What a BenchMARL-trained network sees and is rewarded with (no BenchMARL import: the scorer of a trained run,
``training.benchmarl_scorer``, reads these too, in any venv).

:func:`policy_features` is the network's input, :func:`reward_scale` the reward's unit; the BenchMARL task
(:mod:`cnet_env.envs.benchmarl_task`) applies both as TorchRL transforms, and the scorer applies the same
function to the raw observations of :func:`cnet_env.evaluation.evaluate`.
"""

from __future__ import annotations

import numpy as np

from cnet_env.envs.vec_env import bounded_features
from cnet_env.sim.config import ConsensusConfig
from cnet_env.sim.core import OBS_ACCESS_WAIT, OBS_TIME_SINCE_START

#: Clipping bound of the ``time_since_start`` clock in the features, in units of τ (``bounded_features``' default).
TIME_CAP_TAUS = 20.0


def reward_scale(config: ConsensusConfig) -> float:
    """1/(τ·tr L·dt): a step's reward −cost in units of the normalised cost rate (``training.train``'s default
    ``reward_scale``).

    :param config: the system
    :return: the factor
    """
    return 1.0 / (config.topology.cost_normalization(config.tau) * config.dt)


def policy_features(obs: np.ndarray, config: ConsensusConfig) -> np.ndarray:
    """The network's input for raw observations ``(..., OBS_DIM)``: :func:`~cnet_env.envs.vec_env.bounded_features`
    (time cap :data:`TIME_CAP_TAUS`·τ) with ``time_since_start`` and ``access_wait`` in units of τ, so that every
    input is of order one.

    :param obs: raw observations
    :param config: the system
    :return: float32 features of the same shape
    """
    out = bounded_features(obs, config, TIME_CAP_TAUS * config.tau)
    out[..., OBS_TIME_SINCE_START] /= np.float32(config.tau)
    out[..., OBS_ACCESS_WAIT] /= np.float32(config.tau)
    return out
