"""The range checks of every formula, configuration and parameter: one helper per kind of number, one wording.

The formulas of :mod:`cnet_env.theory` (arrays allowed: :func:`real_in`), and through :mod:`cnet_env.theory.checks`
:class:`cnet_env.sim.config.ConsensusConfig`, the policies' parameters, the command lines
(:func:`cnet_env.experiments.cli.check_option`) and the trainers' configs all check their numbers here, so an
out-of-range value is refused with the same message wherever it is given: the parameter's name, what is allowed,
what was given::

    tau must be > 0, got 0.0
    loss_prob must be in [0, 1), got 1.5
    learning_rate must be finite, got nan
    gamma must be a real number, got str '0.9'
    n_agents must be an integer >= 2, got 1

A value of the wrong type (a bool, a string, ``None`` where it is not allowed) raises ``TypeError``; a number
outside the range (or not finite) raises ``ValueError``. The module imports only the standard library and numpy,
and :mod:`cnet_env.theory` loads its formulas (scipy) on first use, so importing this module stays cheap.
"""

from __future__ import annotations

import math
import numbers
from typing import Any, Literal, overload

import numpy as np
from numpy.typing import NDArray

__all__ = ["FloatOrArray", "as_output", "as_real_array", "bounds", "check_delta", "check_integer", "check_interval",
           "check_n_agents", "check_real", "check_reals", "interval", "real_in"]

FloatOrArray = float | NDArray[np.float64]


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


@overload
def check_real(name: str, value: Any, *, low: float = ..., high: float = ..., low_open: bool = ...,
               high_open: bool = ..., optional: Literal[False] = ...) -> float: ...
@overload
def check_real(name: str, value: Any, *, low: float = ..., high: float = ..., low_open: bool = ...,
               high_open: bool = ..., optional: bool) -> float | None: ...
def check_real(name: str, value: Any, *, low: float = -math.inf, high: float = math.inf, low_open: bool = False,
               high_open: bool = False, optional: bool = False) -> float | None:
    """Check that a parameter is a finite real number in a range (or ``None`` where that is allowed).

    :param name: the parameter, named in the message
    :param value: its value
    :param low: the range's lower end
    :param high: its upper end
    :param low_open: exclude ``low``
    :param high_open: exclude ``high``
    :param optional: ``None`` is allowed
    :return: the value as a float (``None`` stays ``None``)
    :raises TypeError: not a real number (a bool is not one), naming the parameter
    :raises ValueError: not finite, or outside the range, naming the parameter and the range
    """
    if value is None and optional:
        return None
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise TypeError(f"{name} must be a real number{' or None' if optional else ''}, got {type(value).__name__} "
                        f"{value!r}")
    number = float(value)
    if not math.isfinite(number):
        raise ValueError(f"{name} must be finite, got {value!r}")
    if not ((number > low if low_open else number >= low) and (number < high if high_open else number <= high)):
        raise ValueError(f"{name} must be {bounds(low, high, low_open=low_open, high_open=high_open)}, got {value!r}")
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


