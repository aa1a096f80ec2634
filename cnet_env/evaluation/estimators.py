"""Variance reduction for the long-run cost, for rules whose law has known symmetries.

:func:`cnet_env.evaluation.evaluate` uses these where the policy declares the property each one needs, and
always reports the plain estimate beside the reduced one. Neither changes what is simulated, only how the
simulated run is averaged; at high load they shrink the variance of the normalised cost by one to two orders of
magnitude (``python -m benchmarks --only variance``).

Which estimator a policy may use is its class's own declaration, :class:`EstimatorContract` (read by
:func:`contract_of`); a class that declares none is averaged plainly, whatever its parents declare, so a new
subclass never inherits a contract its changes may break. The records the estimators need beyond the physics
come from a :class:`SymmetrizedRecorder` attached to the core (``ConsensusCore(config, R, recorders=[...])``).

**1. Sign symmetrisation** (contracts with ``noise_sign_invariant``). The disagreement ``x − x̄·1`` is a sum of
noise pieces, one per agent and inter-start interval since the start of the last delivered packet. If negating
any piece changes no decision, the law of the run is invariant under those flips, and the cost averaged over
them, ``(N − 1)·(B + |e|²)`` with the backlog ``B`` of :class:`SymmetrizedRecorder`, has the plain cost's
expectation: a conditional expectation (Rao–Blackwell), so never a larger variance. It removes the cross terms
between pieces, which dominate long runs of lost packets. (On the complete graph, the only topology so far.)

**2. Renewal control variates** (contracts with ``renews_at_starts`` on a channel that admits every request at
once: ``aloha``, ``bernoulli``, ``ideal``). Every start restarts all ``e``, so the m-th inter-start interval's
data, ``d_m`` = (its length, the piece Σᵢeᵢ² it completes, and on ``bernoulli`` the loss draws made at its
start), are i.i.d. and independent of everything known at its start. For any ``g_m`` known at the start and any
function ``φ``, ``Σ_m g_m·(φ(d_m) − E φ)`` then has mean zero. The controls used are the products of
``g ∈ {1, B, c, B·c}`` (``B`` the backlog at the start, ``c`` = 1 if the previous interval lasted at least τ:
on pure ALOHA the new packet has not collided yet) with ``φ ∈ {length, 1[length >= τ], piece,
length·1[length >= τ]}``; on ``bernoulli`` also ``g ∈ {p, B·p}`` (``p`` = the previous packet is still in flight
and survived its loss draw) and ``φ ∈ {k, k·length, k·1[length >= τ]}`` with ``k`` = losses − loss_prob·starts.
The means ``E φ`` are exact: ``E k = 0``; the others follow from the policy's law of the gap between starts
(``gap_survival``: ET with the bridge correction, random sending; see :func:`interval_means`). For a policy that
does not give it they are estimated by the pooled sample mean, and the delta method adds that estimate's
uncertainty to the standard error (it moves every copy's correction the same way, which the spread between
copies would not show).

The coefficients are least squares between cost and controls over (copy, block) rows, cross-fitted: those applied
to the copies of one fold are fitted on the other folds only, so they never fit the noise they correct. The
standard error is the spread of the corrected per-copy averages between copies. Safeguards: the controls count
the intervals that *start* in the measured window, and :func:`cnet_env.evaluation.evaluate` runs on after it
until they have all ended (so no length is cut short); they are used only with at least
:data:`MIN_INTERVALS_PER_COPY` intervals per copy, a control built on an indicator only when both of its outcomes
occurred :data:`MIN_EVENTS` times, and the fit has a small ridge against nearly collinear columns.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from cnet_env.evaluation.protocol import PLAIN_CONTRACT, EstimatorContract, as_policy
from cnet_env.sim.core import ConsensusCore, StepResult

#: Estimators :func:`cnet_env.evaluation.evaluate` can use, plainest first.
ESTIMATORS: tuple[str, ...] = ("plain", "symmetrized", "symmetrized+controls")

_FOLDS = 4
#: blocks kept per copy (adjacent blocks merge pairwise beyond twice this)
_MAX_BLOCKS = 8
#: regression rows wanted per fitted coefficient
_ROWS_PER_COEF = 16
#: fewest measured intervals per copy (on average) for the controls to be used; below, ``symmetrized`` only
MIN_INTERVALS_PER_COPY = 16
_RIDGE = 1e-3
#: fewest occurrences of each outcome of an indicator for the controls built on it (see RenewalControls.usable)
MIN_EVENTS = 400


def contract_of(policy: object) -> EstimatorContract:
    """The :class:`EstimatorContract` declared by the policy's own class (``estimator_contract`` in its body).

    Never inherited (:class:`cnet_env.evaluation.protocol.BatchedPolicy`): a subclass that does not declare one, and a
    policy that declares none, get :data:`PLAIN_CONTRACT`.
    """
    declared = as_policy(policy).estimator_contract
    return PLAIN_CONTRACT if declared is None else declared


@dataclass
class SymmetrizedStep:
    """The records of one step kept by a :class:`SymmetrizedRecorder` (``(R,)`` arrays)."""

    cost_symmetrized: np.ndarray
    """float: the step cost averaged over the signs of every agent's noise in every inter-start interval."""
    start_gap: np.ndarray
    """int: steps since the previous transmission start, in copies where one started (else 0)."""
    start_piece: np.ndarray
    """float: Σᵢ eᵢ² just before this step's start restarted e, in copies where one started (else 0)."""
    start_backlog: np.ndarray
    """float: the backlog right after this step's start (the completed piece included, before the step's
    arrivals), in copies where one started (else 0)."""
    start_losses: np.ndarray
    """int: packets of this step's starts that the channel already lost at their start."""


