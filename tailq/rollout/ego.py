"""The vehicle under test: a small protocol, the IDM and ACC references, and loading by path."""

from __future__ import annotations

import importlib
import inspect
import typing
from dataclasses import dataclass, fields
from typing import Protocol, runtime_checkable

import numpy as np

from tailq.data.features import DHW_MIN
from tailq.errors import TailqError
from tailq.rollout.dynamics import Observation
from tailq.rollout.options import IDMParams

__all__ = [
    "VehicleUnderTest",
    "IDM",
    "ACC",
    "EgoPolicy",
    "load_ego",
    "idm_acceleration",
    "IDM_DEFAULTS",
]


@runtime_checkable
class VehicleUnderTest(Protocol):
    """What ``rollout.ego=<module:Class>`` names: a class whose instances map the observation of
    N vehicles to their accelerations.

    ``act(v, gap, v_lead)`` gets arrays (N,): own speed (m/s), net gap to the vehicle ahead
    (leader rear minus own front, m) and that vehicle's speed (m/s); it returns (N,)
    accelerations in m/s^2. One instance drives every rollout at once, so it must be
    vectorised and stateless across rows (keep per-row state indexed by position if needed).
    The engines clip the result to :data:`~tailq.rollout.options.ACCEL_RANGE` and never let a
    vehicle reverse. The constructor's keyword arguments come from ``rollout.ego_params``.
    """

    def act(self, v: np.ndarray, gap: np.ndarray, v_lead: np.ndarray) -> np.ndarray: ...


def idm_acceleration(
    v: np.ndarray,
    gap: np.ndarray,
    v_lead: np.ndarray,
    *,
    a_max: float,
    b: float,
    time_headway: float,
    s0: float,
    v0: float,
    delta: float,
) -> np.ndarray:
    """The Intelligent Driver Model (Treiber, Hennecke & Helbing 2000) on the net gap (m/s^2).

    Example:
        >>> idm_acceleration(np.array([30.0]), np.array([47.0]), np.array([30.0]), a_max=1.0,
        ...                  b=1.5, time_headway=1.5, s0=2.0, v0=33.3, delta=4.0).round(3)
        array([-0.659])
    """
    s_star = s0 + np.maximum(0.0, v * time_headway + v * (v - v_lead) / (2.0 * np.sqrt(a_max * b)))
    gap = np.maximum(gap, DHW_MIN)  # m; at contact the episode ends anyway
    return a_max * (1.0 - (v / v0) ** delta - (s_star / gap) ** 2)


class IDM(IDMParams):
    """The IDM as a vehicle under test, with Treiber et al.'s (2000) highway values (its
    parameters, and so the ``rollout.idm`` config, are :class:`IDMParams`)."""

    def act(self, v: np.ndarray, gap: np.ndarray, v_lead: np.ndarray) -> np.ndarray:
        return idm_acceleration(v, gap, v_lead, **vars(self))


IDM_DEFAULTS = {f.name: f.default for f in fields(IDM)}  # the IDM's parameters by name


@dataclass
class ACC:
    """Adaptive cruise control with a constant time gap and a braking limit.

    ``a = k_gap (gap - s0 - time_gap v) + k_speed (v_lead - v)``, capped by cruise control
    ``k_cruise (v_set - v)`` and clipped to ``[-brake_max, accel_max]``. A constant-time-gap law
    of this form is string stable iff ``k_gap time_gap^2 + 2 k_speed time_gap >= 2`` (its speed
    transfer function ``(k_speed s + k_gap) / (s^2 + (k_speed + k_gap time_gap) s + k_gap)``
    never exceeds 1); the defaults give 2.73. The braking limit is ISO 15622's 3.5 m/s^2, so a
    leader braking harder can make it collide: the point of testing it.

    Example:
        >>> ACC().act(np.array([30.0, 30.0]), np.array([44.0, 10.0]), np.array([30.0, 20.0]))
        array([ 0. , -3.5])
    """

    time_gap: float = 1.4  # s
    s0: float = 2.0  # m, standstill gap
    k_gap: float = 0.25  # 1/s^2
    k_speed: float = 0.8  # 1/s
    k_cruise: float = 0.4  # 1/s
    v_set: float = 33.3  # m/s, set speed
    accel_max: float = 2.0  # m/s^2
    brake_max: float = 3.5  # m/s^2

    def act(self, v: np.ndarray, gap: np.ndarray, v_lead: np.ndarray) -> np.ndarray:
        follow = self.k_gap * (gap - self.s0 - self.time_gap * v) + self.k_speed * (v_lead - v)
        return np.clip(
            np.minimum(follow, self.k_cruise * (self.v_set - v)), -self.brake_max, self.accel_max
        )


