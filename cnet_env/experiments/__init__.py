"""Experiments: the command lines' shared options, the cost-versus-load points, references at a load, backends.

* :mod:`cnet_env.experiments.cli`: what every command line shares (tyro options, JSON output, progress);
* :mod:`cnet_env.experiments.sweeps`: points of the paper's cost-versus-load plane and the matching theory;
* :mod:`cnet_env.experiments.references`: the reference policies tuned to a load (``python -m
  cnet_env.experiments.references``);
* :mod:`cnet_env.experiments.backends`: independent tasks on local processes or a Ray cluster, with retries.

Layer: the top of the package; it may import every other layer, and none imports it.
"""
