"""Multilevel adaptive cross-entropy tuning of the proposal, per scenario or pooled."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from tailq.risk.proposal import Proposal
from tailq.risk.sampler import Batch

__all__ = ["Tuned", "cross_entropy", "ce_update"]


@dataclass
class Tuned:
    """The tuned proposal, the rollouts the stages used, and each stage's record."""

    proposal: Proposal
    rollouts: int
    stages: list[dict] = field(default_factory=list)
    events: int = 0  # event rollouts over all stages
    best: float = np.inf  # the lowest severity reached
    # the design search: per scenario ½‖x*‖² of its design point (inf: none found)
    cost: list[float] | None = None


def _weighted_mean(num: np.ndarray, den: np.ndarray, old: np.ndarray) -> np.ndarray:
    """num / den where den > 0, else the old value (a window no elite driver reached)."""
    return np.where(den > 0, num / np.where(den > 0, den, 1.0), old)


def ce_update(
    proposal: Proposal,
    batch: Batch,
    elite: np.ndarray,
    relevant: dict[str, bool],
    learned: np.ndarray,
    smoothing: float,
    max_shift: float,
    pooled: bool = False,
) -> Proposal:
    """The cross-entropy step of a Gaussian mean-shift family: for each scenario, the new mean
    of every innovation is its likelihood-ratio-weighted mean over the elite rollouts (the
    closed-form minimiser of the weighted cross entropy), smoothed with the old one.
    ``pooled``: one mean for all scenarios, over the elite of all of them (their weights are
    comparable since one proposal drove them all).

    ``relevant`` says which innovations move the levels at all (η only with style > 0, u_0
    unless style = 1, ε_t unless ρ = 1 or style = 1): the others keep zero, since shifting
    them would only add noise to the weights.
    """
    s_n = 1 if pooled else proposal.u0.shape[0]
    sc = np.zeros(len(batch.scenario), np.int64) if pooled else batch.scenario
    w = np.zeros(len(sc))
    for s in np.unique(sc[elite]):
        rows = elite & (sc == s)
        w[rows] = np.exp(batch.log_w[rows] - batch.log_w[rows].max())  # (n,) scaled LR

    def mean(x: np.ndarray, count: np.ndarray | None, old: np.ndarray) -> np.ndarray:
        wx = w.reshape(-1, *([1] * (x.ndim - 1)))
        num = np.zeros((s_n, *x.shape[1:]))
        den = np.zeros((s_n, *x.shape[1:]))
        np.add.at(num, sc, wx * x)
        np.add.at(den, sc, wx * (np.ones_like(x) if count is None else count))
        new = _weighted_mean(num, den, old[:s_n])  # pooled: (1, ...), broadcast below
        mixed = smoothing * new + (1 - smoothing) * old
        mask = learned.reshape(1, -1, *([1] * (x.ndim - 2)))
        return np.clip(np.where(mask, mixed, 0.0), -max_shift, max_shift)

    zero = {k: not v for k, v in relevant.items()}
    u0 = np.zeros_like(proposal.u0) if zero["u0"] else mean(batch.x_u0, None, proposal.u0)
    eta = np.zeros_like(proposal.eta) if zero["eta"] else mean(batch.x_eta, None, proposal.eta)
    eps = (
        np.zeros_like(proposal.eps)
        if zero["eps"]
        else mean(batch.eps_sum, batch.eps_count, proposal.eps)
    )
    return Proposal(u0, eta, eps, proposal.defensive)


def cross_entropy(
    run: Callable[[Proposal, int], Batch],
    scenarios: int,
    m: int,
    windows: int,
    *,
    stages: int,
    elite: float,
    smoothing: float,
    max_shift: float,
    relevant: dict[str, bool],
    learned: np.ndarray,
    pooled: bool = False,
    start: Proposal | None = None,
) -> Tuned:
    """Tune the proposal over at most ``stages`` stages of ``run(proposal, stage)``.

    Multilevel: per scenario, the stage's level is the ``elite`` quantile of its rollouts'
    severities, or the event's own level once an ``elite`` share of them has the event; the
    elite are the rollouts at or below the level (the event rollouts at the event's level).
    Tuning stops when every scenario's level has reached the event. ``pooled``: one proposal for all
    scenarios, one level over all their rollouts, and tuning stops once it reaches the event.
    ``start``: the first stage's proposal (default: the naturalistic law).
    """
    proposal = Proposal.naturalistic(scenarios, m, windows) if start is None else start
    tuned = Tuned(proposal, 0)
    for stage in range(stages):
        batch = run(proposal, stage)
        tuned.rollouts += len(batch.scenario)
        tuned.events += int(batch.event.sum())
        tuned.best = min(tuned.best, float(batch.severity.min()))
        chosen = np.zeros(len(batch.scenario), dtype=bool)
        groups = (
            [np.ones(len(batch.scenario), dtype=bool)]
            if pooled
            else [batch.scenario == s for s in range(scenarios)]
        )
        levels, at_event = np.empty(len(groups)), []
        for g, rows in enumerate(groups):
            gamma = float(np.quantile(batch.severity[rows], elite, method="higher"))
            # the level reaches the event once the events are an elite share themselves: a
            # soft severity passes the event's level before (its events are then too few to
            # tune on), so until then keep tightening by the quantile
            reached = int(batch.event[rows].sum()) >= np.ceil(elite * int(rows.sum()))
            levels[g] = max(gamma, batch.event_level)
            chosen[rows] = batch.event[rows] if reached else batch.severity[rows] <= gamma
            at_event.append(reached)
        done = all(at_event)
        if pooled:  # the scenarios whose rollouts reached the event
            at_event = [
                done and bool(batch.event[batch.scenario == s].any()) for s in range(scenarios)
            ]
        tuned.stages.append(
            {
                "stage": stage,
                "rollouts": int(len(batch.scenario)),
                "event_rate": float(batch.event.mean()),
                "level_median": float(np.median(levels)),
                "scenarios_at_event": int(sum(at_event)),
            }
        )
        proposal = ce_update(
            proposal, batch, chosen, relevant, learned, smoothing, max_shift, pooled
        )
        if done:
            break
    tuned.proposal = proposal
    return tuned
