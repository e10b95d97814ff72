"""Closed-loop vehicle-following rollouts: scenarios, engines, policies, metrics and figures."""

from tailq.rollout.batched import simulate_batched
from tailq.rollout.dynamics import ACCEL_RANGE, SPEED_RANGE, Observation
from tailq.rollout.highway import FollowingEnv, simulate_highway
from tailq.rollout.policies import ConstantPolicy, IDMPolicy, QuantilePolicy, SampledPolicy
from tailq.rollout.scenarios import Scenarios, held_out_scenarios
from tailq.rollout.task import ENGINES, run
from tailq.rollout.trajectories import Rollouts

__all__ = [
    "run", "ENGINES", "simulate_batched", "simulate_highway", "FollowingEnv",
    "Scenarios", "held_out_scenarios", "Rollouts", "Observation", "ACCEL_RANGE", "SPEED_RANGE",
    "ConstantPolicy", "IDMPolicy", "QuantilePolicy", "SampledPolicy",
]
