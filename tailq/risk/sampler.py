"""Rollouts under a proposal in the batched engine, with their weights and what tuning needs."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
import pandas as pd
import torch

from tailq.risk.events import severity
from tailq.risk.proposal import Proposal, log_weights, mixture_log_weights
from tailq.rollout.batched import simulate_batched
from tailq.rollout.processes import LevelProcess, ProcessPolicy
from tailq.rollout.scenarios import Scenarios
from tailq.rollout.trajectories import Rollouts

__all__ = ["Platoon", "Batch", "MeanPath", "simulate", "seed_of", "failure_frame"]


@dataclass
class Platoon:
    """What drives the M vehicles: the learned model at the ``learned`` positions, the vehicle
    under test (an ``EgoPolicy``) at ``ego``, and the level process's ρ and style."""

    model: torch.nn.Module
    ego_policy: object
    ego: int  # 0-based position of the vehicle under test
    m: int
    rho: float
    style: float
    feature_set: str
    name: str

    @property
    def learned(self) -> np.ndarray:
        """(M,) bool, the positions of learned drivers."""
        return np.arange(self.m) != self.ego


@dataclass
class Batch:
    """R rollouts: per rollout its scenario, log weight log p/q, severity, event and the
    naturalistic log density of the innovations that drove it; per (rollout, position) the
    innovations' sufficient statistics; the trajectories and per-step levels."""

    scenario: np.ndarray  # (R,)
    log_w: np.ndarray  # (R,) float64
    severity: np.ndarray  # (R,)
    event: np.ndarray  # (R,) bool
    log_density: np.ndarray  # (R,)
    x_u0: np.ndarray  # (R, M)
    x_eta: np.ndarray  # (R, M)
    eps_sum: np.ndarray  # (R, M, W)
    eps_count: np.ndarray  # (R, M, W)
    levels: np.ndarray  # (R, M, K+1), NaN where the position was not asked (the ego)
    rollouts: Rollouts
    event_level: float  # the severity at which the event starts


class _Zeros:
    """A generator whose standard normal draws are all 0."""

    def standard_normal(self, n: int) -> np.ndarray:
        return np.zeros(n)


class MeanPath(LevelProcess):
    """The level process with every innovation at its mean: x = μ of the shift (all drivers
    active), so the rollout is deterministic and ``log_ratio`` = Σ μ²/2 over the innovations
    that drove it, the naturalistic log density's distance from its mode, ½‖x‖²."""

    @property
    def rng(self) -> _Zeros:
        return _Zeros()

    @rng.setter
    def rng(self, value) -> None:  # LevelProcess seeds one; its draws are all replaced by 0
        pass


def seed_of(seed: int, *key: int) -> int:
    """An independent stream's seed for one batch of one stage (and shard).

    Example:
        >>> seed_of(0, 1, 2) == seed_of(0, 1, 2) != seed_of(0, 2, 1)
        True
    """
    return int(np.random.SeedSequence([int(seed), *map(int, key)]).generate_state(1)[0])


def simulate(
    sc: Scenarios,
    platoon: Platoon,
    proposal: Proposal,
    scenario: np.ndarray,
    seed: int,
    event: str,
    threshold: float | None,
    rows: np.ndarray | None = None,
    mean_path: bool = False,
) -> Batch:
    """Roll out the platoon of ``scenario[r]`` for every r with innovations from ``proposal``.

    ``rows`` (R,): the proposal row of each rollout (default: its scenario's). ``mean_path``:
    every innovation at its mean instead (:class:`MeanPath`), a
    deterministic rollout whose ``log_w`` is −½‖μ‖² over the innovations it used (with a
    proposal without the defensive share).
    """
    m, rng = platoon.m, np.random.default_rng(seed)
    shift = proposal.shift(scenario if rows is None else rows, sc.steps, rng)
    keep = np.tile(platoon.learned, len(scenario))  # (R M,) the ego's process is never asked
    shift = dataclasses.replace(
        shift, u0=np.where(keep, shift.u0, 0.0), eta=np.where(keep, shift.eta, 0.0)
    )
    process = (MeanPath if mean_path else LevelProcess)(
        np.full(len(scenario) * m, 0.5),
        platoon.rho,
        platoon.style,
        int(rng.integers(2**63)),
        shift=shift,
    )
    learned = ProcessPolicy(platoon.model, process, platoon.name)
    drivers = [platoon.ego_policy if j == platoon.ego else learned for j in range(m)]
    ro = simulate_batched(sc, drivers, scenario, feature_set=platoon.feature_set, name=platoon.name)
    sev, hit, level = severity(ro, sc, m, platoon.ego, event, threshold)
    r_n, w = len(scenario), shift.eps.shape[1]
    density = np.where(keep, process.log_density, 0.0).reshape(r_n, m).sum(axis=1)
    stats = (
        process.x_u0.reshape(r_n, m),
        process.x_eta.reshape(r_n, m),
        process.eps_sum.reshape(r_n, m, w),
        process.eps_count.reshape(r_n, m, w),
    )
    log_w = (
        mixture_log_weights(proposal, np.asarray(scenario), platoon.learned, *stats)
        if proposal.components > 1
        else log_weights(process.log_ratio, m, proposal.defensive)
    )
    return Batch(
        scenario=np.asarray(scenario),
        log_w=log_w,
        severity=sev,
        event=hit,
        log_density=density,
        x_u0=stats[0],
        x_eta=stats[1],
        eps_sum=stats[2],
        eps_count=stats[3],
        levels=process.history.reshape(r_n, m, -1),
        rollouts=ro,
        event_level=level,
    )


def failure_frame(batch: Batch, rows: np.ndarray, m: int) -> pd.DataFrame:
    """Trajectories of the rollouts ``rows`` of a batch with each vehicle's level per step
    (``level``, NaN for the vehicle under test), its weight and log density."""
    ro = batch.rollouts
    vehicles = (rows[:, None] * m + np.arange(m)).ravel()  # (F M,)
    sub = dataclasses.replace(
        ro,
        **{
            f.name: getattr(ro, f.name)[vehicles]
            for f in dataclasses.fields(ro)
            if isinstance(getattr(ro, f.name), np.ndarray)
        },
    )
    frame = sub.to_frame()
    vehicle_row = np.repeat(np.arange(len(vehicles)), sub.valid.sum(axis=1))
    levels = batch.levels.reshape(len(batch.scenario) * m, -1)[vehicles]
    frame["level"] = levels[vehicle_row, frame["step"].to_numpy()]
    rollout = rows[vehicle_row // m]
    frame["row"] = rollout
    frame["log_weight"] = batch.log_w[rollout]
    frame["log_density"] = batch.log_density[rollout]
    frame["severity"] = batch.severity[rollout]
    return frame
