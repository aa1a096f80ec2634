"""The checks and conversions that every formula of :mod:`cnet_env.theory` applies to its arguments."""

from __future__ import annotations

import math
import numbers
from typing import Any

import numpy as np
from numpy.typing import NDArray

FloatOrArray = float | NDArray[np.float64]


# ----------------------------------------------------------------------------------------------------------------
# validation helpers
# ----------------------------------------------------------------------------------------------------------------
def _as_real_array(x: Any, name: str) -> tuple[NDArray[np.float64], bool]:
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
        f"{name} must be a real number or an array of real numbers, got {type(x).__name__} with dtype {arr.dtype}"
    )


def _check_interval(
    arr: NDArray[np.float64],
    name: str,
    low: float,
    high: float,
    low_open: bool,
    high_open: bool,
) -> None:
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
        first = float(np.ravel(bad)[0])
        lo_b = "(" if low_open else "["
        hi_b = ")" if high_open else "]"
        lo_s = "-inf" if low == -math.inf else f"{low:g}"
        hi_s = "inf" if high == math.inf else f"{high:g}"
        raise ValueError(f"{name} must be in {lo_b}{lo_s}, {hi_s}{hi_b}, got {first!r}")


def _real(
    x: Any,
    name: str,
    low: float = -math.inf,
    high: float = math.inf,
    low_open: bool = True,
    high_open: bool = True,
) -> tuple[NDArray[np.float64], bool]:
    """Convert and range-check a real (array) argument.

    :param x: the argument.
    :param name: its name.
    :param low: lower end of the allowed interval.
    :param high: upper end of the allowed interval.
    :param low_open: whether ``low`` is excluded.
    :param high_open: whether ``high`` is excluded.
    :return: ``(array, is_scalar)``.
    """
    arr, scalar = _as_real_array(x, name)
    _check_interval(arr, name, low, high, low_open, high_open)
    return arr, scalar


def _delta(delta: Any) -> float:
    """Validate the threshold ``delta`` (a real scalar in ``(0, inf)``).

    :param delta: the ET threshold ``Delta``.
    :return: ``delta`` as a float.
    """
    arr, scalar = _real(delta, "delta", 0.0, math.inf, True, True)
    if not scalar:
        raise TypeError(f"delta must be a real scalar, got an array of shape {arr.shape}")
    return float(arr)


def _n_agents(n: Any, name: str = "n_agents", minimum: int = 1) -> int:
    """Validate a number of agents: an ``int`` (or numpy integer, not ``bool``) ``>= minimum``.

    :param n: the value.
    :param name: parameter name for messages.
    :param minimum: smallest allowed value.
    :return: ``n`` as a Python int.
    """
    if isinstance(n, (bool, np.bool_)) or not isinstance(n, (int, np.integer)):
        raise TypeError(f"{name} must be an int >= {minimum}, got {type(n).__name__}")
    if n < minimum:
        raise ValueError(f"{name} must be an int >= {minimum}, got {int(n)}")
    return int(n)


def _out(res: NDArray[np.float64], scalar: bool) -> FloatOrArray:
    """Return a float for scalar input, an array otherwise."""
    if scalar:
        return float(np.asarray(res).reshape(()))
    return np.asarray(res, dtype=np.float64)
