"""The range checks of every configuration and parameter: those of :mod:`cnet_env.theory.checks` (one helper per
kind of number, one wording: ``tau must be > 0, got 0.0``), at the path the simulator's layer and the trainers
import them from."""

from __future__ import annotations

from cnet_env.theory.checks import bounds, check_integer, check_real, check_reals, interval

__all__ = ["interval", "bounds", "check_real", "check_reals", "check_integer"]
