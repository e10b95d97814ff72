"""Multilevel adaptive cross-entropy tuning of the proposal, per scenario or pooled."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from tailq.risk.proposal import Proposal, component_log_ratios
from tailq.risk.sampler import Batch

__all__ = ["Tuned", "cross_entropy", "ce_update", "mixture_update"]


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
    # the covering searches (risk.cover): their free shifts, costs (S, K), and which of the
    # J + K components were kept (S, J + K)
    cover: dict | None = None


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


def mixture_update(
    proposal: Proposal,
    batch: Batch,
    relevant: dict[str, bool],
    learned: np.ndarray,
    max_shift: float,
    min_ess: float,
) -> tuple[Proposal, np.ndarray]:
    """One cross-entropy (EM) step of a Gaussian mixture of mean shifts (Kurtz and Song
    2013): every component's new mean is the mean of the innovations over the batch's event
    rollouts weighted by their importance weight times the component's responsibility
    q_j / Σ_l q_l (its share of the mixture density at the rollout), i.e. the conditional
    mean of the innovations given the event, in that component's part of the event set;
    the minimiser of the cross entropy to the zero-variance law p(x | event) within the
    family. A component whose share of the event rollouts (the sum of its responsibilities)
    or their weights' effective size is below ``min_ess`` keeps its mean (too few to
    estimate one). Returns the new proposal and each component's smaller of the two.
    """
    c = proposal.components
    s = component_log_ratios(
        proposal, batch.scenario, learned, batch.x_u0, batch.x_eta, batch.eps_sum, batch.eps_count
    )  # (R, C)
    log_r = s - np.logaddexp.reduce(s, axis=1, keepdims=True)  # (R, C) responsibilities
    log_v = batch.log_w[:, None] + log_r
    rows = (batch.scenario[:, None] * c + np.arange(c)).ravel()  # each rollout per component
    log_v = np.where(batch.event[:, None], log_v, -np.inf).ravel()
    top = np.full(len(proposal.u0), -np.inf)
    np.maximum.at(top, rows, log_v)
    v = np.where(np.isfinite(log_v), np.exp(log_v - top[rows]), 0.0)
    num, den = np.zeros(len(top)), np.zeros(len(top))
    np.add.at(num, rows, v)
    np.add.at(den, rows, v**2)
    ess = np.where(den > 0, num**2 / np.where(den > 0, den, 1.0), 0.0)  # (S C,)
    owned = np.zeros(len(top))  # the event rollouts each component accounts for
    np.add.at(owned, rows, np.where(batch.event[:, None], np.exp(log_r), 0.0).ravel())
    ess = np.minimum(ess, owned)
    spread = Batch(
        scenario=rows,
        log_w=np.where(v > 0, np.log(np.where(v > 0, v, 1.0)), -np.inf),
        severity=np.zeros(len(rows)),
        event=v > 0,
        log_density=np.zeros(len(rows)),
        **{
            k: np.repeat(getattr(batch, k), c, axis=0)
            for k in ("x_u0", "x_eta", "eps_sum", "eps_count")
        },
        levels=np.empty(0),
        rollouts=None,
        event_level=batch.event_level,
    )
    new = ce_update(proposal, spread, spread.event, relevant, learned, 1.0, max_shift)
    keep = ess < min_ess
    for name in ("u0", "eta", "eps"):
        old, upd = getattr(proposal, name), getattr(new, name)
        upd[keep] = old[keep]
    new.defensive, new.components = proposal.defensive, c
    return new, ess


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
