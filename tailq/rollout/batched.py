"""Batched engine: all rollouts stepped at once, replicating highway-env's ``Vehicle.step``."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from tailq.data.features import FEATURE_SETS
from tailq.rollout.dynamics import (
    from_action,
    limit_acceleration,
    net_gap,
    observe,
    speed_clip,
    to_action,
)
from tailq.rollout.policies import Policy
from tailq.rollout.scenarios import Scenarios
from tailq.rollout.trajectories import Recorder, Rollouts

__all__ = ["simulate_batched"]


def simulate_batched(
    sc: Scenarios, policy: Policy, scenario: np.ndarray, *, feature_set: str = "1d",
    alpha: np.ndarray | None = None, sample: np.ndarray | None = None,
    on_step: Callable[[int], None] | None = None,
) -> Rollouts:
    """Roll out ``policy`` as the follower of rollout r in scenario ``scenario[r]``.

    Per step, exactly as highway-env with ``simulation_frequency = policy_frequency``:
    observe, act, then ``Vehicle.step``: the acceleration goes through ``ContinuousAction``'s
    normalisation and ``clip_actions``' speed rule, the position advances with the *current*
    speed (``x += v dt``), and only then the speed with the acceleration (``v += a dt``): an
    explicit Euler step. The leader replays the log. Positions are vehicle centres, as in
    highway-env, so the two engines agree bit for bit with a deterministic policy.

    Args:
        sc: The scenarios.
        policy: Acts on all live rollouts in one call per step.
        scenario: (R,) scenario index of each rollout.
        feature_set: The trained model's feature set (``"2d"`` adds the constant lanes).
        alpha: (R,) fixed level of each rollout, recorded with it (NaN if none).
        sample: (R,) rollout number within its (scenario, level), recorded with it.
        on_step: Called with the number of scenario-steps after each step (progress bars).
    """
    scenario = np.asarray(scenario, dtype=np.int64)
    n, dt, names = len(scenario), sc.dt, FEATURE_SETS[feature_set]
    rec = Recorder(policy.name, scenario, alpha, sample, sc.steps, dt)
    lf, ll = sc.follower_length[scenario], sc.leader_length[scenario]  # (R,)
    lanes = ((sc.lanes_left[scenario], sc.lanes_right[scenario]) if feature_set == "2d"
             else (None, None))
    x = sc.follower_front[scenario, 0] - lf / 2  # (R,) follower centre, m
    v = sc.follower_v[scenario, 0].copy()  # (R,) m/s
    alive = np.ones(n, dtype=bool)
    for k in range(sc.steps + 1):
        rows = np.flatnonzero(alive)
        x_lead = sc.leader_front[scenario[rows], k] - ll[rows] / 2  # replayed centre
        gap = net_gap(x_lead, ll[rows], x[rows], lf[rows])
        obs = observe(rows, k, gap, v[rows], sc.leader_v[scenario[rows], k], ll[rows],
                      sc.dhw_definition, feature_set,
                      *(None if a is None else a[rows] for a in lanes))
        collided = gap <= 0
        rec.state(rows, k, x[rows] + lf[rows] / 2, v[rows], obs.features, names, collided)
        alive[rows[collided]] = False  # the collision ends the follower's episode
        if k == sc.steps or not alive.any():
            break
        live = ~collided
        obs = _subset(obs, live)
        rows = rows[live]
        a = limit_acceleration(policy.act(obs), obs.v, dt)
        a = speed_clip(from_action(to_action(a)), obs.v)
        x[rows] = x[rows] + v[rows] * dt
        v[rows] = v[rows] + a * dt
        rec.action(rows, k, a)
        if on_step is not None:
            on_step(len(rows))
    return rec.out


def _subset(obs, keep: np.ndarray):
    """The observation of the rows where ``keep`` is True."""
    return type(obs)(rows=obs.rows[keep], step=obs.step, features=obs.features[keep],
                     gap=obs.gap[keep], v=obs.v[keep], v_lead=obs.v_lead[keep])