class SymmetrizedRecorder:
    """Follows a core run for the estimators: the backlog, the sign-symmetrised cost, the start records.

    Right after an arrival of a packet started at ``s`` the disagreement ``x − x̄·1`` is the noise collected
    since ``s``, so at any time it is a sum of pieces: each agent's noise over each inter-start interval since
    the start of the last delivered packet (the last one only up to now, which is ``e``). The *backlog* ``B`` is
    the sum of the squared pieces of the completed intervals since the last delivered packet's start; the
    sign-averaged cost is ``(N − 1)·(B + |e|²)`` (module docstring), integrated over each step exactly. At each
    start it also records the inter-start gap, the piece just completed and the losses decided at the start,
    which :class:`RenewalControls` turns into control variates. Attach it with
    ``ConsensusCore(config, R, recorders=[SymmetrizedRecorder()])``; it costs a few array operations per step.
    """

    def __init__(self) -> None:
        self.last: SymmetrizedStep | None = None

    def reset(self, core: ConsensusCore) -> None:
        """Start the records of a new episode of ``core`` (the :class:`~cnet_env.sim.core.CoreRecorder` hook)."""
        r, q = core.n_copies, core.tau_steps
        self._n, self._dt = core.n_agents, core.dt
        self._ones = np.ones(core.n_agents)
        # backlog = _pieces_total − _pieces_at_base: running sum of squared pieces, and its value at the start
        # of the last delivered packet (kept per ring slot until the packet comes due)
        self._pieces_total = np.zeros(r)
        self._pieces_at_base = np.zeros(r)
        self._ring_pieces = np.zeros((q, r))
        self._no_copies = np.zeros(r, dtype=np.int64)
        self._no_pieces = np.zeros(r)
        self._starts: tuple[np.ndarray, ...] = (self._no_copies, self._no_pieces, self._no_pieces, self._no_copies)
        self.last = None

    def on_starts(self, core, slot, any_start, lost_at_start) -> None:
        """Close the pieces of the copies where something started, and add them to the backlog."""
        start_gap = np.where(any_start, core.step_count - core.last_start_step, 0)
        start_piece = np.where(any_start, (core.e * core.e) @ self._ones, 0.0)
        start_losses = (
            self._no_copies if lost_at_start is None else (lost_at_start @ self._ones).astype(np.int64)
        )
        self._pieces_total += start_piece
        self._ring_pieces[slot] = self._pieces_total
        start_backlog = np.where(any_start, self._pieces_total - self._pieces_at_base, 0.0)
        self._starts = (start_gap, start_piece, start_backlog, start_losses)

    def on_quiet(self, core) -> None:
        """Record a step without a start."""
        self._starts = (self._no_copies, self._no_pieces, self._no_pieces, self._no_copies)

    def on_noise(self, core) -> None:
        """Record the step's symmetrised cost from the backlog and ``|e|²``."""
        # (N−1)·∫(B + |e|²) over the step: B is constant inside it, and the bridge expectation of ∫ eᵢ² from a
        # to b is h/3·(a² + ab + b²) + h²/6 per agent
        a, b = core.e_step_start, core.e
        quad = (a * (a + b) + b * b) @ self._ones
        dt, n = self._dt, self._n
        cost = (n - 1) * (dt * self.backlog + (dt / 3.0) * quad + n * dt * dt / 6.0)
        self.last = SymmetrizedStep(cost, *self._starts)

    def on_arrivals(self, core, slot, copies) -> None:
        """Restart the backlog of the copies where a packet arrived: at that packet's start."""
        # the disagreement is now the noise since this packet's start: the backlog restarts there
        self._pieces_at_base[copies] = self._ring_pieces[slot, copies]

    @property
    def backlog(self) -> np.ndarray:
        """(R,) the backlog B: squared noise pieces of the completed inter-start intervals since the start of
        the last delivered packet, summed over agents and intervals."""
        return self._pieces_total - self._pieces_at_base


