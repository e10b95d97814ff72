"""The rollout's light constants and config schema: readable without torch or highway-env."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from omegaconf import MISSING, DictConfig, OmegaConf

from tailq.models.options import VARIANTS
from tailq.validate import at_least, between, levels, one_of, positive, rule

__all__ = [
    "ACCEL_RANGE",
    "SPEED_RANGE",
    "LEADERS",
    "IDMParams",
    "LeaderEventConfig",
    "RolloutSection",
]

# Wide enough for highD's recorded tails (|a| < 10 m/s^2), unlike highway-env's (-5, 5) default.
ACCEL_RANGE = (-15.0, 15.0)  # m/s^2
# highD speeds reach ~70 m/s; highway-env's MAX_SPEED = 40 m/s would force braking above it.
SPEED_RANGE = (0.0, 80.0)  # m/s

LEADERS = ("log", "scripted")  # the head vehicle: replayed from the log, or scripted


def _mapping(value: Any) -> str | None:
    return None if isinstance(value, DictConfig) else "must be {name: value, ...} or null"


@dataclass
class IDMParams:
    """The IDM's parameters, Treiber et al.'s (2000) highway values: the schema of the
    ``rollout.idm`` config (every parameter > 0), and the fields of
    :class:`tailq.rollout.ego.IDM`."""

    a_max: float = field(default=1.0, metadata=rule(positive))  # m/s^2
    b: float = field(default=1.5, metadata=rule(positive))  # m/s^2, comfortable deceleration
    time_headway: float = field(default=1.5, metadata=rule(positive))  # s
    s0: float = field(default=2.0, metadata=rule(positive))  # m, jam distance
    v0: float = field(default=33.3, metadata=rule(positive))  # m/s, desired speed (120 km/h)
    delta: float = field(default=4.0, metadata=rule(positive))


@dataclass
class LeaderEventConfig:
    start: float = field(default=MISSING, metadata=rule(at_least(0)))  # s after the start
    duration: float = field(default=MISSING, metadata=rule(positive))  # s
    # m/s^2, held over the event (e.g. -6: a hard brake)
    accel: float = field(default=MISSING, metadata=rule(between(*ACCEL_RANGE)))


@dataclass
class RolloutSection:
    # batched | highway_env (the reference, one rollout at a time)
    engine: str = field(default="batched", metadata=rule(one_of("batched", "highway_env")))
    # model (the run's quantile model) | idm (the baseline only)
    policy: str = field(default="model", metadata=rule(one_of("model", "idm")))
    # fixed (constant alphas) | sample (alpha ~ U(0,1) per step) | both | process (each
    # driver's level an AR(1) process around each of alphas, with rho and style; + sample)
    mode: str = field(default="both", metadata=rule(one_of("fixed", "sample", "both", "process")))
    alphas: list[float] = field(
        default_factory=lambda: [0.5, 0.75, 0.95, 0.99], metadata=rule(levels)
    )
    samples: int = field(default=32, metadata=rule(at_least(1)))  # sampled rollouts per scenario
    duration: float = field(default=10, metadata=rule(positive))  # s per rollout
    # drawn from the test split's leader-follower pairs (all if fewer)
    scenarios: int = field(default=50, metadata=rule(at_least(1)))
    seed: int = 0  # scenario draw and sampled levels
    baseline_idm: bool = True  # with policy=model, also roll out the IDM follower
    idm: IDMParams = field(default_factory=IDMParams)  # Treiber et al. (2000) highway values
    # DHW/acceleration figures for the first scenarios
    plot_scenarios: int = field(default=3, metadata=rule(at_least(0)))
    tag: str | None = None  # run directory tag; null = <model>-<policy>-<mode>
    # learned (or IDM) followers in a line behind the head vehicle, each observing the one ahead
    followers: int = field(default=1, metadata=rule(at_least(0)))
    # process mode: persistence per step of each driver's level (AR(1) in normal scores;
    # 0 = independent levels, 1 = a constant level per driver)
    rho: float = field(default=0.9, metadata=rule(between(0, 1)))
    # process mode: share of the level's normal-score variance that is a per-driver constant
    style: float = field(default=0.0, metadata=rule(between(0, 1)))
    # the vehicle under test, <module>:<Class> with act(v, gap, v_lead) (tailq.rollout.ego)
    ego: str | None = None
    # {name: value, ...} of its constructor's arguments; null = none
    ego_params: Any = field(default=None, metadata=rule(_mapping))
    # leader: first behind the head, ahead of the followers; follower: behind them
    ego_position: str = field(default="follower", metadata=rule(one_of("leader", "follower")))
    # the head vehicle: log (replayed) | scripted (the logged initial speed held); events
    # take over from their first start either way
    leader: str = field(default="log", metadata=rule(one_of(*LEADERS)))
    events: list[LeaderEventConfig] = field(default_factory=list)
    bootstrap: int = field(default=500, metadata=rule(at_least(0)))  # CI resamples of scenarios
    # s from the start that the string-stability ratios leave out: rollouts and platoon copies
    # start at the logged gap, not the controller's equilibrium (the ACC needs ~30 s to settle)
    settle_s: float = field(default=0.5, metadata=rule(at_least(0)))
    # null: the run's model as trained; gpd | conformal: with its fitted GPD tails or
    # conformal calibration (tail=gpd, calibrate=conformal at training; tailq.load)
    variant: str | None = field(default=None, metadata=rule(one_of(None, *VARIANTS)))

    @staticmethod
    def cross_check(node: DictConfig) -> list[tuple[str, str]]:
        problems = []
        if node.ego is not None and not str(node.ego).strip():
            problems.append(("ego", "must be <module>:<Class>, or null for none"))
        if node.followers == 0 and (not node.ego or node.ego_position == "leader"):
            problems.append(
                (
                    "followers",
                    "must be >= 1 unless a vehicle under test follows"
                    " ({prefix}ego=<module:Class> {prefix}ego_position=follower)",
                )
            )
        for i, e in enumerate(node.events):
            if not OmegaConf.is_missing(e, "start") and e.start >= node.duration:
                problems.append(
                    (
                        "events",
                        f"event {i} starts at {e.start} s, not within"
                        f" {{prefix}}duration={node.duration} s",
                    )
                )
            elif not OmegaConf.is_missing(e, "start") and e.start < node.settle_s:
                problems.append(
                    (
                        "events",
                        f"event {i} starts at {e.start} s, before"
                        f" {{prefix}}settle_s={node.settle_s} s: the string-stability"
                        " ratios would leave its onset out",
                    )
                )
        if node.settle_s >= node.duration:
            problems.append(
                (
                    "settle_s",
                    f"must be below {{prefix}}duration={node.duration} s:"
                    " the string-stability ratios are measured after it",
                )
            )
        if node.policy == "idm" and node.mode not in ("fixed", "both"):
            problems.append(("mode", "the IDM baseline has no levels; use {prefix}policy=model"))
        if node.ego_params is not None and not node.ego:
            problems.append(
                ("ego_params", "has no vehicle under test to go to; set {prefix}ego=<module:Class>")
            )
        return problems
