"""The paper's baselines, evaluated and reproduced.

* ``python -m baselines.evaluate``: one baseline policy on one channel at one network load, simulated until the
  normalised cost is known to a target precision, printed next to the paper's matching formula;
* ``python -m baselines.reproduce``: the paper's Fig. 1 (normalised cost over load for TT/TDMA and ET/pure ALOHA,
  N ∈ {2, 3, 6, 12, 72}) with simulated points and 95 % confidence intervals, as PNG, PDF and CSV.

The policies live in :mod:`cnet_env.policies`, the parameter choices and theory per point in
:mod:`cnet_env.experiments.sweeps`.
"""