def check_reals(name: str, value: Any, *, ndim: int = 1) -> list[Any]:
    """Check that a parameter is a list (nested ``ndim`` deep, rows of equal length) of finite real numbers, as
    :func:`check_real` checks one: a rule's parameters read from a JSON file, where ``true`` or a string must not
    pass as a number.

    :param name: the parameter, named in the message with the index of the bad entry (``log_factors[2]``)
    :param value: a list or tuple (nested), or an array (anything with ``tolist``, e.g. numpy's)
    :param ndim: how deep the lists nest (1: a vector, 2: a matrix)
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
        return [check_real(f"{name}[{index}]", item) for index, item in enumerate(value)]
    rows = [check_reals(f"{name}[{index}]", item, ndim=ndim - 1) for index, item in enumerate(value)]
    if len({len(row) for row in rows}) > 1:
        raise ValueError(f"{name} must have rows of equal length, got lengths {[len(row) for row in rows]}")
    return rows


def as_real_array(x: Any, name: str) -> tuple[NDArray[np.float64], bool]:
    """Convert ``x`` to a float array; raise ``TypeError`` if it is not real-numeric.

    :param x: a real number or array-like of real numbers (``bool`` is rejected).
    :param name: the parameter name used in error messages.
    :return: ``(array, is_scalar)``.
    """
    if isinstance(x, (bool, np.bool_)):
        raise TypeError(f"{name} must be a real number or an array of real numbers, got bool")
    if isinstance(x, (str, bytes)) or x is None:
        raise TypeError(f"{name} must be a real number or an array of real numbers, got {type(x).__name__}")
    try:
        arr = np.asarray(x)
    except Exception as exc:  # pragma: no cover - exotic inputs
        raise TypeError(f"{name} must be a real number or an array of real numbers, got {type(x).__name__}") from exc
    kind = arr.dtype.kind
    if kind in "iuf":
        return arr.astype(np.float64, copy=False), arr.ndim == 0
    if kind == "O":
        flat = arr.ravel()
        if all(isinstance(v, numbers.Real) and not isinstance(v, (bool, np.bool_)) for v in flat):
            return arr.astype(np.float64), arr.ndim == 0
    raise TypeError(
        f"{name} must be a real number or an array of real numbers, got {type(x).__name__} with dtype {arr.dtype}")


def check_interval(arr: NDArray[np.float64], name: str, low: float, high: float, low_open: bool,
                   high_open: bool) -> None:
    """Raise ``ValueError`` unless every entry of ``arr`` lies in the given interval (NaN always fails).

    :param arr: values to check.
    :param name: parameter name for the message.
    :param low: lower end.
    :param high: upper end.
    :param low_open: whether the lower end is excluded.
    :param high_open: whether the upper end is excluded.
    """
    ok_low = arr > low if low_open else arr >= low
    ok_high = arr < high if high_open else arr <= high
    ok = ok_low & ok_high
    if not np.all(ok):
        bad = arr[~ok] if arr.ndim else arr
        allowed = bounds(low, high, low_open=low_open, high_open=high_open) or "finite"
        raise ValueError(f"{name} must be {allowed}, got {float(np.ravel(bad)[0])!r}")


def real_in(x: Any, name: str, low: float = -math.inf, high: float = math.inf, low_open: bool = True,
            high_open: bool = True) -> tuple[NDArray[np.float64], bool]:
    """Convert and range-check a real (array) argument.

    :param x: the argument.
    :param name: its name.
    :param low: lower end of the allowed interval.
    :param high: upper end of the allowed interval.
    :param low_open: whether ``low`` is excluded.
    :param high_open: whether ``high`` is excluded.
    :return: ``(array, is_scalar)``.
    """
    arr, scalar = as_real_array(x, name)
    check_interval(arr, name, low, high, low_open, high_open)
    return arr, scalar


def check_delta(delta: Any) -> float:
    """Validate the threshold ``delta`` (a real scalar in ``(0, inf)``).

    :param delta: the ET threshold ``Delta``.
    :return: ``delta`` as a float.
    """
    arr, scalar = real_in(delta, "delta", 0.0, math.inf, True, True)
    if not scalar:
        raise TypeError(f"delta must be a real scalar, got an array of shape {arr.shape}")
    return float(arr)


def check_n_agents(n: Any, name: str = "n_agents", minimum: int = 1) -> int:
    """Validate a number of agents: an ``int`` (or numpy integer, not ``bool``) ``>= minimum``.

    :param n: the value.
    :param name: parameter name for messages.
    :param minimum: smallest allowed value.
    :return: ``n`` as a Python int.
    """
    return check_integer(name, n, low=minimum)


def as_output(res: NDArray[np.float64], scalar: bool) -> FloatOrArray:
    """Return a float for scalar input, an array otherwise."""
    if scalar:
        return float(np.asarray(res).reshape(()))
    return np.asarray(res, dtype=np.float64)
