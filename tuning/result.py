"""What both tuners return: the optimiser's result and its history with named columns; a held-out score.

The gradient tuner (:func:`pamjax.tuning.tune.tune`) and CMA-ES (:func:`pamjax.tuning.cmaes.tune_cmaes`)
record the same columns, one row per gradient step or generation, so the report, ``history.csv``,
the plots and the race read one layout, and the checkpoints store it as one array
(:meth:`History.to_array` / :meth:`History.from_array`: the only place that knows the order).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
from scipy import stats

# a held-out rollout costing more than this × the median is a *tail* rig: the limit cycles of
# docs/results.md ("The judge's tail") cost 16-360× the median, the worst of the other rigs under 2×
TAIL_FACTOR = 10.0


def tail_rate_upper(n_tail: int, n: int, confidence: float = 0.95) -> float:
    """One-sided upper confidence bound on the set's tail rate after ``n_tail`` tail rigs among
    ``n`` (Clopper–Pearson, from the beta distribution). Why: a tail of one rig in a few hundred
    decides the held-out mean, and 0 of 256 still allows 1.2 % at 95 %."""
    if n <= 0:
        return float("nan")
    if n_tail >= n:
        return 1.0
    return float(stats.beta.ppf(confidence, n_tail + 1, n - n_tail))


@dataclasses.dataclass(frozen=True)
class History:
    """The optimiser's record, S rows.

    step (S,): the step's or generation's index, from 0. cost (S,): the objective it saw — the
    minibatch's for the gradient tuner, the best candidate's of the generation for CMA-ES.
    grad_norm (S,): |∇| of the minibatch objective (NaN for CMA-ES). log_gains (S, P): the
    iterate after the step (CMA-ES: the search mean), log of the tuned gains. selection (S,): the
    iterate's cost on the selection batch where it was scored, NaN elsewhere.
    """

    step: np.ndarray
    cost: np.ndarray
    grad_norm: np.ndarray
    log_gains: np.ndarray
    selection: np.ndarray

    def __len__(self) -> int:
        return int(self.step.shape[0])

    @staticmethod
    def row(step: int, cost: float, grad_norm: float, log_gains, selection: float = math.nan) -> list[float]:
        """One row as the loops collect it (see :meth:`from_rows`)."""
        return [float(step), float(cost), float(grad_norm), *map(float, np.ravel(log_gains)), float(selection)]

    @classmethod
    def from_rows(cls, rows, n_params: int) -> History:
        return cls.from_array(np.asarray(rows, float).reshape(len(rows), 4 + n_params), n_params)

    @classmethod
    def from_array(cls, a: np.ndarray, n_params: int) -> History:
        """From the (S, 4 + P) array of :meth:`to_array`; ValueError if it has another width."""
        a = np.asarray(a, float)
        if a.size == 0:
            a = a.reshape(0, 4 + n_params)
        if a.ndim != 2 or a.shape[1] != 4 + n_params:
            raise ValueError(f"a history of {n_params} gains has {4 + n_params} columns, not {a.shape[1:]}")
        return cls(a[:, 0].astype(int), a[:, 1], a[:, 2], a[:, 3:-1], a[:, -1])

    def to_array(self) -> np.ndarray:
        """(S, 4 + P): step, cost, grad_norm, log-gains…, selection."""
        return np.column_stack([self.step, self.cost, self.grad_norm, self.log_gains, self.selection]).reshape(
            len(self), 4 + self.log_gains.shape[-1]
        )

    def rows(self) -> list[list[float]]:
        return self.to_array().tolist()

    def scored(self) -> int:
        """How many iterates were scored on the selection batch."""
        return int(np.isfinite(self.selection).sum())


@dataclasses.dataclass(frozen=True)
class TuneResult:
    """A finished optimisation (before validation: :func:`pamjax.tuning.session.run` adds that).

    gains: the tuned gains pytree; log_gains (P,): their logs. history: :class:`History`.
    lo, hi (P,): the log-gain box. selected: which iterate was returned ("last", "final",
    "scored", "start" for the gradient tuner; "final (CMA-ES mean)"); selected_step: the scored
    step returned, else None. times: seconds of optimisation at the end of each step (compilation
    excluded, ``compile_s`` apart). steps_done: steps or generations in total, a resumed run's
    earlier ones included. n_rollouts: closed-loop rollouts the optimiser ran (None: the caller
    counts them from its settings). line_search_choices: the multiplier taken at each step
    (empty without ``line_search``). mixed_alpha: the mixed estimator's weight α of the first
    order at each step of this call (empty with the first-order estimator). spent_s: the seconds
    of optimisation a resumed run had spent before this call (0 for a fresh one).
    """

    gains: object
    log_gains: np.ndarray
    history: History
    lo: np.ndarray
    hi: np.ndarray
    selected: str
    selected_step: int | None
    times: tuple
    compile_s: float
    steps_done: int
    n_rollouts: int | None = None
    line_search_choices: tuple = ()
    mixed_alpha: tuple = ()
    spent_s: float = 0.0

    @property
    def optimisation_s(self) -> float:
        """Seconds of optimisation of the whole run, a resumed run's before its checkpoint included."""
        return self.times[-1] if self.times else self.spent_s


