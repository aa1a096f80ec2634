"""The RL faces of the simulator: PettingZoo, Gymnasium, Stable-Baselines3's VecEnv, TorchRL, and rendering.

* :mod:`cnet_env.envs.pettingzoo_env`: the PettingZoo parallel and AEC environments (``cnet_env.parallel_env``,
  ``cnet_env.env``, ``cnet_env.raw_env``);
* :mod:`cnet_env.envs.gym_env`: the centralised Gymnasium view (``gymnasium.make("cnet_env:cnet_env/Consensus-v0")``);
* :mod:`cnet_env.envs.vec_env`: one batched core as an SB3 ``VecEnv`` (needs ``stable-baselines3``);
* :mod:`cnet_env.envs.torchrl_env`: one batched core as a TorchRL ``EnvBase`` (needs the ``[torchrl]`` extra);
* :mod:`cnet_env.envs.render`: text and matplotlib rendering of one copy.

Layer 3 of :mod:`cnet_env`.
"""
