"""Per-copy random streams, drawn in blocks so that stepping many copies stays vectorised.

Each copy of the system owns independent ``np.random.Generator`` streams spawned from one
:class:`numpy.random.SeedSequence`: copy ``i`` of a run seeded with ``s`` sees the same noise whatever the
number of copies, and no global RNG is ever touched. Drawing one copy at a time each step would cost a Python
call per copy; instead each stream fills a block of many steps at once and the simulator reads one step's
slice per call. Generators produce the same variates whether drawn in one block or one at a time, so the
block size changes speed, never results.
"""

from __future__ import annotations

from typing import Any

import numpy as np

SeedLike = int | np.random.SeedSequence | None
#: a run's seed, or one SeedSequence per copy (:func:`spawn_generators`)
CopySeeds = SeedLike | list[np.random.SeedSequence]

# Aim for about this many variates per refill across all copies: big enough to amortise the Python loop over
# generators (about 2 µs per call), small enough to keep the buffer modest (32 MiB of float64).
_TARGET_BLOCK_VARIATES = 1 << 22
_MAX_BLOCK_STEPS = 1024
#: Steps of a stream's first block (then doubling up to the largest)
_FIRST_BLOCK_STEPS = 16


def seed_sequence(seed: SeedLike) -> np.random.SeedSequence:
    """Turn a user seed into a :class:`~numpy.random.SeedSequence` (``None``: fresh OS entropy).

    :param seed: ``None``, a non-negative int, or a SeedSequence
    :return: the SeedSequence
    """
    if isinstance(seed, np.random.SeedSequence):
        return seed
    if seed is None:
        return np.random.SeedSequence()
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)):
        raise TypeError(f"seed must be None, a non-negative int or a SeedSequence, got {type(seed).__name__}")
    if seed < 0:
        raise ValueError(f"seed must be a non-negative int, got {seed}")
    return np.random.SeedSequence(int(seed))


class BlockStream:
    """One kind of variate (standard normal or uniform on [0, 1)) for ``n_copies`` × ``width`` per step.

    :param generators: one generator per copy
    :param width: variates per copy per step
    :param kind: ``"normal"`` or ``"uniform"``
    :param scale: factor applied to every variate (e.g. √dt for Brownian increments), once per block
    """

    def __init__(self, generators: list[np.random.Generator], width: int, kind: str, scale: float = 1.0) -> None:
        self._generators = generators
        self._width = width
        self._kind = kind
        self._scale = scale
        n_copies = len(generators)
        #: the largest block, in steps
        self._block = int(max(1, min(_MAX_BLOCK_STEPS, _TARGET_BLOCK_VARIATES // max(1, n_copies * width))))
        # the first blocks are short and double up to the largest (so all blocks before it hold fewer than twice
        # its steps): a short run (a few hundred steps) does not draw a whole block of ~4 million variates it never
        # reads (a Fig. 1 TT point at 64 copies of 72 agents spent most of its time on one)
        self._buffer = np.empty((n_copies, 0, width))
        self._steps: list[np.ndarray] = []
        self._next = 0

    def _refill(self) -> None:
        steps = min(self._block, max(_FIRST_BLOCK_STEPS, 2 * self._buffer.shape[1]))
        if self._buffer.shape[1] != steps:
            self._buffer = np.empty((len(self._generators), steps, self._width))
        draw = "standard_normal" if self._kind == "normal" else "random"
        for i, generator in enumerate(self._generators):
            getattr(generator, draw)(out=self._buffer[i])
        if self._scale != 1.0:
            self._buffer *= self._scale
        self._steps = self._step_views()
        self._next = 0

    def _step_views(self) -> list[np.ndarray]:
        # one (n_copies, width) view of the buffer per step, made together in C: a three-part index per draw costs
        # more at one copy
        return list(self._buffer.swapaxes(0, 1))

    def __getstate__(self) -> dict[str, Any]:
        # the step views are not pickled (a copy would no longer alias the buffer): they are made again from it
        state = self.__dict__.copy()
        del state["_steps"]
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        self._steps = self._step_views()

    def draw(self) -> np.ndarray:
        """Return this step's variates, shape ``(n_copies, width)`` (a view, valid until the next refill)."""
        if self._next == self._buffer.shape[1]:
            self._refill()
        out = self._steps[self._next]
        self._next += 1
        return out


def spawn_generators(seed: CopySeeds, n_copies: int, n_streams: int) -> list[list[np.random.Generator]]:
    """Spawn ``n_streams`` independent generators for each of ``n_copies`` copies from one seed.

    :param seed: the run's seed, or one ``np.random.SeedSequence`` per copy (a list of length ``n_copies``: copies
        given equal seeds see the same noise, e.g. for common random numbers across candidates)
    :param n_copies: number of copies
    :param n_streams: streams per copy (e.g. noise and channel)
    :return: ``streams[k][i]`` is stream ``k`` of copy ``i``
    """
    if isinstance(seed, (list, tuple)):
        if len(seed) != n_copies or not all(isinstance(s, np.random.SeedSequence) for s in seed):
            raise TypeError(f"per-copy seeds must be a list of {n_copies} numpy SeedSequence objects")
        # a spawned child depends on the parent's state only through its entropy and spawn key: copies of equal
        # seeds get equal streams
        per_copy = [np.random.SeedSequence(s.entropy, spawn_key=s.spawn_key) for s in seed]
    else:
        per_copy = seed_sequence(seed).spawn(n_copies)
    children = [copy_seq.spawn(n_streams) for copy_seq in per_copy]
    return [[np.random.Generator(np.random.PCG64(children[i][k])) for i in range(n_copies)] for k in range(n_streams)]


class EpisodeSeeds:
    """Seeds of successive episodes, Gymnasium style.

    ``reset(seed=s)`` restarts the sequence (two resets with the same seed give the same episode); a reset
    without a seed takes the next child of the current sequence (a fresh, still reproducible episode).
    """

    def __init__(self) -> None:
        self._sequence: np.random.SeedSequence | None = None

    def next(self, seed: SeedLike) -> np.random.SeedSequence:
        """Return the seed of the next episode, restarting the sequence where ``seed`` is given."""
        if seed is not None or self._sequence is None:
            self._sequence = seed_sequence(seed)
        return self._sequence.spawn(1)[0]