def attached_recorder(core: ConsensusCore) -> SymmetrizedRecorder | None:
    """The :class:`SymmetrizedRecorder` attached to ``core``, if any."""
    return next((r for r in core.recorders if isinstance(r, SymmetrizedRecorder)), None)


@dataclass(frozen=True)
class CostEstimate:
    """The normalised cost J / (τN(N−1)) from one run, reduced and plain."""

    mean: float
    """The estimate of the chosen estimator."""
    stderr: float
    """Its standard error (between copies)."""
    plain_mean: float
    """The plain time average of the step costs."""
    plain_stderr: float
    """Its standard error."""
    estimator: str
    """One of :data:`ESTIMATORS`."""
    n_controls: int
    """Control variates used (0 without them)."""
    per_copy: np.ndarray | None = None
    """(R,) the per-copy values whose mean is :attr:`mean` and whose spread between copies gives
    :attr:`stderr` (so estimates of coupled runs on the same copies can be combined copy by copy)."""


class RenewalControls:
    """Accumulates the renewal control variates of the module docstring from the core's start records.

    :param n_copies: R
    :param tau_steps: τ in steps (the length threshold of ``φ``)
    :param dt: the step
    :param loss_prob: the channel's independent loss probability (``bernoulli``), else ``None``
    :param gap_survival: the policy's exact ``P(gap >= k)``, k = 1, 2, … (see :func:`interval_means`), or
        ``None``: the means of ``φ`` are then estimated
    :param n_agents: N (for the exact mean of the piece)
    """

    def __init__(self, n_copies: int, tau_steps: int, dt: float, loss_prob: float | None,
                 gap_survival: np.ndarray | None = None, n_agents: int = 1) -> None:
        self.n_copies = n_copies
        self.exact_means = (
            None if gap_survival is None else interval_means(gap_survival, tau_steps, dt, n_agents)
        )
        self.tau_steps = tau_steps
        self.dt = dt
        self.loss_prob = loss_prob
        coin = loss_prob is not None
        self.n_g = 6 if coin else 4
        self.n_phi = 7 if coin else 4
        # what is known at the start of each copy's current interval; an episode starts like a start: B = 0,
        # nothing in flight (c = 1)
        self._g = np.zeros((n_copies, self.n_g))
        self._g[:, 0] = 1.0
        self._g[:, 2] = 1.0
        self._coin = np.zeros(n_copies)
        self._no_loss_drawn = np.ones(n_copies, dtype=bool)  # the current interval's packets survived their draw
        self._counted = np.zeros(n_copies, dtype=bool)  # current interval started while measuring
        # sums since the last take()
        self.gphi = np.zeros((n_copies, self.n_g, self.n_phi))
        self.g = np.zeros((n_copies, self.n_g))
        # per copy over the whole measurement, for the plug-in means E φ and their uncertainty
        self.phi_copy = np.zeros((n_copies, self.n_phi))
        self.count_copy = np.zeros(n_copies)
        # measured intervals shorter than τ, and with a packet lost at its start
        self.n_short = 0
        self.n_lost = 0
        self._pending: list[tuple] = []

    @property
    def n_controls(self) -> int:
        """Number of control variates, ``n_g · n_phi``."""
        return self.n_g * self.n_phi

    def update(self, result: StepResult, record: SymmetrizedStep, measuring: bool) -> None:
        """Take one step's start records (call every step, warm-up included, so the start state is known).

        Only the records of the copies that started are kept here; they are processed in one vectorised pass
        when the sums are needed (a few array operations per step instead of a few dozen).

        :param result: the core's step
        :param record: the same step's :class:`SymmetrizedRecorder` record
        :param measuring: whether the step is inside the measured window
        """
        copies = np.flatnonzero(result.starts)
        if copies.size == 0:
            return
        self._pending.append((
            copies, record.start_gap[copies], record.start_piece[copies], record.start_backlog[copies],
            record.start_losses[copies], result.starts[copies], measuring,
        ))

    def flush(self) -> None:
        """Process the pending start records, in time order per copy."""
        if not self._pending:
            return
        pending, self._pending = self._pending, []
        copy = np.concatenate([p[0] for p in pending])
        order = np.argsort(copy, kind="stable")  # by copy, in time order within a copy
        copy = copy[order]
        gap, piece, backlog, losses, n_starts = (np.concatenate([p[i] for p in pending])[order] for i in range(1, 6))
        measuring = np.concatenate([np.full(p[0].size, p[6]) for p in pending])[order]
        first = np.r_[True, copy[1:] != copy[:-1]]  # first record of its copy in this batch

        def previous(carried: np.ndarray, new: np.ndarray) -> np.ndarray:
            # each record's predecessor: the copy's carried state, or the record before it
            out = np.empty_like(new)
            out[first] = carried[copy[first]]
            out[~first] = new[:-1][~first[1:]]
            return out

        length = gap * self.dt
        long = (gap >= self.tau_steps).astype(float)
        cols_g = [np.ones(copy.size), backlog, long, backlog * long]
        coin = None
        if self.loss_prob is not None:
            no_loss = losses == 0
            survived = (1.0 - long) * previous(self._no_loss_drawn, no_loss)
            cols_g += [survived, backlog * survived]
            coin = losses - self.loss_prob * n_starts
        g_new = np.column_stack(cols_g)
        g_prev = previous(self._g, g_new)
        counted = previous(self._counted, measuring)

        # the intervals that end at these records (they started at the predecessor)
        cols_phi = [length, long, piece, length * long]
        if coin is not None:
            k = previous(self._coin, coin)
            cols_phi += [k, k * length, k * long]
        phi = np.column_stack(cols_phi)[counted]
        ended = copy[counted]
        g = g_prev[counted]
        np.add.at(self.gphi, ended, g[:, :, None] * phi[:, None, :])
        np.add.at(self.g, ended, g)
        np.add.at(self.phi_copy, ended, phi)
        np.add.at(self.count_copy, ended, 1.0)
        self.n_short += int(np.count_nonzero(phi[:, 1] == 0.0))
        if coin is not None:
            self.n_lost += int(np.count_nonzero(phi[:, 4] > 0.0))

        # carry each copy's last record
        last = np.r_[copy[1:] != copy[:-1], True]
        c = copy[last]
        self._g[c] = g_new[last]
        self._counted[c] = measuring[last]
        if coin is not None:
            self._coin[c] = coin[last]
            self._no_loss_drawn[c] = no_loss[last]

    def take(self) -> tuple[np.ndarray, np.ndarray]:
        """``(Σ g⊗φ, Σ g)`` per copy since the last call, and restart those sums."""
        self.flush()
        out = (self.gphi, self.g)
        self.gphi = np.zeros_like(self.gphi)
        self.g = np.zeros_like(self.g)
        return out

    @property
    def open_intervals(self) -> int:
        """Copies whose measured interval has not ended yet (see :meth:`CostEstimator.drain_step`)."""
        self.flush()
        return int(self._counted.sum())

    @property
    def count(self) -> int:
        """Measured intervals, all copies together."""
        self.flush()
        return int(self.count_copy.sum())

    def estimated_phi(self) -> np.ndarray:
        """``(n_phi,)`` bool: the ``φ`` whose mean is estimated (the loss-draw columns' mean is exactly 0)."""
        estimated = np.ones(self.n_phi, dtype=bool)
        if self.loss_prob is not None:
            estimated[4:] = False
        if self.exact_means is not None:
            estimated[:4] = False
        return estimated

    def usable(self) -> np.ndarray:
        """``(n_controls,)`` bool: the controls built on events seen often enough to fit a slope.

        A control driven by a rare event (at low load: an interval shorter than τ, a lost packet) is almost
        constant with a few huge values; a slope fitted on the other folds then multiplies such a value by
        noise. So the columns that involve ``1[length >= τ]`` (``c``, ``φ`` with it) need at least
        :data:`MIN_EVENTS` intervals on either side, and those that involve the loss draws as many losses and
        survivals. Which columns are used depends on event counts only, never on the costs.
        """
        g_ok = np.ones(self.n_g, dtype=bool)
        phi_ok = np.ones(self.n_phi, dtype=bool)
        n = self.count
        if min(self.n_short, n - self.n_short) < MIN_EVENTS:
            g_ok[2:4] = False
            phi_ok[[1, 3]] = False
            if self.loss_prob is not None:
                g_ok[4:6] = False  # "still in flight" is an interval shorter than τ
                phi_ok[6] = False
        if self.loss_prob is not None and min(self.n_lost, n - self.n_lost) < MIN_EVENTS:
            g_ok[4:6] = False
            phi_ok[4:7] = False
        return (g_ok[:, None] & phi_ok[None, :]).reshape(-1)

    def phi_means(self) -> np.ndarray:
        """Plug-in means of ``φ``: pooled sample means over all copies, exactly 0 for the loss-draw columns."""
        means = self.phi_copy.sum(axis=0) / max(self.count, 1)
        means[~self.estimated_phi()] = 0.0
        if self.exact_means is not None:
            means[:4] = self.exact_means
        return means


