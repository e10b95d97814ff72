"""highway-env vehicles driven by a trained run: learned longitudinal control, MOBIL lanes."""

from __future__ import annotations

import weakref
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from highway_env.road.road import Road
from highway_env.vehicle.behavior import IDMVehicle
from highway_env.vehicle.kinematics import Vehicle

from tailq.data.features import V_EGO_MIN
from tailq.errors import TailqError
from tailq.models.base import level_index
from tailq.rollout.dynamics import limit_acceleration, net_gap, observe
from tailq.rollout.options import SPEED_RANGE
from tailq.rollout.policies import Policy, QuantilePolicy, SampledPolicy
from tailq.rollout.processes import LevelProcess, ProcessPolicy

__all__ = ["Driver", "configure", "TailqVehicle"]


@dataclass
class Driver:
    """The run every :class:`TailqVehicle` created after :func:`configure` drives by."""

    policy: Policy  # a rollout policy: one ``act`` call gives every vehicle's acceleration
    feature_set: str  # "1d" | "2d"
    dhw_definition: str  # the run's dataset's DHW definition
    free_thw: float  # s, the headway of the virtual leader on a free road
    name: str
    per_slot: bool  # the policy keeps a state per vehicle (a LevelProcess): rows are slots
    pools: weakref.WeakKeyDictionary = field(default_factory=weakref.WeakKeyDictionary)


_DRIVER: Driver | None = None


def _load_run(run_dir: str | Path, variant: str | None):
    """The run's model (or its ``variant``: ``gpd``, ``conformal``), summary and prepared
    dataset, through :func:`tailq.load`: the one seam to the model, for this module and
    ``tailq export``."""
    from tailq.api import load
    from tailq.data.dataset import load_prepared

    run = load(run_dir, variant)
    return run.model, run.summary, load_prepared(run.summary["dataset"])


def configure(
    run_dir: str | Path,
    level: float | str | LevelProcess = 0.5,
    *,
    variant: str | None = None,
    seed: int = 0,
) -> Driver:
    """Make every :class:`TailqVehicle` created from now on drive by the run in ``run_dir``.

    Args:
        run_dir: A training run directory (``tailq train``'s output).
        level: A fixed quantile level in (0, 1) (a QR run: one of its trained levels), or
            ``"sample"`` (a fresh α ~ U(0, 1) per vehicle and step: a draw from the model), or
            a :class:`~tailq.rollout.processes.LevelProcess` whose driver i is the i-th
            vehicle created on a road (so it needs at least as many drivers as vehicles).
        variant: ``"gpd"`` or ``"conformal"`` for the run's fitted tail or calibration.
        seed: The sampled levels' seed (``level="sample"``).

    Returns:
        The :class:`Driver` (its ``policy`` is what each simulation frame calls once).
    """
    global _DRIVER
    model, summary, prepared = _load_run(run_dir, variant)
    manifest = prepared.manifest
    name = str(summary.get("name") or model.kind.upper())
    if isinstance(level, LevelProcess):
        policy, per_slot = ProcessPolicy(model, level, f"{name}-process"), True
    elif level == "sample":
        policy, per_slot = SampledPolicy(model, seed, f"{name}-sampled"), False
    elif isinstance(level, int | float) and 0 < float(level) < 1:
        trained = model.fixed_levels
        if trained is not None and level_index(float(level), trained) is None:
            raise TailqError(
                f"level {level} is not among the levels the {name} run was trained for, {trained}"
            )
        policy, per_slot = QuantilePolicy(model, np.array([float(level)]), name), False
    else:
        raise TailqError(f"level={level!r}: must be a level in (0, 1), 'sample' or a LevelProcess")
    _DRIVER = Driver(
        policy,
        str(manifest["feature_set"]),
        str(manifest["dhw_definition"]),
        float(manifest["filters"]["thw_max"]),
        name,
        per_slot,
    )
    return _DRIVER


