"""The ``risk.*`` settings of ``tailq risk`` (no torch: ``tailq risk --help`` stays fast)."""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Any

from omegaconf import DictConfig

from tailq.validate import at_least, between, one_of, positive, rule

__all__ = ["EVENTS", "METHODS", "RiskSection"]

# collision: the vehicle under test hits the vehicle ahead or is hit; ttc_below / gap_below:
# its min TTC (s) / net gap (m) over the rollout, against either pair, below risk.threshold
EVENTS = ("collision", "ttc_below", "gap_below")
# how the proposal is tuned: design, the dominating point (the most likely failure point of
# the innovations, by deterministic rollouts); ce, multilevel cross-entropy
METHODS = ("design", "ce")


def _scales(value: Any) -> str | None:
    """A non-empty list of positive numbers."""
    values = list(value) if isinstance(value, Iterable) and not isinstance(value, str) else None
    if not values or any(positive(v) for v in values):
        return "must be a non-empty list of positive numbers, e.g. [0.7,1.0]"
    return None


@dataclass
class RiskSection:
    # the event whose probability per encounter (rollout.duration) is estimated
    event: str = field(default="collision", metadata=rule(one_of(*EVENTS)))
    # ttc_below: s; gap_below: m; collision: unused
    threshold: float | None = field(default=None, metadata=rule(at_least(0)))
    # how the proposal is tuned (METHODS)
    method: str = field(default="design", metadata=rule(one_of(*METHODS)))
    # the design search: directions per scenario and round, rounds, bisection steps of the
    # event's scale along each direction, gradient (refinement) steps after the rounds
    design_candidates: int = field(default=24, metadata=rule(at_least(2)))
    design_rounds: int = field(default=3, metadata=rule(at_least(1)))
    design_bisections: int = field(default=10, metadata=rule(at_least(1)))
    design_refine: int = field(default=8, metadata=rule(at_least(0)))
    # design points per scenario: independent searches (their own random directions) whose
    # points the final stage mixes with equal shares, for events with several failure points
    design_points: int = field(default=1, metadata=rule(at_least(1)))
    # covering searches per scenario (with design): per learned driver one on its u_0 alone and
    # one per window on its ε in that window and the next, each a component of the final
    # stage's mixture beside the design points: the event reached by that driver at that time
    cover: bool = True
    # the covering searches' directions per round, rounds and gradient steps (they move one
    # to three shifts: a small search)
    cover_candidates: int = field(default=6, metadata=rule(at_least(2)))
    cover_rounds: int = field(default=2, metadata=rule(at_least(1)))
    cover_refine: int = field(default=3, metadata=rule(at_least(0)))
    # nats: a scenario's components costlier than its cheapest by more than this give their
    # share to the cheapest (their part of the event is e^-margin as likely)
    cover_margin: float = field(default=6.0, metadata=rule(at_least(0)))
    # every mixture component (design) at each of these multiples of its shift: the mean
    # path's event point overshoots where the noisy rollouts reach the event
    scales: list[float] = field(default_factory=lambda: [0.5, 0.75, 1.0], metadata=rule(_scales))
    # design: rollouts per scenario of each refit stage, which moves every mixture component
    # to the mean of the innovations over its share of the stage's event rollouts (weighted),
    # where the noisy rollouts reach the event (0: no refit; the stages count in the cost)
    refit: int = field(default=0, metadata=rule(at_least(0)))
    refit_stages: int = field(default=1, metadata=rule(at_least(1)))
    # a component whose share of a refit stage's events has a smaller effective size keeps
    # its mean
    refit_min_ess: float = field(default=10.0, metadata=rule(at_least(1)))
    # final-stage rollouts per scenario (all shards together)
    rollouts: int = field(default=1000, metadata=rule(at_least(2)))
    # cross-entropy tuning: rollouts per scenario and stage, at most `stages` stages
    ce_rollouts: int = field(default=200, metadata=rule(at_least(10)))
    stages: int = field(default=8, metadata=rule(at_least(1)))
    # elite share of a stage (ce: its severity quantile is the next stage's level; design:
    # the directions the next round is centred on)
    elite: float = field(default=0.1, metadata=rule(between(0, 0.5, open_lo=True)))
    # weight of the new cross-entropy shifts against the last ones (1: no smoothing)
    smoothing: float = field(default=0.7, metadata=rule(between(0, 1, open_lo=True)))
    # ce: one proposal for all scenarios, tuned on all their rollouts (false: one per
    # scenario, M (W + 2) shifts each, tuned on its own rollouts only); design: always one
    # design point per scenario
    pool: bool = True
    # the first stage's proposal: every learned driver's level moved by this much in normal
    # scores (< 0: braking, the danger for a vehicle under test behind them; > 0: accelerating);
    # 0 starts from the naturalistic law (design: the first round's centre direction; 0:
    # directions at random)
    start: float = 0.0
    # windows of equal length over the rollout, each with its own shift of the drivers' ε_t
    windows: int = field(default=5, metadata=rule(at_least(1)))
    # share of final-stage rollouts drawn naturalistically (a defensive mixture: weights <= 1/it)
    defensive: float = field(default=0.1, metadata=rule(between(0, 1, open_hi=True)))
    # |μ| cap, normal scores (design: no event up to it along a direction is no design point)
    max_shift: float = field(default=4.0, metadata=rule(at_least(0)))
    # the final stage split into this many independent shards, each with its own seed
    shards: int = field(default=1, metadata=rule(at_least(1)))
    # run only this shard (a Hydra sweep: -m risk.shard=0,1,2,3); null: every shard in turn
    shard: int | None = field(default=None, metadata=rule(at_least(0)))
    batch: int = field(default=4096, metadata=rule(at_least(1)))  # rollouts simulated at once
    # plain Monte Carlo rollouts per scenario alongside, for the convergence figure
    plain: int = field(default=0, metadata=rule(at_least(0)))
    ess_warning: float = field(default=30.0, metadata=rule(at_least(0)))  # warn below this ESS
    failures: int = field(default=5, metadata=rule(at_least(0)))  # most likely failures kept
    bootstrap: int = field(default=1000, metadata=rule(at_least(0)))  # scenario resamples
    seed: int = 0  # the innovations (the scenarios are drawn with rollout.seed)

    @staticmethod
    def cross_check(node: DictConfig) -> list[tuple[str, str]]:
        problems = []
        if node.event != "collision" and node.threshold is None:
            problems.append(
                (
                    "threshold",
                    f"must be set for {{prefix}}event={node.event}"
                    " (s for ttc_below, m for gap_below)",
                )
            )
        if node.shard is not None and node.shard >= node.shards:
            problems.append(("shard", f"must be below {{prefix}}shards={node.shards}"))
        if node.shards > node.rollouts:
            problems.append(("shards", f"must be at most {{prefix}}rollouts={node.rollouts}"))
        return problems
