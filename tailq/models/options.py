"""The models' light constants and config schemas: readable without importing torch."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any

from omegaconf import MISSING, DictConfig, OmegaConf

from tailq.models.catalog import Spec, class_spec, transformer_specs
from tailq.validate import at_least, between, levels, one_of, rule

__all__ = [
    "PAPER_LEVELS",
    "VARIANTS",
    "TAILS",
    "QuantilesConfig",
    "CouplingConfig",
    "TailConfig",
    "CalibrateConfig",
    "NOT_HPARAMS",
    "hparams_schema",
    "coupling_schema",
    "model_schema",
]

PAPER_LEVELS = (0.001, 0.01, 0.05, 0.25, 0.5, 0.75, 0.95, 0.99, 0.999)  # Tee et al., Table I

# variant -> (the summary.json key of its fitted parameters, display suffix); tailq.api adds
# each one's wrapper. The order is the tables' (a variant ranks right after its run's model)
VARIANTS: dict[str, tuple[str, str]] = {
    "gpd": ("tail", "GPD"),  # tail=gpd: generalized Pareto tails beyond the thresholds
    "conformal": ("calibration", "conformal"),  # calibrate=conformal
}
TAILS = ("none", "ttf")  # the option coupling.tails (tailq/models/ttf.py)


@dataclass
class QuantilesConfig:
    name: str = MISSING
    levels: list[float] = field(default_factory=lambda: list(PAPER_LEVELS), metadata=rule(levels))


@dataclass
class CouplingConfig:
    """A flow transformer and its options. Each option ``coupling=<name>`` has its own schema,
    ``schema/coupling/<name>``, read off the transformer's constructor (see register())."""

    name: str = field(
        default=MISSING, metadata=rule(lambda value: one_of(*transformer_specs())(value))
    )
    # the flow's last layer: none, or ttf, a tail transform with tail weights from the state
    # (tailq/models/ttf.py); every transformer takes it
    tails: str = field(default="none", metadata=rule(one_of(*TAILS)))


# Constructor arguments a config does not set under model.hparams: levels come from the
# quantiles group, a flow's transformer from the coupling group.
NOT_HPARAMS = {"n_features", "n_actions", "norm", "levels", "transformer"}


def _signature_fields(spec: Spec, skip: set[str]) -> list[tuple]:
    """Dataclass fields of a constructor's keyword parameters (following ``**kwargs`` to the
    parent's), with the constructor's defaults and the class's range rules."""
    return [
        (
            name,
            p.annotation,
            field(default=p.default, metadata=rule(spec.rules[name]) if name in spec.rules else {}),
        )
        for name, p in spec.parameters.items()
        if name not in skip
    ]


def hparams_schema(cls: type) -> type:
    """A dataclass of a model's hyperparameters, read off its constructor's signature, so the
    constructor's defaults are the config's.

    Example:
        >>> from tailq.models import DGP
        >>> [(f.name, f.default) for f in dataclasses.fields(hparams_schema(DGP))]
        [('hidden', 64), ('depth', 4)]
    """
    return _hparams_schema(class_spec(cls, "hparam_rules"))


def _hparams_schema(spec: Spec) -> type:
    return dataclasses.make_dataclass(f"{spec.name}Hparams", _signature_fields(spec, NOT_HPARAMS))


def coupling_schema(name: str) -> type:
    """The schema of the option ``coupling=<name>``: the transformer's name, which the option
    fixes, and its options, read off its constructor like a model's hyperparameters.

    Example:
        >>> [(f.name, f.default) for f in dataclasses.fields(coupling_schema("spline"))]
        [('name', 'spline'), ('tails', 'none'), ('bins', 8), ('bound', 5.0), ('affine', True)]
    """
    specs = transformer_specs()
    spec = specs[name]

    def own_name(value: Any) -> str | None:
        # Renaming would build another transformer from this one's options.
        return (
            None
            if value == name
            else (
                f"is fixed by the option coupling={name}; pick another transformer with "
                f"coupling=<name>, one of {', '.join(specs)}"
            )
        )

    fixed = ("name", str, field(default=name, metadata=rule(own_name)))
    return dataclasses.make_dataclass(
        f"{spec.name}CouplingConfig",
        [fixed, *_signature_fields(spec, set())],
        bases=(CouplingConfig,),
    )


def model_schema(kind: str, spec: Spec) -> type:
    hparams = _hparams_schema(spec)
    return dataclasses.make_dataclass(
        f"{spec.name}ModelConfig",
        [("kind", str, kind), ("hparams", hparams, field(default_factory=hparams))],
    )