class CostEstimator:
    """Collects a run's step costs (and controls) over blocks of chunks and turns them into a :class:`CostEstimate`.

    :param core: the simulator (with a :class:`SymmetrizedRecorder` attached for anything but ``plain``)
    :param estimator: one of :data:`ESTIMATORS`
    :param norm: τ N (N − 1), the cost's normalisation
    :param gap_survival: the policy's exact law of the inter-start gap, if it knows it (``gap_survival``)
    """

    def __init__(self, core: ConsensusCore, estimator: str, norm: float,
                 gap_survival: np.ndarray | None = None) -> None:
        if estimator not in ESTIMATORS:
            raise ValueError(f"estimator must be one of {ESTIMATORS}, got {estimator!r}")
        self.recorder = attached_recorder(core)
        if estimator != "plain" and self.recorder is None:
            raise ValueError(
                f"estimator {estimator!r} needs a core with a SymmetrizedRecorder: "
                "ConsensusCore(config, n_copies, recorders=[SymmetrizedRecorder()])"
            )
        self.core = core
        self.estimator = estimator
        self.norm = norm
        r = core.n_copies
        self.controls = (
            RenewalControls(r, core.tau_steps, core.dt, core.channel.independent_loss_prob, gap_survival,
                            core.n_agents)
            if estimator == "symmetrized+controls"
            else None
        )
        self._plain = np.zeros(r)
        self._sym = np.zeros(r)
        self._steps = 0
        # closed blocks: (steps, plain sums, symmetrised sums, Σ g⊗φ, Σ g)
        self._blocks: list[_Block] = []

    def warmup_step(self, result: StepResult) -> None:
        """A warm-up step: nothing is measured, but the controls follow the start state."""
        if self.controls is not None:
            self.controls.update(result, self._record(), measuring=False)

    def step(self, result: StepResult) -> None:
        """A measured step."""
        self._plain += result.cost
        if self.recorder is not None:
            self._sym += self._record().cost_symmetrized
        if self.controls is not None:
            self.controls.update(result, self._record(), measuring=True)
        self._steps += 1

    def _record(self) -> SymmetrizedStep:
        assert self.recorder is not None and self.recorder.last is not None
        return self.recorder.last

    @property
    def draining(self) -> bool:
        """Whether some measured interval is still open: the controls then need :meth:`drain_step` calls."""
        return self.controls is not None and self.controls.open_intervals > 0

    def drain_step(self, result: StepResult) -> None:
        """A step after the measured window: it only closes the intervals that started inside the window.

        The controls count every interval that *starts* in the window, a choice made at its start, so that each
        term has mean zero exactly (Wald); counting those that *end* in it instead would favour short ones.
        """
        if self.controls is not None:
            self.controls.update(result, self._record(), measuring=False)

    def drop_controls(self) -> None:
        """Give up the controls (an interval never ended): the estimate falls back to ``symmetrized``."""
        self.controls = None

    def finish(self) -> None:
        """Fold what :meth:`drain_step` collected into the last block (call once, after draining)."""
        if self.controls is None or not self._blocks:
            return
        gphi, g = self.controls.take()
        steps, plain, sym, last_gphi, last_g = self._blocks[-1]
        assert last_gphi is not None and last_g is not None
        self._blocks[-1] = (steps, plain, sym, last_gphi + gphi, last_g + g)

    def end_block(self) -> None:
        """Close the current block (call at chunk ends); merge adjacent blocks pairwise beyond 2·max."""
        if self._steps == 0:
            return
        gphi, g = self.controls.take() if self.controls is not None else (None, None)
        self._blocks.append((self._steps, self._plain, self._sym, gphi, g))
        r = self.core.n_copies
        self._plain, self._sym, self._steps = np.zeros(r), np.zeros(r), 0
        if len(self._blocks) > 2 * _MAX_BLOCKS:
            merged = [_merge_blocks(self._blocks[i], self._blocks[i + 1]) for i in range(0, len(self._blocks) - 1, 2)]
            if len(self._blocks) % 2:
                merged.append(self._blocks[-1])
            self._blocks = merged

    def estimate(self) -> CostEstimate:
        """The estimate over the closed blocks (at least one)."""
        if not self._blocks:
            raise RuntimeError("estimate() needs at least one closed block (call end_block() first)")
        r = self.core.n_copies
        dt = self.core.dt
        if self.controls is not None:
            self.controls.flush()
        steps = np.array([b[0] for b in self._blocks], dtype=float)
        scale = 1.0 / (steps.sum() * dt * self.norm)
        plain = sum(b[1] for b in self._blocks) * scale
        plain_mean, plain_se = _mean_se(plain)
        if self.estimator == "plain":
            return CostEstimate(plain_mean, plain_se, plain_mean, plain_se, "plain", 0, plain)
        sym = sum(b[2] for b in self._blocks) * scale
        if (
            self.controls is None
            or r < 2 * _FOLDS
            or self.controls.count_copy.mean() < MIN_INTERVALS_PER_COPY
        ):
            mean, se = _mean_se(sym)
            return CostEstimate(mean, se, plain_mean, plain_se, "symmetrized", 0, sym)

        means = self.controls.phi_means()
        # controls per block: Σ g⊗(φ − E φ) = Σ g⊗φ − Σ g ⊗ E φ, as rates like the cost
        k = self.controls.n_controls
        u_blocks = np.stack([(gphi - g[:, :, None] * means).reshape(r, k)
                             for gphi, g in map(_block_controls, self._blocks)])  # (B, R, K)
        y_blocks = np.stack([b[2] for b in self._blocks])  # (B, R)
        # contiguous groups of blocks as regression rows: enough rows per coefficient, no more than needed
        n_groups = min(len(self._blocks), max(1, math.ceil(_ROWS_PER_COEF * k / r)))
        bounds = np.linspace(0, len(self._blocks), n_groups + 1).round().astype(int)
        rows_u, rows_y, rows_w = [], [], []
        for lo, hi in zip(bounds[:-1], bounds[1:], strict=True):
            w = steps[lo:hi].sum() * dt * self.norm
            rows_u.append(u_blocks[lo:hi].sum(axis=0) / w)
            rows_y.append(y_blocks[lo:hi].sum(axis=0) / w)
            rows_w.append(np.full(r, steps[lo:hi].sum()))
        u_rows, y_rows, w_rows = np.stack(rows_u), np.stack(rows_y), np.stack(rows_w)  # (G, R[, K])
        u_total = u_blocks.sum(axis=0) * scale  # (R, K)
        fold = np.arange(r) % _FOLDS
        adjusted = sym.copy()
        betas = np.zeros((r, k))
        usable = self.controls.usable()
        for f in range(_FOLDS):
            train = fold != f
            beta = np.zeros(k)
            beta[usable] = _weighted_slopes(
                u_rows[:, train][:, :, usable].reshape(-1, int(usable.sum())),
                y_rows[:, train].reshape(-1),
                w_rows[:, train].reshape(-1),
            )
            adjusted[~train] -= u_total[~train] @ beta
            betas[~train] = beta
        # The plug-in means are shared by all copies, so their error moves every copy's correction the same way
        # and the spread between copies does not show it; the delta method puts it back: the estimate depends on
        # E φ through mean_c Σ_j β_jk·G_cj / (T·norm), and E φ on copy c through (Φ_c − n_c·E φ) / n̄.
        controls = self.controls
        g_total = sum(_block_controls(b)[1] for b in self._blocks)  # (R, n_g)
        slope = np.einsum("rjk,rj->k", betas.reshape(r, controls.n_g, controls.n_phi), g_total) * scale / r
        slope[~controls.estimated_phi()] = 0.0
        n_mean = controls.count_copy.mean()
        influence = (controls.phi_copy - np.outer(controls.count_copy, means)) / n_mean
        per_copy = adjusted + influence @ slope
        mean, se = _mean_se(per_copy)
        return CostEstimate(mean, se, plain_mean, plain_se, "symmetrized+controls", int(usable.sum()), per_copy)


