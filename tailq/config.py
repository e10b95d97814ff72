"""Typed configuration: the schema of every subcommand and config group, in Hydra's ConfigStore."""

from __future__ import annotations

import dataclasses
import inspect
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from omegaconf import MISSING, DictConfig

from tailq.data.samples import SampleFilters
from tailq.data.synthetic import DEFAULT_PARAMS, SIM_DEFAULTS
from tailq.models import MODELS, QuantileModel
from tailq.models.base import PAPER_LEVELS
from tailq.models.transforms import TRANSFORMERS
from tailq.rollout.policies import IDM_DEFAULTS
from tailq.scoring import Settings
from tailq.validate import (
    at_least,
    between,
    fractions,
    levels,
    one_of,
    positive,
    rule,
    writable_dir,
)

__all__ = ["CONF_DIR", "hparams_schema", "register", "compose"]

CONF_DIR = Path(__file__).resolve().parent / "conf"  # shipped inside the package

# Each default lives in exactly one place: the dataclasses below, or the Python object they
# read it from (SampleFilters, Settings, IDM_DEFAULTS, the generator's parameter tables, a
# model's constructor). The YAML files under conf/ only pick options and presets.


@dataclass
class PathsConfig:
    root: str = field(default="outputs", metadata=rule(writable_dir))  # <root>/<sub>/<run>
    prepared: str = "${paths.root}/prepared"  # one directory per content fingerprint
    cache: str = "${paths.root}/cache"  # generated known-truth recordings


_FILTER_DEFAULTS = {f.name: f.default for f in dataclasses.fields(SampleFilters)}


def _bounded(name: str, check: Any) -> Any:
    """A filter field: its default from :class:`SampleFilters`, its range rule from here."""
    return field(default=_FILTER_DEFAULTS[name], metadata=rule(check))


@dataclass
class FiltersConfig:
    """Sample extraction shared by every data source (see :class:`SampleFilters`)."""

    classes: list[str] = field(default_factory=lambda: list(_FILTER_DEFAULTS["classes"]))
    min_follow_s: float = _bounded("min_follow_s", at_least(0))  # s
    thw_min: float = _bounded("thw_min", at_least(0))  # s
    thw_max: float = _bounded("thw_max", positive)  # s
    lane_change_margin_s: float = _bounded("lane_change_margin_s", at_least(0))  # s
    stride: int = _bounded("stride", at_least(1))  # frames
    action_offset: int = _bounded("action_offset", at_least(0))  # frames

    @staticmethod
    def cross_check(node: DictConfig) -> list[tuple[str, str]]:
        if node.thw_max <= node.thw_min:
            return [("thw_max", f"must be above {{prefix}}thw_min={node.thw_min}")]
        return []


@dataclass
class SyntheticDataConfig(FiltersConfig):
    kind: str = "synthetic"
    recordings: int = field(default=4, metadata=rule(between(1, 99)))  # generated recordings
    duration: float = field(default=300, metadata=rule(positive))  # s per recording
    seed: int = 0  # generated files are cached by (recordings, duration, seed)


def _recording_ids(value: Any) -> str | None:
    if not len(value):
        return "must name at least one recording id (or null for all)"
    if any(int(v) < 1 for v in value):
        return "recording ids are >= 1"
    return None


@dataclass
class HighDDataConfig(FiltersConfig):
    kind: str = "highd"
    root: str | None = None  # the directory holding NN_tracks.csv, NN_tracksMeta.csv, ...
    recordings: list[int] | None = field(  # null = every recording found in root
        default=None, metadata=rule(_recording_ids))


@dataclass
class FeaturesConfig:
    name: str = field(default=MISSING, metadata=rule(one_of("1d", "2d")))


@dataclass
class SplitConfig:
    by: str = field(default=MISSING, metadata=rule(one_of("vehicle", "recording")))
    fractions: dict[str, float] = field(
        default_factory=lambda: {"train": 0.7, "val": 0.15, "test": 0.15},
        metadata=rule(fractions))
    seed: int = 0


@dataclass
class NoBalanceConfig:
    method: str = "none"


@dataclass
class OversampleConfig:
    method: str = "oversample"
    features: list[str] = field(default_factory=lambda: ["thw", "ttc_inv"])  # rarity histogram
    bins: int = field(default=10, metadata=rule(at_least(1)))  # quantile bins per feature
    max_weight: float = field(default=10.0, metadata=rule(at_least(1)))  # repeats of a row, max
    seed: int = 0


@dataclass
class CouplingConfig:
    name: str = field(default=MISSING, metadata=rule(one_of(*TRANSFORMERS)))


@dataclass
class QuantilesConfig:
    name: str = MISSING
    levels: list[float] = field(default_factory=lambda: list(PAPER_LEVELS),
                                metadata=rule(levels))


