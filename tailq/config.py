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
from tailq.rollout.policies import IDM_DEFAULTS
from tailq.scoring import Settings

__all__ = ["CONF_DIR", "hparams_schema", "register", "compose"]

CONF_DIR = Path(__file__).resolve().parent / "conf"  # shipped inside the package

# Each default lives in exactly one place: the dataclasses below, or the Python object they
# read it from (SampleFilters, Settings, IDM_DEFAULTS, the generator's parameter tables, a
# model's constructor). The YAML files under conf/ only pick options and presets.


@dataclass
class PathsConfig:
    root: str = "outputs"  # runs go to <root>/<subcommand>/<stamp>-<tag>-<k>
    prepared: str = "${paths.root}/prepared"  # one directory per content fingerprint
    cache: str = "${paths.root}/cache"  # generated known-truth recordings


def _filter_defaults() -> dict[str, Any]:
    return {f.name: f.default for f in dataclasses.fields(SampleFilters)}


@dataclass
class FiltersConfig:
    """Sample extraction shared by every data source (see :class:`SampleFilters`)."""

    classes: list[str] = field(default_factory=lambda: list(_filter_defaults()["classes"]))
    min_follow_s: float = _filter_defaults()["min_follow_s"]  # s
    thw_min: float = _filter_defaults()["thw_min"]  # s
    thw_max: float = _filter_defaults()["thw_max"]  # s
    lane_change_margin_s: float = _filter_defaults()["lane_change_margin_s"]  # s
    stride: int = _filter_defaults()["stride"]  # frames
    action_offset: int = _filter_defaults()["action_offset"]  # frames


@dataclass
class SyntheticDataConfig(FiltersConfig):
    kind: str = "synthetic"
    recordings: int = 4  # generated recordings
    duration: float = 300  # s per recording
    seed: int = 0  # generated files are cached by (recordings, duration, seed)


@dataclass
class HighDDataConfig(FiltersConfig):
    kind: str = "highd"
    root: str | None = None  # the directory holding NN_tracks.csv, NN_tracksMeta.csv, ...
    recordings: list[int] | None = None  # null = every recording found in root


@dataclass
class FeaturesConfig:
    name: str = MISSING  # 1d | 2d


@dataclass
class SplitConfig:
    by: str = MISSING  # vehicle | recording
    fractions: dict[str, float] = field(
        default_factory=lambda: {"train": 0.7, "val": 0.15, "test": 0.15})
    seed: int = 0


@dataclass
class NoBalanceConfig:
    method: str = "none"


@dataclass
class OversampleConfig:
    method: str = "oversample"
    features: list[str] = field(default_factory=lambda: ["thw", "ttc_inv"])  # rarity histogram
    bins: int = 10  # quantile bins per feature
    max_weight: float = 10.0  # cap on how many times a row may be repeated
    seed: int = 0


@dataclass
class CouplingConfig:
    name: str = MISSING  # affine | nlsq


@dataclass
class QuantilesConfig:
    name: str = MISSING
    levels: list[float] = field(default_factory=lambda: list(PAPER_LEVELS))


@dataclass
class TrainerConfig:
    epochs: int = 40
    batch_size: int = 1024
    lr: float = 1.0e-3
    lr_patience: int = 2  # epochs without a better validation loss before halving the lr
    lr_factor: float = 0.5
    weight_decay: float = 0.0
    patience: int = 5  # epochs without a better validation loss before stopping (per QR level)
    seed: int = 0
    threads: int = 1  # torch intra-op threads: 4x64 MLPs gain nothing from 2 and lose under load
    eval_batch: int = 65_536  # rows per forward pass when scoring validation
    grad_clip: float = 10.0  # max gradient norm (not for independent QR: it would couple levels)


def _table_schema(name: str, table: dict[str, float]) -> type:
    return dataclasses.make_dataclass(name, [(k, float, v) for k, v in table.items()])


GeneratorParams = _table_schema("GeneratorParams", {**DEFAULT_PARAMS, **SIM_DEFAULTS})
IDMConfig = _table_schema("IDMConfig", IDM_DEFAULTS)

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
        fields.append((name, hints[name], p.default))
    return dataclasses.make_dataclass(f"{cls.__name__}Hparams", fields)


def _model_schema(kind: str, cls: type[QuantileModel]) -> type:
    hparams = hparams_schema(cls)
    return dataclasses.make_dataclass(f"{cls.__name__}ModelConfig", [
        ("kind", str, kind), ("hparams", hparams, field(default_factory=hparams))])


@dataclass
class SynthConfig:
    paths: PathsConfig = field(default_factory=PathsConfig)
    out: str = MISSING  # directory to write NN_tracks.csv, NN_tracksMeta.csv, ... into
    recordings: int = 2
    duration: float = 120  # s per recording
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
    workers: int = 2  # recordings read in parallel processes; 1 = in this process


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
    n: int = Settings.bootstrap_n  # resamples of vehicles; 0 disables the CIs
    ci: float = Settings.bootstrap_ci  # percentile interval level
    seed: int = Settings.bootstrap_seed
    method: str = Settings.bootstrap_method  # multinomial | poisson


def _settings_default(name: str) -> Any:
    return {f.name: f for f in dataclasses.fields(Settings)}[name].default_factory()


@dataclass
class EvaluateConfig:
    paths: PathsConfig = field(default_factory=PathsConfig)
    run: Any = MISSING  # a training run dir, a list [a,b], or a sweep dir holding run dirs
    dataset: str | None = None  # score on this prepared dataset instead of each run's own
    subset: str = Settings.subset  # the split scored: train, val or test
    baseline: str | None = None  # a run dir or display name: differences are vs it
    tag: str = "eval"  # evaluation dir: <paths.root>/evaluate/<stamp>-<tag>-<k>
    levels: list[float] = field(default_factory=lambda: _settings_default("levels"))
    intervals: dict[str, list[float]] = field(  # central intervals from these quantile pairs
        default_factory=lambda: {k: list(v) for k, v in _settings_default("intervals").items()})
    crps_grid: int = Settings.crps_grid  # midpoint levels of the CRPS estimate; 0 disables it
    bootstrap: BootstrapConfig = field(default_factory=BootstrapConfig)
    batch_rows: int = Settings.batch_rows  # test rows per model call: bounds memory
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
    engine: str = "batched"  # batched | highway_env (the reference, one rollout at a time)
    policy: str = "model"  # model (the run's quantile model) | idm (the baseline only)
    mode: str = "both"  # fixed (constant alphas) | sample (alpha ~ U(0,1) per step) | both
    alphas: list[float] = field(default_factory=lambda: [0.5, 0.75, 0.95, 0.99])
    samples: int = 32  # sampled rollouts per scenario
    duration: float = 10  # s per rollout
    scenarios: int = 50  # drawn from the test split's leader-follower pairs (all if fewer)
    seed: int = 0  # scenario draw and sampled levels
    baseline_idm: bool = True  # with policy=model, also roll out the IDM follower
    idm: IDMConfig = field(default_factory=IDMConfig)  # Treiber et al. (2000) highway values
    plot_scenarios: int = 3  # DHW/acceleration figures for the first scenarios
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
