"""Benchmarks of cnet_env: every speed figure next to a reference measured in the same process.

Run everything with ``python -m benchmarks`` (``--quick`` for a smoke run, ``--only SECTION`` for one part,
``--json PATH`` for where the figures go; default ``results/benchmarks.json``). Sections:

* ``pettingzoo``: parallel steps/s of ``cnet_env.parallel_env`` vs a minimal hand-written ParallelEnv;
* ``core``: agent-steps/s of the batched :class:`~cnet_env.sim.core.ConsensusCore` vs the noise + xᵀLx floor;
* ``scaling``: the core over a grid of agents × copies;
* ``training``: SB3 PPO on the batched ``ConsensusVecEnv`` vs a ``DummyVecEnv`` of the Gymnasium view, and
  the share of wall time spent in the environment;
* ``reproduce``: wall time and widest confidence interval of ``python -m baselines.reproduce``.

``python -m benchmarks.profile_core`` profiles the core's step (not part of the default run).
"""
