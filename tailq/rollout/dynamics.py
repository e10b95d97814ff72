"""Longitudinal rules shared by both engines: action limits, headways and policy observations."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from tailq.data.features import state_features
from tailq.rollout.options import ACCEL_RANGE, SPEED_RANGE

__all__ = [
    "DHW_DEFINITIONS",
    "Observation",
    "limit_acceleration",
    "to_action",
    "from_action",
    "speed_clip",
    "net_gap",
    "headway",
    "observe",
]

DHW_DEFINITIONS = ("front_to_rear", "front_to_front")


@dataclass
class Observation:
    """What a policy sees of N rollouts at one step (all arrays (N,))."""

    rows: np.ndarray  # rollout indices into the engine's batch
    step: int
    features: np.ndarray  # (N, F) from ``state_features``, physical units
    gap: np.ndarray  # m, net gap (leader rear - follower front), whatever the DHW definition
    v: np.ndarray  # m/s, follower speed
    v_lead: np.ndarray  # m/s, leader speed

    def subset(self, keep: np.ndarray) -> Observation:
        """The observation of the rows at indices (or where the mask) ``keep``."""
        return Observation(
            rows=self.rows[keep],
            step=self.step,
            features=self.features[keep],
            gap=self.gap[keep],
            v=self.v[keep],
            v_lead=self.v_lead[keep],
        )


def limit_acceleration(
    a: np.ndarray,
    v: np.ndarray,
    dt: float,
    accel_range: tuple[float, float] = ACCEL_RANGE,
) -> np.ndarray:
    """The policy's acceleration clipped to the control range, never braking into reverse.

    A quantile model can ask for braking at standstill; highD vehicles never reverse, so the
    deceleration is capped at the one that stops the vehicle within the step.

    Example:
        >>> limit_acceleration(np.array([20.0, -9.0, -9.0]), np.array([30.0, 30.0, 0.1]), 0.04)
        array([15. , -9. , -2.5])
    """
    a = np.clip(np.asarray(a, dtype=np.float64), *accel_range)
    return np.maximum(a, -np.asarray(v, dtype=np.float64) / dt)


def to_action(a: np.ndarray, accel_range: tuple[float, float] = ACCEL_RANGE) -> np.ndarray:
    """Acceleration (m/s^2) to highway-env's normalised ``ContinuousAction`` in [-1, 1].

    Example:
        >>> to_action(np.array([-15.0, 0.0, 7.5]))
        array([-1. ,  0. ,  0.5])
    """
    lo, hi = accel_range
    return (np.asarray(a, dtype=np.float64) - lo) * 2.0 / (hi - lo) - 1.0


def from_action(u: np.ndarray, accel_range: tuple[float, float] = ACCEL_RANGE) -> np.ndarray:
    """highway-env's ``utils.lmap`` of a normalised action back to m/s^2, operation for operation,
    so that the batched engine carries the same rounding as ``ContinuousAction.get_action``.

    Example:
        >>> from_action(to_action(np.array([2.5])))
        array([2.5])
    """
    lo, hi = accel_range
    return lo + (np.clip(u, -1.0, 1.0) - -1.0) * (hi - lo) / (1.0 - -1.0)


def speed_clip(
    a: np.ndarray,
    v: np.ndarray,
    speed_range: tuple[float, float] = SPEED_RANGE,
) -> np.ndarray:
    """highway-env's ``Vehicle.clip_actions`` for a non-crashed vehicle, vectorised.

    Outside the speed range the acceleration is pulled back toward it at 1 s^-1 (not a hard
    clip), exactly as highway-env does, so the batched engine reproduces it bit for bit.

    Example:
        >>> speed_clip(np.array([1.0, 1.0, -1.0]), np.array([81.0, 30.0, -0.5]))
        array([-1. ,  1. ,  0.5])
    """
    v_min, v_max = speed_range
    a = np.asarray(a, dtype=np.float64)
    return np.where(
        v > v_max,
        np.minimum(a, 1.0 * (v_max - v)),
        np.where(v < v_min, np.maximum(a, 1.0 * (v_min - v)), a),
    )


def net_gap(
    leader_centre: np.ndarray,
    leader_length: np.ndarray,
    follower_centre: np.ndarray,
    follower_length: np.ndarray,
) -> np.ndarray:
    """Leader rear minus follower front (m) from highway-env's centre positions.

    Both engines evaluate this same expression so that their gaps agree to the last bit.

    Example:
        >>> net_gap(np.array([30.0]), np.array([4.0]), np.array([0.0]), np.array([5.0]))
        array([25.5])
    """
    return (leader_centre - leader_length / 2) - (follower_centre + follower_length / 2)


def headway(gap: np.ndarray, leader_length: np.ndarray, definition: str) -> np.ndarray:
    """DHW in the dataset's definition from the net gap (m).

    Example:
        >>> headway(np.array([10.0]), np.array([4.5]), "front_to_front")
        array([14.5])
    """
    if definition == "front_to_rear":
        return np.asarray(gap, dtype=np.float64)
    if definition == "front_to_front":
        return np.asarray(gap, dtype=np.float64) + leader_length
    raise ValueError(f"unknown dhw_definition {definition!r}; choose from {DHW_DEFINITIONS}")


def observe(
    rows: np.ndarray,
    step: int,
    gap: np.ndarray,
    v: np.ndarray,
    v_lead: np.ndarray,
    leader_length: np.ndarray,
    definition: str,
    feature_set: str,
    lanes_left: np.ndarray | None = None,
    lanes_right: np.ndarray | None = None,
) -> Observation:
    """The policy observation, with features from the ONE feature function of the data.

    Example:
        >>> o = observe(np.arange(1), 0, np.array([20.0]), np.array([20.0]), np.array([18.0]),
        ...             np.array([4.0]), "front_to_rear", "1d")
        >>> o.features
        array([[20. ,  1. ,  0.1, 20. , 18. ]])
    """
    dhw = headway(gap, leader_length, definition)
    features = state_features(dhw, v, v_lead, lanes_left, lanes_right, feature_set=feature_set)
    return Observation(rows=rows, step=step, features=features, gap=gap, v=v, v_lead=v_lead)
