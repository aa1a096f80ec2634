"""The one typed set of evaluation options (cnet_env.experiments.references.EvalOptions): checked at construction
with the package's range-check wording, normalised, and passed on unchanged by the references."""

from __future__ import annotations

import numpy as np
import pytest

from cnet_env.experiments import cli
from cnet_env.experiments.references import EvalOptions


@pytest.mark.parametrize("field, value, error, message", [
    ("n_copies", 1, ValueError, r"n_copies must be an integer >= 2, got 1"),
    ("n_copies", 2.5, TypeError, r"n_copies must be an integer"),
    ("rel_stderr", 0.0, ValueError, r"rel_stderr must be > 0, got 0.0"),
    ("rel_stderr", float("nan"), ValueError, r"rel_stderr must be"),
    ("seed", -1, ValueError, r"seed must be an integer >= 0, got -1"),
    ("seed", "3", TypeError, r"seed must be an integer"),
    ("max_steps", 0, ValueError, r"max_steps must be an integer >= 1, got 0"),
    ("progress", 1, TypeError, r"progress must be a bool, got int 1"),
    ("prog", None, TypeError, r"prog must be a str, got NoneType None"),
])
def test_a_bad_option_is_refused_by_name(field: str, value: object, error: type[Exception], message: str) -> None:
    """Each field out of its range raises at construction, naming the field and what is allowed."""
    with pytest.raises(error, match=message):
        EvalOptions(**{field: value})  # type: ignore[arg-type]


def test_options_are_normalised_frozen_and_take_a_seed_sequence() -> None:
    """numpy integers become ints (so equal options compare equal), a SeedSequence is kept as the seed, and the
    object is immutable (a default shared by every call cannot be changed by one of them)."""
    options = EvalOptions(n_copies=np.int64(16), rel_stderr=np.float32(0.5), seed=np.int64(3), max_steps=np.int32(9))
    assert options == EvalOptions(n_copies=16, rel_stderr=0.5, seed=3, max_steps=9)
    assert type(options.n_copies) is int and type(options.seed) is int and type(options.rel_stderr) is float
    sequence = np.random.SeedSequence(7)
    assert EvalOptions(seed=sequence).seed is sequence
    with pytest.raises(AttributeError):
        options.n_copies = 4  # type: ignore[misc]


@pytest.mark.parametrize("values, flags, line", [
    ({"n_copies": 1}, None, "p: error: --n-copies must be an integer >= 2, got 1"),
    ({"rel_stderr": float("nan")}, None, "p: error: --rel-stderr must be finite, got nan"),
    ({"n_copies": 1}, {"n_copies": "--sweep-eval-copies"},
     "p: error: --sweep-eval-copies must be an integer >= 2, got 1"),
    ({"max_steps": 0, "prog": "q"}, None, "p: error: --max-steps must be an integer >= 1, got 0"),
])
def test_a_command_line_builds_the_options_or_exits_naming_its_flag(values: dict, flags: dict | None, line: str,
                                                                    capsys: pytest.CaptureFixture[str]) -> None:
    """cnet_env.experiments.cli.build_or_exit: the options' own check, worded with the option a user typed, as a
    one-line usage error with status 2 (no traceback); valid values give the options themselves."""
    with pytest.raises(SystemExit) as info:
        cli.build_or_exit("p", EvalOptions, flags, **values)
    assert info.value.code == 2
    assert [text for text in capsys.readouterr().err.splitlines() if not text.startswith("usage:")] == [line]
    assert cli.build_or_exit("p", EvalOptions, None, n_copies=4, prog="p") == EvalOptions(n_copies=4, prog="p")