class EgoPolicy:
    """A :class:`VehicleUnderTest` as a rollout policy; its output is checked every step."""

    def __init__(self, ego: VehicleUnderTest, name: str) -> None:
        self.ego, self.name = ego, name

    def act(self, obs: Observation) -> np.ndarray:
        try:
            a = np.asarray(
                self.ego.act(obs.v.copy(), obs.gap.copy(), obs.v_lead.copy()), dtype=np.float64
            )
        except (Exception, SystemExit) as err:  # the user's code: its failure is one line
            raise TailqError(
                f"rollout.ego: {self.name}.act raised {_raised(err)} at step {obs.step}"
            ) from None
        if a.shape != obs.v.shape or not np.isfinite(a).all():
            raise TailqError(
                f"rollout.ego: {self.name}.act returned {_describe(a, obs.rows)}"
                f" at step {obs.step} for {len(obs.v)} vehicles; it must return"
                f" {len(obs.v)} finite accelerations (m/s^2)"
            )
        return a


def _describe(a: np.ndarray, rows: np.ndarray) -> str:
    """What is wrong with an output, naming the first bad vehicle's row (r M + j)."""
    if a.shape != rows.shape:
        return f"an array of shape {a.shape}"
    bad = np.flatnonzero(~np.isfinite(a))
    return f"{a[bad[0]]} for row {rows[bad[0]]}"


def _raised(err: BaseException) -> str:
    """An exception of the user's code as ``Type: first line``."""
    text = str(err).strip()
    return type(err).__name__ + (f": {text.splitlines()[0]}" if text else "")


def _check_types(cls: type, attr: str, params: dict) -> None:
    """Numbers for the constructor's float and int parameters (``{time_gap: abc}`` would
    fail later, inside act)."""
    try:
        hints = typing.get_type_hints(cls.__init__)
    except Exception:  # unresolvable annotations: nothing to check them against
        return
    for name, value in params.items():
        want = hints.get(name)
        number = isinstance(value, int | float) and not isinstance(value, bool)
        if (
            want is float
            and not number
            or want is int
            and not (number and float(value).is_integer())
        ):
            raise TailqError(
                f"rollout.ego_params.{name}={value!r}: {attr} takes a number"
                f" ({want.__name__}) there"
            )


def load_ego(path: str, params: dict | None = None) -> EgoPolicy:
    """The vehicle under test named ``module:Class``, built with ``params`` (``rollout.ego``,
    ``rollout.ego_params``).

    Example:
        >>> load_ego("tailq.rollout.ego:ACC", {"time_gap": 2.0}).ego.time_gap
        2.0
    """
    module_name, sep, attr = str(path).partition(":")
    if not sep or not all(part.isidentifier() for part in (*module_name.split("."), attr)):
        raise TailqError(
            f"rollout.ego={path!r}: expected <module>:<Class>, an importable"
            " dotted module name and a class name, e.g. tailq.rollout.ego:ACC"
        )
    try:
        module = importlib.import_module(module_name)
    except (Exception, SystemExit) as err:  # its import runs the user's code
        raise TailqError(
            f"rollout.ego={path!r}: cannot import {module_name!r} ({_raised(err)})"
        ) from None
    cls = getattr(module, attr, None)
    if cls is None or not callable(cls):
        raise TailqError(f"rollout.ego={path!r}: {module_name} has no class {attr!r}")
    params = dict(params or {})
    try:
        inspect.signature(cls).bind(**params)
    except (TypeError, ValueError) as err:
        raise TailqError(
            f"rollout.ego_params={params}: {attr} does not take them ({err})"
        ) from None
    if isinstance(cls, type):
        _check_types(cls, attr, params)
    try:
        ego = cls(**params)
    except (Exception, SystemExit) as err:
        raise TailqError(
            f"rollout.ego={path!r}: {attr}(**{params}) raised {_raised(err)}"
        ) from None
    if not isinstance(ego, VehicleUnderTest):
        raise TailqError(f"rollout.ego={path!r}: {attr} has no act(v, gap, v_lead) method")
    return EgoPolicy(ego, attr)
