"""The ``risk.*`` settings of ``tailq risk`` (no torch: ``tailq risk --help`` stays fast)."""

from __future__ import annotations

from dataclasses import dataclass, field

from omegaconf import DictConfig

from tailq.validate import at_least, between, one_of, rule

__all__ = ["EVENTS", "METHODS", "RiskSection"]

# collision: the vehicle under test hits the vehicle ahead or is hit; ttc_below / gap_below:
# its min TTC (s) / net gap (m) over the rollout, against either pair, below risk.threshold
EVENTS = ("collision", "ttc_below", "gap_below")
# how the proposal is tuned: design, the dominating point (the most likely failure point of
# the innovations, by deterministic rollouts); ce, multilevel cross-entropy
METHODS = ("design", "ce")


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
