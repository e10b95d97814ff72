"""State features of a following vehicle, identical for recordings and simulator state."""

from __future__ import annotations

import numpy as np

__all__ = [
    "FEATURE_SETS",
    "FEATURE_UNITS",
    "ACTION_SETS",
    "ACTION_UNITS",
    "V_EGO_MIN",
    "DHW_MIN",
    "state_features",
]

V_EGO_MIN = 0.1  # m/s, floor on ego speed so that THW stays finite at standstill
DHW_MIN = 0.1  # m, floor on the headway so that inverse TTC stays finite at contact

FEATURE_SETS: dict[str, tuple[str, ...]] = {
    "1d": ("dhw", "thw", "ttc_inv", "v_ego", "v_lead"),
    "2d": ("dhw", "thw", "ttc_inv", "v_ego", "v_lead", "lanes_left", "lanes_right"),
}
FEATURE_UNITS: dict[str, str] = {
    "dhw": "m",
    "thw": "s",
    "ttc_inv": "1/s",
    "v_ego": "m/s",
    "v_lead": "m/s",
    "lanes_left": "lanes",
    "lanes_right": "lanes",
}
ACTION_SETS: dict[str, tuple[str, ...]] = {"1d": ("a_lon",), "2d": ("a_lon", "a_lat")}
ACTION_UNITS: dict[str, str] = {"a_lon": "m/s^2", "a_lat": "m/s^2"}


def state_features(
    dhw: np.ndarray,
    v_ego: np.ndarray,
    v_lead: np.ndarray,
    lanes_left: np.ndarray | None = None,
    lanes_right: np.ndarray | None = None,
    feature_set: str = "1d",
) -> np.ndarray:
    """Feature matrix of following states.

    TTC is encoded as its inverse, ``(v_ego - v_lead) / dhw`` (1/s): it is finite for every
    positive headway, zero when speeds match, negative when the gap opens, and it grows smoothly
    as a collision nears. highD's own ``ttc`` column instead jumps between sentinels and
    +/- infinity, which no network should see.

    Args:
        dhw: Distance headway in m, in the dataset's DHW definition (see the manifest). Shape (N,).
        v_ego: Longitudinal speed of the follower in m/s, positive in the travel direction. (N,)
        v_lead: Longitudinal speed of the leader in m/s. (N,)
        lanes_left: Lanes to the left in the direction of travel (2d only). (N,)
        lanes_right: Lanes to the right in the direction of travel (2d only). (N,)
        feature_set: ``"1d"`` or ``"2d"``, see :data:`FEATURE_SETS`.

    Returns:
        Float64 array of shape (N, F), columns in the order of ``FEATURE_SETS[feature_set]``.

    Example:
        >>> state_features(np.array([20.0]), np.array([20.0]), np.array([18.0]))
        array([[20. ,  1. ,  0.1, 20. , 18. ]])
    """
    if feature_set not in FEATURE_SETS:
        raise ValueError(f"unknown feature set {feature_set!r}; choose from {sorted(FEATURE_SETS)}")
    dhw = np.asarray(dhw, dtype=np.float64)
    v_ego = np.asarray(v_ego, dtype=np.float64)
    v_lead = np.asarray(v_lead, dtype=np.float64)
    thw = dhw / np.maximum(v_ego, V_EGO_MIN)  # s
    ttc_inv = (v_ego - v_lead) / np.maximum(dhw, DHW_MIN)  # 1/s
    columns = [dhw, thw, ttc_inv, v_ego, v_lead]
    if feature_set == "2d":
        if lanes_left is None or lanes_right is None:
            raise ValueError("feature_set '2d' needs lanes_left and lanes_right")
        columns += [np.asarray(lanes_left, np.float64), np.asarray(lanes_right, np.float64)]
    return np.stack(columns, axis=-1)
