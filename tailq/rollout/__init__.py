"""Closed-loop vehicle-following rollouts: scenarios, engines, policies, metrics and figures."""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from tailq.rollout.batched import simulate_batched
    from tailq.rollout.dynamics import Observation
    from tailq.rollout.highway import FollowingEnv, simulate_highway
    from tailq.rollout.options import ACCEL_RANGE, SPEED_RANGE
    from tailq.rollout.policies import ConstantPolicy, IDMPolicy, QuantilePolicy, SampledPolicy
    from tailq.rollout.scenarios import Scenarios, held_out_scenarios
    from tailq.rollout.task import ENGINES, run
    from tailq.rollout.trajectories import Rollouts

__all__ = [
    "run",
    "ENGINES",
    "simulate_batched",
    "simulate_highway",
    "FollowingEnv",
    "Scenarios",
    "held_out_scenarios",
    "Rollouts",
    "Observation",
    "ACCEL_RANGE",
    "SPEED_RANGE",
    "ConstantPolicy",
    "IDMPolicy",
    "QuantilePolicy",
    "SampledPolicy",
]

# name -> its module, imported when first used: the package itself stays cheap for the
# config schemas, which read constants of its light modules (highway-env takes ~1.6 s)
_HOMES = {
    "simulate_batched": "batched",
    "ACCEL_RANGE": "options",
    "SPEED_RANGE": "options",
    "Observation": "dynamics",
    "FollowingEnv": "highway",
    "simulate_highway": "highway",
    "ConstantPolicy": "policies",
    "IDMPolicy": "policies",
    "QuantilePolicy": "policies",
    "SampledPolicy": "policies",
    "Scenarios": "scenarios",
    "held_out_scenarios": "scenarios",
    "ENGINES": "task",
    "run": "task",
    "Rollouts": "trajectories",
}


def __getattr__(name: str) -> Any:
    if name not in _HOMES:
        raise AttributeError(f"module 'tailq.rollout' has no attribute {name!r}")
    return getattr(importlib.import_module(f"tailq.rollout.{_HOMES[name]}"), name)