#: One closed block of :class:`CostEstimator`: ``(steps, plain cost, symmetrised cost, Σ g⊗φ, Σ g)`` per copy; the
#: control sums are ``None`` in a run without controls.
_Block = tuple[int, np.ndarray, np.ndarray, "np.ndarray | None", "np.ndarray | None"]


def _sum_or_none(x: np.ndarray | None, y: np.ndarray | None) -> np.ndarray | None:
    if x is None:
        return None
    assert y is not None  # the blocks of one run all carry controls, or none does
    return x + y


def _merge_blocks(a: _Block, b: _Block) -> _Block:
    """Two adjacent blocks as one: every sum added."""
    return a[0] + b[0], a[1] + b[1], a[2] + b[2], _sum_or_none(a[3], b[3]), _sum_or_none(a[4], b[4])


def _block_controls(block: _Block) -> tuple[np.ndarray, np.ndarray]:
    """A block's control sums ``(Σ g⊗φ, Σ g)``, present in every block of a run with controls."""
    gphi, g = block[3], block[4]
    assert gphi is not None and g is not None
    return gphi, g


def interval_means(gap_survival: np.ndarray, tau_steps: int, dt: float, n_agents: int) -> np.ndarray:
    """Exact means of ``φ`` = (length, 1[length >= τ], piece, length·1[length >= τ]) from the gap's law.

    With ``s_k = P(gap >= k)`` (k = 1, 2, …, the tail beyond the array negligible) and q = τ/dt:
    E[length] = dt·Σ_k s_k; P(gap >= q) = s_q; E[gap·1[gap >= q]] = q·s_q + Σ_{k>q} s_k. The piece Σᵢeᵢ² at
    the interval's end has mean N·E[length] by optional stopping (|e|² − N·t is a martingale, the end a
    stopping time of finite mean).

    :param gap_survival: ``P(gap >= k)`` for k = 1, 2, …
    :param tau_steps: q
    :param dt: the step
    :param n_agents: N
    """
    s = np.asarray(gap_survival, dtype=float)
    mean_len = dt * float(s.sum())
    q = tau_steps
    tail = s[q - 1:] if q - 1 < s.size else np.zeros(0)
    p_long = float(tail[0]) if tail.size else 0.0
    len_long = dt * (q * p_long + float(tail[1:].sum()))
    return np.array([mean_len, p_long, n_agents * mean_len, len_long])


