"""Learned triggers: trainers of shared policies and rules on the batched core (SB3, the batched PPO, the search, the
generalist, RLlib, BenchMARL), scoring a trained run as the baselines are scored, and the shipped triggers.

Every command line is built by :mod:`cnet_env.experiments.cli` from a dataclass of options; docs/learned-triggers.md
("The scripts") says what each module does.
"""