@dataclasses.dataclass(frozen=True)
class Validation:
    """A held-out score of one set of gains (:func:`pamjax.tuning.tune.validate`) over n rollouts.

    cost_mean, cost_se, cost_p95: the objective's mean, the mean's standard error and the 95th
    percentile; L2_deg_mean, L2_deg_p95: the
    same of L2[e] per axis (x, y), degrees; u_tv_per_s_mean: the command's mean total variation
    per second (chattering); n_diverged: rollouts that diverged; costs (n,): each rollout's
    objective (NaN where it diverged; the statistics skip those); draws (n, P): the held-out
    rigs' uncertainty draws (:func:`pamjax.uncertainty.sample`; None for the nominal rig).
    The tail: cost_median; n_tail, the rollouts above :data:`TAIL_FACTOR` × the median (limit
    cycles); tail_rate_upper, the 95 % upper bound on the set's tail rate (:func:`tail_rate_upper`);
    cost_mean_body, the mean of the other rollouts. tracking_mean: the mean over the rollouts of
    Σ over the axes of L2[e]² (deg²), the default objective's tracking term
    (:func:`pamjax.metrics.tracking_cost`).
    """

    cost_mean: float
    cost_se: float
    cost_p95: float
    L2_deg_mean: list
    L2_deg_p95: list
    u_tv_per_s_mean: float
    n_diverged: int
    costs: np.ndarray
    draws: np.ndarray | None = None
    cost_median: float = float("nan")
    n_tail: int = 0
    tail_rate_upper: float = float("nan")
    cost_mean_body: float = float("nan")
    tracking_mean: float = float("nan")

    @classmethod
    def of(cls, costs, metrics, draws=None) -> Validation:
        """The score of per-rollout ``costs`` (n,) and metrics (``pamjax.metrics.metrics``, each (n, ...))."""
        l2 = np.asarray(metrics["L2_deg"])
        costs = np.asarray(costs, float)
        finite = int(np.isfinite(costs).sum())
        median = float(np.nanmedian(costs)) if finite else float("nan")
        tail = costs > TAIL_FACTOR * median  # NaN compares False: a diverged rollout is counted apart
        body = costs[np.isfinite(costs) & ~tail]
        return cls(
            cost_mean=float(np.nanmean(costs)),
            # NaN for one rollout: no spread to estimate
            cost_se=float(np.nanstd(costs, ddof=1) / np.sqrt(finite)) if finite > 1 else float("nan"),
            cost_p95=float(np.nanpercentile(costs, 95)),
            L2_deg_mean=np.nanmean(l2, axis=0).tolist(),
            L2_deg_p95=np.nanpercentile(l2, 95, axis=0).tolist(),
            u_tv_per_s_mean=float(np.nanmean(np.asarray(metrics["u_tv_per_s"]))),
            n_diverged=int(np.asarray(metrics["diverged"]).sum()),
            costs=costs,
            draws=None if draws is None else np.asarray(draws),
            cost_median=median,
            n_tail=int(tail.sum()),
            tail_rate_upper=tail_rate_upper(int(tail.sum()), finite),
            cost_mean_body=float(body.mean()) if body.size else float("nan"),
            tracking_mean=float(np.nanmean(np.sum(l2**2, axis=-1))),
        )

    def breakdown(self, w_tv: float) -> dict:
        """The default objective's mean split into its terms (``report.json``'s ``breakdown``):
        ``chattering_penalty`` w_tv times the command's mean total variation per second,
        ``tracking_and_pressure`` the rest of the mean, and ``tracking`` the mean squared posture
        error alone (deg²; the pressure penalty and a user's terms are the difference)."""
        return {
            "tracking_and_pressure": self.cost_mean - w_tv * self.u_tv_per_s_mean,
            "chattering_penalty": w_tv * self.u_tv_per_s_mean,
            "tracking": self.tracking_mean,
        }

    def summary(self) -> dict:
        """The statistics as ``report.json`` holds them (every field but the per-rollout costs and draws)."""
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self) if f.name not in ("costs", "draws")}