class _Pool:
    """The tailq vehicles of one road: one policy call per simulation frame for all of them.

    The first vehicle to act in a frame observes every tailq vehicle on the road (the positions
    do not change while vehicles act) and calls the policy once; the others read the result.
    Any vehicle stepping marks it stale for the next frame.
    """

    def __init__(self, driver: Driver, road: Road) -> None:
        self.driver, self.road = driver, weakref.ref(road)
        self.vehicles: list[TailqVehicle] = []
        self.accel: dict[int, float] | None = None  # slot -> m/s^2 of this frame
        self.calls = 0  # policy calls so far

    def register(self, vehicle: TailqVehicle) -> int:
        self.vehicles.append(vehicle)
        return len(self.vehicles) - 1

    def acceleration(self, vehicle: TailqVehicle) -> float:
        if self.accel is None or vehicle.slot not in self.accel:
            self._compute()
        return self.accel[vehicle.slot]

    def _leader(self, car: TailqVehicle, lane_index) -> tuple[float, float, float]:
        """Net gap (m), leader speed (m/s) and length (m) in lane ``lane_index``; without a
        leader, a virtual one at the data's loosest headway, at the vehicle's own speed."""
        road = self.road()
        front, _ = road.neighbour_vehicles(car, lane_index)
        if front is None:
            return self.driver.free_thw * max(car.speed, V_EGO_MIN), car.speed, car.LENGTH
        lane = road.network.get_lane(lane_index)
        s_car = lane.local_coordinates(car.position)[0]
        s_front = lane.local_coordinates(front.position)[0]
        return float(net_gap(s_front, front.LENGTH, s_car, car.LENGTH)), front.speed, front.LENGTH

    def _compute(self) -> None:
        road = self.road()
        on_road = {id(v) for v in road.vehicles}
        cars = [v for v in self.vehicles if id(v) in on_road and not v.crashed]
        # a vehicle changing lanes also heeds the leader in its target lane, as IDMVehicle does
        lanes = [(c, c.lane_index) for c in cars]
        lanes += [(c, c.target_lane_index) for c in cars if c.target_lane_index != c.lane_index]
        self.accel = {}
        if not lanes:
            return
        gap, v_lead, length = (
            np.array(x, dtype=np.float64)
            for x in zip(*(self._leader(c, li) for c, li in lanes), strict=True)
        )
        slots = np.array([c.slot for c, _ in lanes], dtype=np.int64)
        side = [None, None]
        if self.driver.feature_set == "2d":  # lane ids grow to the right in highway-env
            ids = np.array([li[2] for _, li in lanes], dtype=np.float64)
            count = np.array([len(road.network.graph[li[0]][li[1]]) for _, li in lanes])
            side = [ids, count - 1 - ids]
        rows = slots if self.driver.per_slot else np.zeros(len(slots), dtype=np.int64)
        obs = observe(
            rows,
            0,
            gap,
            np.array([c.speed for c, _ in lanes], dtype=np.float64),
            v_lead,
            length,
            self.driver.dhw_definition,
            self.driver.feature_set,
            *side,
        )
        a = self.driver.policy.act(obs)  # (N,) m/s^2
        self.calls += 1
        for slot, value in zip(slots.tolist(), a.tolist(), strict=True):
            self.accel[slot] = min(value, self.accel.get(slot, value))


class TailqVehicle(IDMVehicle):
    """An ``IDMVehicle`` whose acceleration is the configured run's quantile (see
    :func:`configure`); its lane changes stay highway-env's MOBIL (whose incentive and safety
    criteria keep predicting accelerations with IDM, for this vehicle as for the others).

    The acceleration is the policy's, clipped as tailq's engines clip it (``ACCEL_RANGE``, no
    braking into reverse within a frame, ``SPEED_RANGE``), instead of IDM's ±6 m/s^2.
    """

    MIN_SPEED, MAX_SPEED = SPEED_RANGE  # m/s, tailq's engines' range

    def __init__(
        self,
        road: Road,
        position,
        heading: float = 0,
        speed: float = 0,
        target_lane_index=None,
        target_speed: float | None = None,
        route=None,
        enable_lane_change: bool = True,
        timer: float | None = None,
    ) -> None:
        if _DRIVER is None:
            raise TailqError(
                "tailq.highway.TailqVehicle needs a run: call"
                " tailq.highway.configure(run_dir, level=...) first"
            )
        super().__init__(
            road,
            position,
            heading,
            speed,
            target_lane_index,
            target_speed,
            route,
            enable_lane_change,
            timer,
        )
        self.pool = _DRIVER.pools.get(road)
        if self.pool is None:
            self.pool = _DRIVER.pools[road] = _Pool(_DRIVER, road)
        self.slot = self.pool.register(self)

    def act(self, action: dict | str | None = None) -> None:
        if self.crashed:
            return
        self.follow_road()
        if self.enable_lane_change:
            self.change_lane_policy()
        steering = np.clip(
            self.steering_control(self.target_lane_index),
            -self.MAX_STEERING_ANGLE,
            self.MAX_STEERING_ANGLE,
        )
        Vehicle.act(self, {"steering": steering, "acceleration": self.pool.acceleration(self)})

    def step(self, dt: float) -> None:
        self.pool.accel = None  # the next frame observes the new positions
        self.action["acceleration"] = float(
            limit_acceleration(self.action["acceleration"], self.speed, dt)
        )
        super().step(dt)
