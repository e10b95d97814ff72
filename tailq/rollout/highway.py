"""highway-env reference engine: a straight one-lane road, a log-replay leader, a platoon."""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np
from highway_env.envs.common.abstract import AbstractEnv
from highway_env.road.road import Road, RoadNetwork
from highway_env.vehicle.kinematics import Vehicle

from tailq.data.features import FEATURE_SETS
from tailq.rollout.dynamics import limit_acceleration, net_gap, observe, to_action
from tailq.rollout.options import ACCEL_RANGE, SPEED_RANGE
from tailq.rollout.platoon import as_drivers, driver_groups, start_state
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
    """A controlled vehicle with its own length; not solid, so a collision is flagged
    (``hit``) without highway-env's impact push, which would move it before the gap closes."""

    def __init__(self, road: Road, centre: float, speed: float, length: float):
        self.LENGTH = float(length)
        super().__init__(road, [float(centre), 0.0], 0.0, float(speed))
        self.solid = False


class FollowingEnv(AbstractEnv):
    """M controlled vehicles in a line behind a log-replay leader, longitudinal control only.

    ``config["scenario"]``: ``leader_centre`` and ``leader_speed`` (K+1,), ``leader_length``,
    and ``follower_centre``, ``follower_speed``, ``follower_length``, each a number (one
    follower) or (M,) front to back. Actions are tuples of M ``ContinuousAction`` arrays
    (``MultiAgentAction``). The action range and the speed range are widened (see
    :mod:`tailq.rollout.dynamics`).
    """

    @classmethod
    def default_config(cls) -> dict:
        config = super().default_config()
        config.update(
            {
                "observation": {
                    "type": "Kinematics",
                    "vehicles_count": 2,
                    "absolute": True,
                    "normalize": False,
                    "features": ["presence", "x", "vx"],
                },
                "action": {
                    "type": "MultiAgentAction",
                    "action_config": {
                        "type": "ContinuousAction",
                        "longitudinal": True,
                        "lateral": False,
                        "acceleration_range": ACCEL_RANGE,
                        "speed_range": SPEED_RANGE,
                    },
                },
                "simulation_frequency": 25,  # Hz, set to the data's frame rate
                "policy_frequency": 25,  # Hz, one action per frame
                "scenario": None,
            }
        )
        return config

    def _reset(self) -> None:
        sc = self.config["scenario"]
        centres = np.atleast_1d(np.asarray(sc["follower_centre"], dtype=np.float64))  # (M,)
        speeds = np.broadcast_to(np.asarray(sc["follower_speed"], np.float64), centres.shape)
        lengths = np.broadcast_to(np.asarray(sc["follower_length"], np.float64), centres.shape)
        start = float(centres.min()) - 100.0  # m
        length = float(np.max(sc["leader_centre"]) - start) + 1000.0  # m
        self.road = Road(
            network=RoadNetwork.straight_road_network(
                lanes=1, start=start, length=length, speed_limit=None
            ),
            np_random=self.np_random,
            record_history=False,
        )
        self.controlled_vehicles = [
            FollowerVehicle(self.road, c, v, n)
            for c, v, n in zip(centres, speeds, lengths, strict=True)
        ]
        self.leader = ReplayVehicle(
            self.road, sc["leader_centre"], sc["leader_speed"], sc["leader_length"]
        )
        self.road.vehicles += [*self.controlled_vehicles, self.leader]

    def _reward(self, action) -> float:
        return 0.0

    def _is_terminated(self) -> bool:
        return False  # the engine ends each vehicle's episode itself (see simulate_highway)

    def _is_truncated(self) -> bool:
        return self.leader.k >= len(self.leader.centre) - 1


