"""training.trained_run.logit_actions: the one decision rule of the learned policies (SB3, RLlib, BenchMARL)."""

from __future__ import annotations

import numpy as np

from training.trained_run import logit_actions


def test_deterministic_actions_threshold_the_margin_and_a_tie_waits() -> None:
    """Transmit where logit 1 − logit 0 exceeds the offset; a tie goes to 0 (wait), as torch.argmax does."""
    logits = np.array([[[0.0, 1.0], [1.0, 1.0], [2.0, 0.5]]])
    rng = np.random.default_rng(0)
    assert logit_actions(logits, True, rng).tolist() == [[True, False, False]]
    assert logit_actions(logits, True, rng, offset=0.5).tolist() == [[True, False, False]]
    assert logit_actions(logits, True, rng, offset=-1.6).tolist() == [[True, True, True]]


def test_sampled_actions_transmit_with_the_sigmoid_of_the_margin() -> None:
    """Over 200 000 draws at margin 1 the share of transmissions is sigmoid(1) = 0.7311 within 5 standard errors
    (σ = √(p(1 − p)/n) ≈ 0.001; seed fixed)."""
    n = 200_000
    logits = np.zeros((n, 1, 2))
    logits[..., 1] = 1.0
    share = logit_actions(logits, False, np.random.default_rng(3)).mean()
    p = 1.0 / (1.0 + np.exp(-1.0))
    assert abs(share - p) < 5 * np.sqrt(p * (1 - p) / n)