@dataclass
class TrainerConfig:
    epochs: int = field(default=40, metadata=rule(at_least(1)))
    batch_size: int = field(default=1024, metadata=rule(at_least(1)))
    lr: float = field(default=1.0e-3, metadata=rule(positive))
    # epochs without a better validation loss before the lr is multiplied by lr_factor
    lr_patience: int = field(default=2, metadata=rule(at_least(0)))
    lr_factor: float = field(default=0.5, metadata=rule(between(0, 1, open_lo=True, open_hi=True)))
    weight_decay: float = field(default=0.0, metadata=rule(at_least(0)))
    # epochs without a better validation loss before stopping (per level for QR)
    patience: int = field(default=5, metadata=rule(at_least(1)))
    seed: int = 0
    # torch intra-op threads: 4x64 MLPs gain nothing from 2 and lose under load
    threads: int = field(default=1, metadata=rule(at_least(1)))
    eval_batch: int = field(default=65_536, metadata=rule(at_least(1)))  # rows per val pass
    # max gradient norm (not for independent QR, where it would couple the levels)
    grad_clip: float = field(default=10.0, metadata=rule(positive))


def _table_schema(name: str, table: dict[str, float], check: Any = None) -> type:
    meta = rule(check) if check else {}
    return dataclasses.make_dataclass(name, [(k, float, field(default=v, metadata=meta))
                                             for k, v in table.items()])


GeneratorParams = _table_schema("GeneratorParams", {**DEFAULT_PARAMS, **SIM_DEFAULTS})
IDMConfig = _table_schema("IDMConfig", IDM_DEFAULTS, positive)  # every IDM parameter is > 0

# Constructor arguments a config does not set: levels come from the quantiles group.
_NOT_HPARAMS = {"self", "n_features", "n_actions", "norm", "levels"}


def hparams_schema(cls: type[QuantileModel]) -> type:
    """A dataclass of a model's hyperparameters, read off its constructor's signature, so the
    constructor's defaults are the config's.

    Example:
        >>> from tailq.models import DGP
        >>> [(f.name, f.default) for f in dataclasses.fields(hparams_schema(DGP))]
        [('hidden', 64), ('depth', 4)]
    """
    hints = typing.get_type_hints(cls.__init__)
    fields = []
    for name, p in inspect.signature(cls.__init__).parameters.items():
        if name in _NOT_HPARAMS or p.kind in (p.VAR_KEYWORD, p.VAR_POSITIONAL):
            continue
        check = cls.hparam_rules.get(name)
        fields.append((name, hints[name], field(
            default=p.default, metadata=rule(check) if check else {})))
    return dataclasses.make_dataclass(f"{cls.__name__}Hparams", fields)


def _model_schema(kind: str, cls: type[QuantileModel]) -> type:
    hparams = hparams_schema(cls)
    return dataclasses.make_dataclass(f"{cls.__name__}ModelConfig", [
        ("kind", str, kind), ("hparams", hparams, field(default_factory=hparams))])


@dataclass
class SynthConfig:
    paths: PathsConfig = field(default_factory=PathsConfig)
    out: str = MISSING  # directory to write NN_tracks.csv, NN_tracksMeta.csv, ... into
    recordings: int = field(default=2, metadata=rule(between(1, 99)))
    duration: float = field(default=120, metadata=rule(positive))  # s per recording
    seed: int = 0
    params: GeneratorParams = field(default_factory=GeneratorParams)  # see docs/synthetic.md


@dataclass
class PrepareConfig:
    paths: PathsConfig = field(default_factory=PathsConfig)
    data: Any = MISSING
    features: FeaturesConfig = field(default_factory=FeaturesConfig)
    split: SplitConfig = field(default_factory=SplitConfig)
    balance: Any = MISSING
    progress: bool = True  # a live bar on a terminal, plain lines otherwise
    # a reused dataset is checked against its manifest: quick (sizes, footers) | full (hashes)
    verify: str = field(default="quick", metadata=rule(one_of("quick", "full")))
    # recordings read in parallel processes; 1 = in this process
    workers: int = field(default=2, metadata=rule(at_least(1)))


@dataclass
class TrainConfig(PrepareConfig):
    model: Any = MISSING
    coupling: CouplingConfig = field(default_factory=CouplingConfig)
    quantiles: QuantilesConfig = field(default_factory=QuantilesConfig)
    trainer: TrainerConfig = field(default_factory=TrainerConfig)
    dataset: str | None = None  # a prepared dataset dir; null = prepare from data/... on demand
    resume: str | None = None  # a run dir: continue its last checkpoint in place
    device: str = "cpu"  # auto | cpu | cuda | cuda:N | mps


@dataclass
class BootstrapConfig:
    # resamples of vehicles; 0 disables the CIs
    n: int = field(default=Settings.bootstrap_n, metadata=rule(at_least(0)))
    ci: float = field(default=Settings.bootstrap_ci, metadata=rule(  # percentile interval level
        between(0, 1, open_lo=True, open_hi=True)))
    seed: int = Settings.bootstrap_seed
    method: str = field(default=Settings.bootstrap_method,
                        metadata=rule(one_of("multinomial", "poisson")))


def _intervals(value: Any) -> str | None:
    for name, pair in value.items():
        if len(pair) != 2 or levels(pair) or not pair[0] < pair[1]:
            return f"{name} must be a pair [lo, hi] of levels with 0 < lo < hi < 1"
    return None