def _bounds(value: Any) -> str | None:
    """``tail.bounds``: a list of [lo, hi] pairs (numbers or null) with lo < hi (or [])."""
    bad = "must be null, [] or a list of [lo, hi] per action dim (m/s^2, null: no bound)"
    if OmegaConf.is_config(value):
        value = OmegaConf.to_container(value)
    if not isinstance(value, list) or not all(isinstance(p, list) and len(p) == 2 for p in value):
        return bad
    for lo, hi in value:
        if any(
            x is not None
            and (isinstance(x, bool) or not isinstance(x, int | float) or not math.isfinite(x))
            for x in (lo, hi)
        ):
            return bad
        if lo is not None and hi is not None and not lo < hi:
            return f"{bad}, with lo < hi"
    return None


@dataclass
class TailConfig:
    """``tail=gpd``: generalized Pareto tails beyond two threshold levels (docs/models.md)."""

    name: str = field(default="none", metadata=rule(one_of("none", "gpd")))
    # thresholds, beyond which the GPD takes over: the further out, the closer a tail is to a
    # GPD (Pickands-Balkema-de Haan), as far as the exceedances allow (docs/models.md); all
    # three null: 0.001 / 0.999 (inner 0.01) where the validation split has the rows, else
    # 0.01 / 0.99 (inner 0.05) (tailq.models.tails.tail_levels)
    lower: float | None = field(
        default=None, metadata=rule(between(0, 0.5, open_lo=True, open_hi=True))
    )
    upper: float | None = field(
        default=None, metadata=rule(between(0.5, 1, open_lo=True, open_hi=True))
    )
    # the local spread that scales the GPD: q_inner - q_lower below, q_upper - q_(1-inner) above
    inner: float | None = field(
        default=None, metadata=rule(between(0, 0.5, open_lo=True, open_hi=True))
    )
    min_exceedances: int = field(default=30, metadata=rule(at_least(10)))  # per tail and dim
    # the GPD's shape xi and scale sigma: one shape for every state and sigma = beta x the local
    # spread (constant, spread), or a small network of the state and the threshold quantile
    # (state), trained on the validation split's exceedances (tailq.models.conditional_tail);
    # with a network and null levels, each side's threshold is chosen by held-out deviance
    # (the default: 3-15x closer to the oracle at 1e-4 ... 1e-6 in the quick benchmark)
    shape: str = field(default="state", metadata=rule(one_of("constant", "state")))
    scale: str = field(default="state", metadata=rule(one_of("spread", "state")))
    # a network's shape: its generalized maximum likelihood under Martins & Stedinger's
    # geophysical Beta prior on xi in [-0.5, 0.5] (geophysical), or the plain MLE in
    # [-0.5, 1) (none); the light braking tail at 1e-5 in half to a third of the error
    prior: str = field(default="geophysical", metadata=rule(one_of("geophysical", "none")))
    # a network's side where the base has a density beyond its trained levels (flows, DGP):
    # the base's own law kept beyond the threshold where the GPD does not beat it on the
    # held-out rows' censored likelihood and the base's quantile a decade further out is
    # calibrated there (compare), or always the GPD (never); summary.json's tail.choice
    own: str = field(default="compare", metadata=rule(one_of("compare", "never")))
    # physical limits [lo, hi] per action dim (m/s^2; null: none on that side) that no
    # quantile, tailed or not, crosses (capped at); null: the train split's extremes where an
    # atom of rows sits on them (tailq.models.bounds.detect_bounds); []: none
    bounds: Any = field(default=None, metadata=rule(_bounds))

    @staticmethod
    def cross_check(node: DictConfig) -> list[tuple[str, str]]:
        if node.name != "gpd":
            return []
        given = [k for k in ("lower", "inner", "upper") if node[k] is not None]
        if given and len(given) < 3:
            missing = next(k for k in ("lower", "inner", "upper") if k not in given)
            return [
                (
                    missing,
                    "must be set with {prefix}lower, {prefix}inner and {prefix}upper,"
                    " or all three null (chosen from the data)",
                )
            ]
        if given and not node.inner > max(node.lower, 1 - node.upper):
            return [
                (
                    "inner",
                    f"must lie inside the thresholds {{prefix}}lower={node.lower:g}"
                    f" and {{prefix}}upper={node.upper:g} (above {node.lower:g} and"
                    f" {1 - node.upper:g})",
                )
            ]
        return []


@dataclass
class CalibrateConfig:
    """``calibrate=conformal``: split-conformal shifts of every level from a calibration part
    of the train split (docs/models.md)."""

    name: str = field(default="none", metadata=rule(one_of("none", "conformal")))
    # share of the train split's vehicles set aside (by vehicle, seeded by trainer.seed)
    fraction: float = field(default=0.2, metadata=rule(between(0, 1, open_lo=True, open_hi=True)))
    bins: int = field(default=0, metadata=rule(at_least(0)))  # > 0: Mondrian, by feature `by`
    by: str = "thw"
    # one score per calibration vehicle (a row drawn at random: vehicles are exchangeable, their
    # rows are not), or every row (more scores, no guarantee on rows clustered by vehicle)
    unit: str = field(default="vehicle", metadata=rule(one_of("vehicle", "row")))
