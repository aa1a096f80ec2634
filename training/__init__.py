"""Learned triggers: training shared policies with Stable-Baselines3 on the batched core.

* :mod:`training.train`: PPO/A2C training (``python -m training.train --help``); its config,
  :class:`~training.train_config.TrainConfig`, is :mod:`training.train_config`'s;
* :mod:`training.checkpoints`: the files of a run folder (snapshots, checkpoints) and reading them back;
* :mod:`training.evaluate`: scoring a trained run (SB3's or RLlib's, one record) with the same
  :func:`cnet_env.evaluation.evaluate` as the baselines, and SB3 ``predict`` adapters for the baselines;
* :mod:`training.rllib` (needs Ray): the same training with RLlib, split into :mod:`training.rllib_config`,
  :mod:`training.rllib_env`, :mod:`training.rllib_scorer` and the trainer itself;
* :mod:`training.sweep`: one run per communication penalty λ, tracing the learned cost–load curve;
* :mod:`training.plot`: the cost-versus-load plane with learned points, simulated baselines and theory.

Every command line is built by :mod:`cnet_env.experiments.cli` from a dataclass of options.
"""