def _settings_default(name: str) -> Any:
    return {f.name: f for f in dataclasses.fields(Settings)}[name].default_factory()


@dataclass
class EvaluateConfig:
    paths: PathsConfig = field(default_factory=PathsConfig)
    run: Any = MISSING  # a training run dir, a list [a,b], or a sweep dir holding run dirs
    dataset: str | None = None  # score on this prepared dataset instead of each run's own
    subset: str = field(default=Settings.subset, metadata=rule(one_of("train", "val", "test")))
    baseline: str | None = None  # a run dir or display name: differences are vs it
    tag: str = "eval"  # evaluation dir: <paths.root>/evaluate/<stamp>-<tag>-<k>
    levels: list[float] = field(default_factory=lambda: _settings_default("levels"),
                                metadata=rule(levels))
    intervals: dict[str, list[float]] = field(  # central intervals from these quantile pairs
        default_factory=lambda: {k: list(v) for k, v in _settings_default("intervals").items()},
        metadata=rule(_intervals))
    # midpoint levels of the CRPS estimate; 0 disables it
    crps_grid: int = field(default=Settings.crps_grid, metadata=rule(at_least(0)))
    bootstrap: BootstrapConfig = field(default_factory=BootstrapConfig)
    # test rows per model call: bounds memory
    batch_rows: int = field(default=Settings.batch_rows, metadata=rule(at_least(1)))
    device: str = "cpu"  # auto | cpu | cuda | cuda:N | mps
    figures: bool = True
    progress: bool = True


@dataclass
class ReportConfig(EvaluateConfig):
    runs: Any = MISSING  # eval dirs (metrics.json), training run dirs or sweep dirs: [a,b]
    run: Any = None  # unused here: see runs
    tag: str = "report"


@dataclass
class RolloutSection:
    # batched | highway_env (the reference, one rollout at a time)
    engine: str = field(default="batched", metadata=rule(one_of("batched", "highway_env")))
    # model (the run's quantile model) | idm (the baseline only)
    policy: str = field(default="model", metadata=rule(one_of("model", "idm")))
    # fixed (constant alphas) | sample (alpha ~ U(0,1) per step) | both
    mode: str = field(default="both", metadata=rule(one_of("fixed", "sample", "both")))
    alphas: list[float] = field(default_factory=lambda: [0.5, 0.75, 0.95, 0.99],
                                metadata=rule(levels))
    samples: int = field(default=32, metadata=rule(at_least(1)))  # sampled rollouts per scenario
    duration: float = field(default=10, metadata=rule(positive))  # s per rollout
    # drawn from the test split's leader-follower pairs (all if fewer)
    scenarios: int = field(default=50, metadata=rule(at_least(1)))
    seed: int = 0  # scenario draw and sampled levels
    baseline_idm: bool = True  # with policy=model, also roll out the IDM follower
    idm: IDMConfig = field(default_factory=IDMConfig)  # Treiber et al. (2000) highway values
    # DHW/acceleration figures for the first scenarios
    plot_scenarios: int = field(default=3, metadata=rule(at_least(0)))
    tag: str | None = None  # run directory tag; null = <model>-<policy>-<mode>


@dataclass
class RolloutConfig:
    paths: PathsConfig = field(default_factory=PathsConfig)
    run: str = MISSING  # a training run directory; its dataset gives the scenarios
    rollout: RolloutSection = field(default_factory=RolloutSection)
    device: str = "cpu"  # auto | cpu | cuda | cuda:N | mps
    progress: bool = True


PRIMARY = {"synth": SynthConfig, "prepare": PrepareConfig, "train": TrainConfig,
           "evaluate": EvaluateConfig, "report": ReportConfig, "rollout": RolloutConfig}
_registered = False


def register() -> None:
    """Store every schema in Hydra's ConfigStore (idempotent).

    The YAML files under ``conf/`` name them in their defaults lists: a primary config starts
    from ``schema/<subcommand>``, and an option of a group whose options differ in their keys
    (``data``, ``balance``, ``model``) from ``/schema/<group>/<option>``.
    """
    global _registered
    if _registered:
        return
    from hydra.core.config_store import ConfigStore

    cs = ConfigStore.instance()
    for name, node in PRIMARY.items():
        cs.store(group="schema", name=name, node=node)
    cs.store(group="schema/data", name="synthetic", node=SyntheticDataConfig)
    cs.store(group="schema/data", name="highd", node=HighDDataConfig)
    cs.store(group="schema/balance", name="none", node=NoBalanceConfig)
    cs.store(group="schema/balance", name="oversample", node=OversampleConfig)
    for kind, cls in MODELS.items():
        cs.store(group="schema/model", name=kind, node=_model_schema(kind, cls))
    _registered = True


def compose(config: str, overrides: list[str] | None = None) -> DictConfig:
    """Compose a primary config the way the CLI does, for in-process use (tests, notebooks).

    Example:
        >>> compose("train", ["model=dgp", "trainer.epochs=3"]).trainer.epochs
        3
    """
    from hydra import compose as hydra_compose
    from hydra import initialize_config_dir

    register()
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        return hydra_compose(config_name=config, overrides=list(overrides or []))