def simulate_highway(
    sc: Scenarios,
    drivers: Policy | Sequence[Policy],
    scenario: np.ndarray,
    *,
    feature_set: str = "1d",
    alpha: np.ndarray | None = None,
    sample: np.ndarray | None = None,
    name: str | None = None,
    on_step: Callable[[int], None] | None = None,
) -> Rollouts:
    """Roll out the platoon one rollout at a time in :class:`FollowingEnv` (the reference).

    Same arguments and result as :func:`tailq.rollout.batched.simulate_batched`. A vehicle
    collides when its net gap reaches zero or highway-env's polygon check (``_is_colliding``)
    finds it overlapping the vehicle ahead; that ends its episode and those of the vehicles
    behind it, which leave the road.
    """
    drivers = as_drivers(drivers)
    scenario = np.asarray(scenario, dtype=np.int64)
    m, dt, names = len(drivers), sc.dt, FEATURE_SETS[feature_set]
    rec = Recorder(
        name or drivers[0].name, scenario, alpha, sample, sc.steps, dt, [d.name for d in drivers]
    )
    front, speed, lengths = start_state(sc, scenario, m)  # (R, M)
    groups, env = driver_groups(drivers), None
    for r, i in enumerate(scenario):
        ll, lf = float(sc.leader_length[i]), lengths[r]
        config = {
            "scenario": {
                "leader_centre": sc.leader_front[i] - ll / 2,
                "leader_speed": sc.leader_v[i],
                "leader_length": ll,
                "follower_centre": front[r] - lf / 2,
                "follower_speed": speed[r],
                "follower_length": lf,
            }
        }
        if env is None:  # the constructor resets once already
            env = FollowingEnv(
                config | {"simulation_frequency": sc.frame_rate, "policy_frequency": sc.frame_rate}
            )
        else:
            env.reset(options={"config": config})
        cars = env.unwrapped.controlled_vehicles
        ahead = [env.unwrapped.leader, *cars[:-1]]
        lanes = (
            (np.full(m, sc.lanes_left[i]), np.full(m, sc.lanes_right[i]))
            if feature_set == "2d"
            else (None, None)
        )
        alive = np.ones(m, dtype=bool)
        agents = r * m + np.arange(m)  # (M,) rows of this rollout's vehicles
        for k in range(sc.steps + 1):
            x = np.array([c.position[0] for c in cars])  # (M,) centres, m
            x_ahead = np.array([c.position[0] for c in ahead])
            ll_ahead = np.array([c.LENGTH for c in ahead])
            gap = net_gap(x_ahead, ll_ahead, x, lf)
            v = np.array([c.speed for c in cars])
            v_ahead = np.array([c.speed for c in ahead])
            live = np.flatnonzero(alive)
            obs = observe(
                agents[live],
                k,
                gap[live],
                v[live],
                v_ahead[live],
                ll_ahead[live],
                sc.dhw_definition,
                feature_set,
                *(None if a is None else a[live] for a in lanes),
            )
            collided = np.array(
                [
                    alive[j] and bool(gap[j] <= 0 or cars[j]._is_colliding(ahead[j], 0)[0])
                    for j in range(m)
                ]
            )
            rec.state(
                agents[live],
                k,
                x[live] + lf[live] / 2,
                v[live],
                obs.features,
                names,
                collided[live],
            )
            ended = alive & np.logical_or.accumulate(collided)
            for j in np.flatnonzero(ended):
                env.unwrapped.road.vehicles.remove(cars[j])
            alive &= ~ended
            if k == sc.steps or not alive.any():
                break
            a = np.zeros(m)  # m/s^2; vehicles off the road take no action
            for policy, positions in groups:
                sel = np.flatnonzero(np.isin(live, positions) & alive[live])
                if len(sel):
                    sub = obs.subset(sel)
                    a[live[sel]] = limit_acceleration(policy.act(sub), sub.v, dt)
            env.step(tuple(to_action(a[j : j + 1]) for j in range(m)))
            acting = np.flatnonzero(alive)
            # after highway-env's clip_actions
            rec.action(
                agents[acting], k, np.array([cars[j].action["acceleration"] for j in acting])
            )
            if on_step is not None:
                on_step(len(acting))
    if env is not None:
        env.close()
    return rec.out
