"""Follower policies: quantile models at fixed or sampled levels, IDM, constant acceleration."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np
import torch

from tailq.data.features import DHW_MIN
from tailq.rollout.dynamics import Observation

__all__ = ["Policy", "ConstantPolicy", "IDMPolicy", "QuantilePolicy", "SampledPolicy",
           "IDM_DEFAULTS"]

IDM_DEFAULTS = {  # Treiber et al. (2000) highway values
    "a_max": 1.0,  # m/s^2
    "b": 1.5,  # m/s^2, comfortable deceleration
    "time_headway": 1.5,  # s
    "s0": 2.0,  # m, jam distance
    "v0": 33.3,  # m/s, desired speed (120 km/h)
    "delta": 4.0,
}


class Policy(Protocol):
    """Maps an :class:`Observation` of N rollouts to their accelerations (N,) in m/s^2."""

    name: str

    def act(self, obs: Observation) -> np.ndarray: ...


@dataclass
class ConstantPolicy:
    """The same acceleration for every rollout and step (a test and stress policy).

    Example:
        >>> from tailq.rollout.dynamics import observe
        >>> o = observe(np.arange(2), 0, np.ones(2), np.ones(2), np.ones(2), np.ones(2),
        ...             "front_to_rear", "1d")
        >>> ConstantPolicy(3.0).act(o)
        array([3., 3.])
    """

    accel: float  # m/s^2
    name: str = "constant"

    def act(self, obs: Observation) -> np.ndarray:
        return np.full(len(obs.rows), float(self.accel))


@dataclass
class IDMPolicy:
    """The Intelligent Driver Model on the net gap, a deterministic car-following baseline.

    Example:
        >>> from tailq.rollout.dynamics import observe
        >>> o = observe(np.arange(1), 0, np.array([47.0]), np.array([30.0]), np.array([30.0]),
        ...             np.array([4.5]), "front_to_rear", "1d")
        >>> IDMPolicy().act(o).round(3)
        array([-0.659])
    """

    a_max: float = IDM_DEFAULTS["a_max"]
    b: float = IDM_DEFAULTS["b"]
    time_headway: float = IDM_DEFAULTS["time_headway"]
    s0: float = IDM_DEFAULTS["s0"]
    v0: float = IDM_DEFAULTS["v0"]
    delta: float = IDM_DEFAULTS["delta"]
    name: str = "idm"

    def act(self, obs: Observation) -> np.ndarray:
        v, dv = obs.v, obs.v - obs.v_lead
        s_star = self.s0 + np.maximum(
            0.0, v * self.time_headway + v * dv / (2.0 * np.sqrt(self.a_max * self.b)))  # m
        gap = np.maximum(obs.gap, DHW_MIN)  # m; at contact the episode ends anyway
        return self.a_max * (1.0 - (v / self.v0) ** self.delta - (s_star / gap) ** 2)


def _tensor(features: np.ndarray, model: torch.nn.Module) -> torch.Tensor:
    """Features as a tensor of the model's dtype, on the model's device."""
    param = next(model.parameters(), None)
    if param is None:
        return torch.as_tensor(features, dtype=torch.get_default_dtype())
    return torch.as_tensor(features, dtype=param.dtype, device=param.device)


class QuantilePolicy:
    """A trained model's conditional ``alpha[row]``-quantile of the longitudinal action.

    Rows at different levels share one batched model call over the distinct levels. A 2d
    model's longitudinal quantile does not depend on the lateral action, so ``a_cond`` is zero.
    """

    def __init__(self, model: torch.nn.Module, alpha: np.ndarray, name: str = "model") -> None:
        self.model, self.name = model, name
        self.levels, self.level_of_row = np.unique(np.asarray(alpha, np.float64),
                                                   return_inverse=True)

    @torch.no_grad()
    def act(self, obs: Observation) -> np.ndarray:
        s = _tensor(obs.features, self.model)
        a_cond = s.new_zeros(len(s), self.model.n_actions) if self.model.n_actions > 1 else None
        q = self.model.quantiles(s, torch.as_tensor(self.levels, dtype=s.dtype, device=s.device),
                                 a_cond)  # (N, L, D)
        pick = torch.as_tensor(self.level_of_row[obs.rows], device=s.device)
        return q[torch.arange(len(s), device=s.device), pick, 0].double().cpu().numpy()


class SampledPolicy:
    """A fresh level alpha ~ U(0, 1) per rollout and step: a draw from the model's conditional
    action distribution (``model.sample``, inverse transform sampling)."""

    def __init__(self, model: torch.nn.Module, seed: int, name: str = "model") -> None:
        self.model, self.name = model, name
        device = next(model.parameters()).device
        self.generator = torch.Generator(device=device).manual_seed(int(seed))

    @torch.no_grad()
    def act(self, obs: Observation) -> np.ndarray:
        s = _tensor(obs.features, self.model)
        return self.model.sample(s, 1, self.generator)[:, 0, 0].double().cpu().numpy()
