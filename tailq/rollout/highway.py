"""highway-env reference engine: a straight one-lane road, a log-replay leader, one follower."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from highway_env.envs.common.abstract import AbstractEnv
from highway_env.road.road import Road, RoadNetwork
from highway_env.vehicle.kinematics import Vehicle

from tailq.data.features import FEATURE_SETS
from tailq.rollout.dynamics import (
    ACCEL_RANGE,
    SPEED_RANGE,
    limit_acceleration,
    net_gap,
    observe,
    to_action,
)
from tailq.rollout.policies import Policy
from tailq.rollout.scenarios import Scenarios
from tailq.rollout.trajectories import Recorder, Rollouts

__all__ = ["ReplayVehicle", "FollowerVehicle", "FollowingEnv", "simulate_highway"]


class ReplayVehicle(Vehicle):
    """A leader that replays the log: position and speed are set from it at every step.

    It is not solid, so highway-env never pushes it (no ``impact``), and it ignores actions.
    """

    def __init__(self, road: Road, centre: np.ndarray, speed: np.ndarray, length: float):
        self.LENGTH = float(length)  # instance override before RoadObject computes its diagonal
        super().__init__(road, [float(centre[0]), 0.0], 0.0, float(speed[0]))
        self.solid = False
        self.centre, self.speeds, self.k = centre, speed, 0

    def act(self, action: dict | str | None = None) -> None:
        pass

    def step(self, dt: float) -> None:
        self.k += 1
        self.position = np.array([float(self.centre[self.k]), 0.0])
        self.speed = float(self.speeds[self.k])
        self.on_state_update()


class FollowerVehicle(Vehicle):
    """The controlled follower with the logged length; not solid, so a collision is flagged
    (``hit``) without highway-env's impact push, which would move it before the gap closes."""

    def __init__(self, road: Road, centre: float, speed: float, length: float):
        self.LENGTH = float(length)
        super().__init__(road, [float(centre), 0.0], 0.0, float(speed))
        self.solid = False


class FollowingEnv(AbstractEnv):
    """One follower behind a log-replay leader, longitudinal continuous control only.

    ``config["scenario"]``: ``leader_centre`` and ``leader_speed`` (K+1,), ``leader_length``,
    ``follower_centre``, ``follower_speed``, ``follower_length``. The action range and the
    follower's speed range are widened (see :mod:`tailq.rollout.dynamics`).
    """

    @classmethod
    def default_config(cls) -> dict:
        config = super().default_config()
        config.update({
            "observation": {"type": "Kinematics", "vehicles_count": 2, "absolute": True,
                            "normalize": False, "features": ["presence", "x", "vx"]},
            "action": {"type": "ContinuousAction", "longitudinal": True, "lateral": False,
                       "acceleration_range": ACCEL_RANGE, "speed_range": SPEED_RANGE},
            "simulation_frequency": 25,  # Hz, set to the data's frame rate
            "policy_frequency": 25,  # Hz, one action per frame
            "scenario": None,
        })
        return config

    def _reset(self) -> None:
        sc = self.config["scenario"]
        length = float(np.max(sc["leader_centre"]) - sc["follower_centre"]) + 1000.0  # m
        self.road = Road(network=RoadNetwork.straight_road_network(
            lanes=1, start=float(sc["follower_centre"]) - 100.0, length=length + 100.0,
            speed_limit=None), np_random=self.np_random, record_history=False)
        self.vehicle = FollowerVehicle(self.road, sc["follower_centre"], sc["follower_speed"],
                                       sc["follower_length"])
        self.leader = ReplayVehicle(self.road, sc["leader_centre"], sc["leader_speed"],
                                    sc["leader_length"])
        self.road.vehicles += [self.vehicle, self.leader]

    def _reward(self, action) -> float:
        return 0.0

    def _is_terminated(self) -> bool:
        return bool(self.vehicle.hit)

    def _is_truncated(self) -> bool:
        return self.leader.k >= len(self.leader.centre) - 1


def simulate_highway(
    sc: Scenarios, policy: Policy, scenario: np.ndarray, *, feature_set: str = "1d",
    alpha: np.ndarray | None = None, sample: np.ndarray | None = None,
    on_step: Callable[[int], None] | None = None,
) -> Rollouts:
    """Roll out ``policy`` one rollout at a time in :class:`FollowingEnv` (the reference).

    Same arguments and result as :func:`tailq.rollout.batched.simulate_batched`. A collision is
    the net gap reaching zero or highway-env's own polygon check (``hit``); it ends the rollout.
    """
    scenario = np.asarray(scenario, dtype=np.int64)
    dt, names = sc.dt, FEATURE_SETS[feature_set]
    rec = Recorder(policy.name, scenario, alpha, sample, sc.steps, dt)
    env = None
    for r, i in enumerate(scenario):
        lf, ll = float(sc.follower_length[i]), float(sc.leader_length[i])
        config = {"scenario": {
            "leader_centre": sc.leader_front[i] - ll / 2, "leader_speed": sc.leader_v[i],
            "leader_length": ll, "follower_centre": sc.follower_front[i, 0] - lf / 2,
            "follower_speed": sc.follower_v[i, 0], "follower_length": lf}}
        if env is None:  # the constructor resets once already
            env = FollowingEnv(config | {"simulation_frequency": sc.frame_rate,
                                         "policy_frequency": sc.frame_rate})
        else:
            env.reset(options={"config": config})
        ego, leader = env.unwrapped.vehicle, env.unwrapped.leader
        row = np.array([r])
        lanes = ((sc.lanes_left[i:i + 1], sc.lanes_right[i:i + 1]) if feature_set == "2d"
                 else (None, None))
        for k in range(sc.steps + 1):
            gap = net_gap(np.array([leader.position[0]]), np.array([ll]),
                          np.array([ego.position[0]]), np.array([lf]))
            obs = observe(row, k, gap, np.array([ego.speed]), np.array([leader.speed]),
                          np.array([ll]), sc.dhw_definition, feature_set, *lanes)
            collided = bool(gap[0] <= 0 or ego.hit)
            rec.state(row, k, ego.position[0] + lf / 2, ego.speed, obs.features, names,
                      np.array([collided]))
            if collided or k == sc.steps:
                break
            a = limit_acceleration(policy.act(obs), obs.v, dt)
            env.step(to_action(a))
            rec.action(row, k, ego.action["acceleration"])  # after highway-env's clip_actions
            if on_step is not None:
                on_step(1)
    if env is not None:
        env.close()
    return rec.out
