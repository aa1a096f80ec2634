"""The range checks of every configuration and parameter: one helper per kind of number, one wording.

:class:`cnet_env.sim.config.ConsensusConfig`, the policies' parameters (:mod:`cnet_env.policies`) and the trainers'
configs (:mod:`training.hyperparameters`, :mod:`training.train_config`, :mod:`training.rllib_config`) all check
their numbers here, after parsing, so an out-of-range value is refused with the same kind of message wherever it
is given: the parameter's name, what is allowed, what was given::

    learning_rate must be a finite number in (0, inf), got nan      (wording="interval", the trainers' configs)
    tau must be > 0, got 0.0                                        (wording="bounds", the system and policies)
    n_agents must be an integer >= 2, got 1

A value of the wrong type (a bool, a string, ``None`` where it is not allowed) raises ``TypeError``; a number
outside the range (or not finite) raises ``ValueError``. The module imports nothing but the standard library.
"""

from __future__ import annotations

import math
import numbers
from typing import Any

__all__ = ["interval", "bounds", "WORDINGS", "check_real", "check_reals", "check_integer"]


def interval(low: float = -math.inf, high: float = math.inf, *, low_open: bool = False,
             high_open: bool = False) -> str:
    """The interval's text, e.g. ``(0, inf)``, ``[0, 1)`` (an infinite end is always open).

    :param low: the lower end
    :param high: the upper end
    :param low_open: exclude ``low``
    :param high_open: exclude ``high``
    :return: the interval in the usual notation
    """
    left = "(" if low_open or low == -math.inf else "["
    right = ")" if high_open or high == math.inf else "]"
    return f"{left}{low:g}, {high:g}{right}"


def bounds(low: float = -math.inf, high: float = math.inf, *, low_open: bool = False, high_open: bool = False) -> str:
    """The range's text as a bound where one end is infinite (``> 0``, ``>= 0``, ``< 1``), else as an interval
    (``in [0, 1)``); ``""`` for the whole line.

    :param low: the lower end
    :param high: the upper end
    :param low_open: exclude ``low``
    :param high_open: exclude ``high``
    :return: the range's text
    """
    if low == -math.inf and high == math.inf:
        return ""
    if high == math.inf:
        return f"{'>' if low_open else '>='} {low:g}"
    if low == -math.inf:
        return f"{'<' if high_open else '<='} {high:g}"
    return f"in {interval(low, high, low_open=low_open, high_open=high_open)}"


#: How :func:`check_real` words the allowed range: ``"interval"``, one sentence (``x must be a finite number in
#: (0, inf), got nan``: the trainers' configs); ``"bounds"``, the type, finiteness and range in turn (``x must be
#: a real number``, ``x must be finite``, ``x must be > 0``, ``x must be in [0, 1)``: the system's config and the
#: policies' parameters).
WORDINGS: tuple[str, ...] = ("interval", "bounds")


def check_real(name: str, value: Any, *, low: float = -math.inf, high: float = math.inf, low_open: bool = False,
               high_open: bool = False, optional: bool = False, wording: str = "interval") -> float | None:
    """Check that a parameter is a finite real number in a range (or ``None`` where that is allowed).

    :param name: the parameter, named in the message
    :param value: its value
    :param low: the range's lower end
    :param high: its upper end
    :param low_open: exclude ``low``
    :param high_open: exclude ``high``
    :param optional: ``None`` is allowed
    :param wording: how the message states the range (:data:`WORDINGS`)
    :return: the value as a float (``None`` stays ``None``)
    :raises TypeError: not a real number (a bool is not one), naming the parameter (and the range)
    :raises ValueError: not finite, or outside the range, naming the parameter and the range
    """
    if value is None and optional:
        return None
    if wording not in WORDINGS:
        raise ValueError(f"wording must be one of {WORDINGS}, got {wording!r}")
    either = " or None" if optional else ""
    if wording == "interval":
        allowed = f"a finite number in {interval(low, high, low_open=low_open, high_open=high_open)}{either}"
        kind = finite = allowed
    else:
        kind, finite = f"a real number{either}", "finite"
        allowed = bounds(low, high, low_open=low_open, high_open=high_open) or finite
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise TypeError(f"{name} must be {kind}, got {type(value).__name__} {value!r}")
    number = float(value)
    if not math.isfinite(number):
        raise ValueError(f"{name} must be {finite}, got {value!r}")
    if not ((number > low if low_open else number >= low) and (number < high if high_open else number <= high)):
        raise ValueError(f"{name} must be {allowed}, got {value!r}")
    return number


def check_integer(name: str, value: Any, *, low: int, high: int | None = None) -> int:
    """Check that a parameter is an integer in ``[low, high]``.

    :param name: the parameter, named in the message
    :param value: its value
    :param low: the smallest allowed value
    :param high: the largest (``None``: no bound)
    :return: the value as an int
    :raises TypeError: not an integer (a bool or a float is not one), naming the parameter and the range
    :raises ValueError: outside the range, naming the parameter and the range
    """
    allowed = f"an integer >= {low}" if high is None else f"an integer in [{low}, {high}]"
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        raise TypeError(f"{name} must be {allowed}, got {type(value).__name__} {value!r}")
    number = int(value)
    if number < low or (high is not None and number > high):
        raise ValueError(f"{name} must be {allowed}, got {value!r}")
    return number


def check_reals(name: str, value: Any, *, ndim: int = 1, wording: str = "bounds") -> list[Any]:
    """Check that a parameter is a list (nested ``ndim`` deep, rows of equal length) of finite real numbers, as
    :func:`check_real` checks one: a rule's parameters read from a JSON file, where ``true`` or a string must not
    pass as a number.

    :param name: the parameter, named in the message with the index of the bad entry (``log_factors[2]``)
    :param value: a list or tuple (nested), or an array (anything with ``tolist``, e.g. numpy's)
    :param ndim: how deep the lists nest (1: a vector, 2: a matrix)
    :param wording: as in :func:`check_real`
    :return: the values as (nested) lists of floats
    :raises TypeError: not a list at some depth, or an entry that is not a real number (a bool is not one)
    :raises ValueError: an entry that is not finite, or rows of different lengths
    """
    if hasattr(value, "tolist") and not isinstance(value, (list, tuple)):
        value = value.tolist()  # an array of bools gives bools, refused below
    if not isinstance(value, (list, tuple)):
        kind = "a list of " + "lists of " * (ndim - 1) + "real numbers"
        raise TypeError(f"{name} must be {kind}, got {type(value).__name__} {value!r}")
    if ndim == 1:
        return [check_real(f"{name}[{index}]", item, wording=wording) for index, item in enumerate(value)]
    rows = [check_reals(f"{name}[{index}]", item, ndim=ndim - 1, wording=wording) for index, item in enumerate(value)]
    if len({len(row) for row in rows}) > 1:
        raise ValueError(f"{name} must have rows of equal length, got lengths {[len(row) for row in rows]}")
    return rows
