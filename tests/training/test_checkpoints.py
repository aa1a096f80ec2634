"""training.checkpoints' typed views of SB3 objects: a space's shape and VecNormalize's observation statistics,
refused with a TypeError where they do not exist (a Dict space: no shape, statistics per key)."""

from __future__ import annotations

import types

import numpy as np
import pytest

pytest.importorskip("stable_baselines3")

from gymnasium import spaces  # noqa: E402
from stable_baselines3.common.running_mean_std import RunningMeanStd  # noqa: E402

from training.checkpoints import obs_statistics, space_shape  # noqa: E402


def test_space_shape() -> None:
    assert space_shape(spaces.Box(-1.0, 1.0, (7,), np.float32)) == (7,)
    with pytest.raises(TypeError, match="Dict space has no shape"):
        space_shape(spaces.Dict({"a": spaces.Discrete(2)}))


def test_obs_statistics() -> None:
    stats = RunningMeanStd(shape=(3,))
    assert obs_statistics(types.SimpleNamespace(obs_rms=stats)) is stats  # type: ignore[arg-type]
    with pytest.raises(TypeError, match="per key"):
        obs_statistics(types.SimpleNamespace(obs_rms={"a": stats}))  # type: ignore[arg-type]
