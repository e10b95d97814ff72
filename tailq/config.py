"""Typed configuration: the schema of every subcommand and config group, in Hydra's ConfigStore."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from omegaconf import MISSING, DictConfig

from tailq.plugins import load_plugins

load_plugins()  # first: plug-ins register into the registries that the schemas below read

from tailq.data.formats import FORMATS
from tailq.data.synthetic.options import SyntheticDataConfig, generated_format
from tailq.data.synthetic.params import (
    BRAKING_TAILS,
    DEFAULT_PARAMS,
    HEAVY_PARAMS,
    HEAVY_RULES,
    SIM_DEFAULTS,
)
from tailq.evaluation.figure_formats import check_figures, figures_default
from tailq.evaluation.options import Settings
from tailq.models.catalog import model_specs, transformer_specs
from tailq.models.options import (
    NOT_HPARAMS,
    VARIANTS,
    CalibrateConfig,
    CouplingConfig,
    QuantilesConfig,
    TailConfig,
    coupling_schema,
    hparams_schema,
    model_schema,
)
from tailq.risk.options import RiskSection
from tailq.rollout.options import RolloutSection
from tailq.runs import PathsConfig
from tailq.validate import at_least, between, fractions, levels, one_of, positive, rule

__all__ = ["CONF_DIR", "NOT_HPARAMS", "hparams_schema", "register", "compose"]

CONF_DIR = Path(__file__).resolve().parent / "conf"  # shipped inside the package

# Each field list and default lives in exactly one place: the dataclasses below and beside
# their owners (Settings, SampleFilters and IDM are the schemas themselves, not copies of
# them), or the Python object they read it from (the generator's parameter tables, a model's
# constructor). The YAML files under conf/ only pick options and presets.


@dataclass
class FeaturesConfig:
    name: str = field(default=MISSING, metadata=rule(one_of("1d", "2d")))


@dataclass
class SplitConfig:
    by: str = field(default=MISSING, metadata=rule(one_of("vehicle", "recording")))
    fractions: dict[str, float] = field(
        default_factory=lambda: {"train": 0.7, "val": 0.15, "test": 0.15}, metadata=rule(fractions)
    )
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
class TrainerConfig:
    # onecycle over 12 epochs of about 128 batches: 2.5x (QR) to 4.5x (AQF-nlsq) faster than
    # the plateau schedule at batch 1024 over up to 40, at the same test pinball within seed
    # noise (docs/models.md, Training)
    epochs: int = field(default=12, metadata=rule(at_least(1)))
    # rows per batch; null: the training rows / 128, within [256, 4096] (tailq.train.batch_rows)
    batch_size: int | None = field(default=None, metadata=rule(at_least(1)))
    lr: float = field(default=3.0e-3, metadata=rule(positive))
    # onecycle: warm-up then cosine decay over `epochs` (per batch); plateau: lr x lr_factor
    # after lr_patience epochs without a better validation loss
    schedule: str = field(default="onecycle", metadata=rule(one_of("plateau", "onecycle")))
    warmup: float = field(default=0.05, metadata=rule(between(0, 1, open_hi=True)))  # onecycle
    lr_patience: int = field(default=2, metadata=rule(at_least(0)))
    lr_factor: float = field(default=0.5, metadata=rule(between(0, 1, open_lo=True, open_hi=True)))
    weight_decay: float = field(default=0.0, metadata=rule(at_least(0)))
    # epochs without a better validation loss before stopping (per level for QR)
    patience: int = field(default=5, metadata=rule(at_least(1)))
    seed: int = 0
    # torch intra-op threads: one per job, as sweeps run their jobs side by side (a lone QR run
    # on 2 idle cores is 1.7x faster with 2)
    threads: int = field(default=1, metadata=rule(at_least(1)))
    eval_batch: int = field(default=65_536, metadata=rule(at_least(1)))  # rows per val pass
    # max gradient norm (not for independent QR, where it would couple the levels)
    grad_clip: float = field(default=10.0, metadata=rule(positive))


def _table_schema(name: str, table: dict[str, float]) -> type:
    return dataclasses.make_dataclass(
        name, [(k, float, field(default=v)) for k, v in table.items()]
    )


def _heavy_only(node: DictConfig) -> list[tuple[str, str]]:
    # the schema fills every heavy-tail key; a changed one would silently do nothing
    if node.tail == "heavy":
        return []
    return [(k, "needs {prefix}tail=heavy") for k, v in HEAVY_PARAMS.items() if node[k] != v][:1]


# the generator's model and traffic parameters; tail picks the braking tail's law, whose
# heavy-tail parameters apply with tail=heavy only (docs/synthetic.md)
GeneratorParams = dataclasses.make_dataclass(
    "GeneratorParams",
    [
        *((k, float, field(default=v)) for k, v in DEFAULT_PARAMS.items()),
        ("tail", str, field(default=BRAKING_TAILS[0], metadata=rule(one_of(*BRAKING_TAILS)))),
        *(
            (k, float, field(default=v, metadata=rule(HEAVY_RULES[k])))
            for k, v in HEAVY_PARAMS.items()
        ),
        *((k, float, field(default=v)) for k, v in SIM_DEFAULTS.items()),
    ],
    namespace={"cross_check": staticmethod(_heavy_only)},
)


@dataclass
class SynthConfig:
    paths: PathsConfig = field(default_factory=PathsConfig)
    out: str = MISSING  # directory to write NN_tracks.csv, NN_tracksMeta.csv, ... into
    recordings: int = field(default=2, metadata=rule(between(1, 99)))
    duration: float = field(default=120, metadata=rule(positive))  # s per recording
    seed: int = 0
    format: str = field(default="highd", metadata=rule(generated_format))  # files written
    frame_rate: int | None = field(  # Hz; null = the format's usual rate (highD 25, NGSIM 10)
        default=None, metadata=rule(at_least(1))
    )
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
    tail: TailConfig = field(default_factory=TailConfig)
    calibrate: CalibrateConfig = field(default_factory=CalibrateConfig)
    dataset: str | None = None  # a prepared dataset dir; null = prepare from data/... on demand
    # a run dir: continue its last checkpoint in place (other tail.*, calibrate.bins/by: in a
    # new run dir that copies it)
    resume: str | None = None
    device: str = "cpu"  # auto | cpu | cuda | cuda:N | mps


@dataclass
class EvaluateConfig(Settings):
    run: Any = MISSING  # a training run dir, a list [a,b], or a sweep dir holding run dirs
    tag: str = "eval"  # evaluation dir: <paths.root>/evaluate/<stamp>-<tag>-<k>


@dataclass
class ReportConfig(Settings):
    runs: Any = MISSING  # eval dirs (metrics.json), training run dirs or sweep dirs: [a,b]
    rollouts: list[str] = field(default_factory=list)  # rollout outputs whose figures to include
    notes: str | None = None  # a markdown file ending the README (e.g. commands, wall times)
    tag: str = "report"


@dataclass
class RolloutConfig:
    paths: PathsConfig = field(default_factory=PathsConfig)
    run: str = MISSING  # a training run directory; its dataset gives the scenarios
    rollout: RolloutSection = field(default_factory=RolloutSection)
    device: str = "cpu"  # auto | cpu | cuda | cuda:N | mps
    # false: none; {formats: [png, pdf, svg]}: each figure in these formats
    figures: Any = field(default_factory=figures_default, metadata=rule(check_figures))
    # torch intra-op threads: a policy call per step on a few rows; one is fastest
    threads: int = field(default=1, metadata=rule(at_least(1)))
    progress: bool = True


@dataclass
class RiskRolloutSection(RolloutSection):
    """The rollout options as ``tailq risk`` reads them: every learned driver's level follows
    the level process centred at 0.5 (``mode``, ``alphas``, ``samples`` are not read)."""

    # null: estimated from the run's training split (tailq.rollout.persistence)
    rho: float | None = field(default=None, metadata=rule(between(0, 1)))
    style: float | None = field(default=None, metadata=rule(between(0, 1)))


@dataclass
class RiskConfig(RolloutConfig):
    run: str | None = None  # a training run directory (none with merge=)
    rollout: RiskRolloutSection = field(default_factory=RiskRolloutSection)
    risk: RiskSection = field(default_factory=RiskSection)
    # risk run dirs (or a sweep dir of them) whose shards to merge into one estimate instead
    merge: list[str] | None = None


@dataclass
class ExportConfig:
    paths: PathsConfig = field(default_factory=PathsConfig)
    run: str = MISSING  # a training run directory
    format: str = field(default="onnx", metadata=rule(one_of("onnx", "torchscript")))
    variant: str | None = field(  # gpd: the run's GPD tail (tail=gpd) around the model
        default=None, metadata=rule(one_of(None, *VARIANTS))
    )
    # levels of the check against the PyTorch model; null = the run's levels
    levels: list[float] | None = field(default=None, metadata=rule(levels))
    verify_rows: int = field(default=4096, metadata=rule(at_least(1)))  # first test rows checked
    # max |exported - torch| / max(1, |torch|) (m/s^2; float32 rounding is ~1e-7 of it)
    tolerance: float = field(default=1e-5, metadata=rule(positive))
    tag: str | None = None  # export dir: <paths.root>/export/<stamp>-<tag>-<k>; null = model-format


PRIMARY = {
    "synth": SynthConfig,
    "prepare": PrepareConfig,
    "train": TrainConfig,
    "evaluate": EvaluateConfig,
    "report": ReportConfig,
    "rollout": RolloutConfig,
    "risk": RiskConfig,
    "export": ExportConfig,
}
_registered: set[str] = set()  # what the ConfigStore holds: "" (the groups' schemas), primaries


def register(primary: str | None = None) -> None:
    """Store the schemas in Hydra's ConfigStore (idempotent): every group option's, and the
    primary schema of ``primary`` (of every subcommand when None; one start composes one
    subcommand, and each primary schema costs ~10 ms to store).

    The YAML files under ``conf/`` name them in their defaults lists: a primary config starts
    from ``schema/<subcommand>``, and an option of a group whose options differ in their keys
    (``data``, ``balance``, ``model``, ``coupling``) from ``/schema/<group>/<option>``.
    """
    from hydra.core.config_store import ConfigStore

    cs = ConfigStore.instance()
    for name in PRIMARY if primary is None else (primary,):
        if name not in _registered:
            cs.store(group="schema", name=name, node=PRIMARY[name])
            _registered.add(name)
    if "" in _registered:
        return
    cs.store(group="schema/data", name="synthetic", node=SyntheticDataConfig)
    for name, fmt in FORMATS.items():
        cs.store(group="schema/data", name=name, node=fmt.config)
    cs.store(group="schema/balance", name="none", node=NoBalanceConfig)
    cs.store(group="schema/balance", name="oversample", node=OversampleConfig)
    models, transformers = model_specs(frozenset(NOT_HPARAMS)), transformer_specs()
    for kind, spec in models.items():
        cs.store(group="schema/model", name=kind, node=model_schema(kind, spec))
    for name in transformers:
        cs.store(group="schema/coupling", name=name, node=coupling_schema(name))
    # A plug-in's option needs no YAML file: without one, its schema is the option.
    for group, options in (("data", FORMATS), ("model", models), ("coupling", transformers)):
        for name in options:
            if not (CONF_DIR / group / f"{name}.yaml").is_file():
                cs.store(group=group, name=name, node=cs.load(f"schema/{group}/{name}.yaml").node)
    _registered.add("")


def compose(config: str, overrides: list[str] | None = None) -> DictConfig:
    """Compose a primary config the way the CLI does, for in-process use (tests, notebooks).

    Example:
        >>> compose("train", ["model=dgp", "trainer.epochs=3"]).trainer.epochs
        3
    """
    from hydra import compose as hydra_compose
    from hydra import initialize_config_dir

    register(config)
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        return hydra_compose(config_name=config, overrides=list(overrides or []))