def _mean_se(values: np.ndarray) -> tuple[float, float]:
    return float(values.mean()), float(values.std(ddof=1) / math.sqrt(values.size))


def _weighted_slopes(x: np.ndarray, y: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Slopes of the weighted least-squares fit ``y ≈ a + x·β`` on standardised columns, with a small ridge.

    Some controls are nearly collinear at some loads (at low load almost every interval is longer than τ, so
    ``length`` and ``length·1[length >= τ]`` differ in a handful of intervals); plain least squares would give
    them huge opposite slopes that do not carry over to the fold they are applied to. The ridge, 1e-3 of the
    standardised columns' unit variance, damps exactly those directions and leaves the others alone.
    Columns without spread get slope 0.
    """
    w = w / w.sum()
    xc = x - w @ x
    yc = y - w @ y
    spread = np.sqrt(w @ (xc * xc))
    usable = spread > 0
    beta = np.zeros(x.shape[1])
    if not usable.any():
        return beta
    z = xc[:, usable] / spread[usable]
    gram = (z * w[:, None]).T @ z  # correlation matrix of the usable columns
    gram[np.diag_indices_from(gram)] += _RIDGE
    coef = np.linalg.solve(gram, (z * w[:, None]).T @ yc)
    beta[usable] = coef / spread[usable]
    return beta
