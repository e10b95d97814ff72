"""The evaluation's light config: :class:`Settings` (what to compute), readable without torch."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from omegaconf import DictConfig, OmegaConf

from tailq.evaluation.figure_formats import check_figures, figures_default
from tailq.models.options import PAPER_LEVELS, QuantilesConfig
from tailq.runs import PathsConfig
from tailq.validate import at_least, between, levels, one_of, rule

__all__ = ["Settings", "BootstrapConfig", "interval_pairs"]


@dataclass
class BootstrapConfig:
    # resamples of vehicles; 0 disables the CIs
    n: int = field(default=200, metadata=rule(at_least(0)))
    ci: float = field(
        default=0.95,
        metadata=rule(  # percentile interval level
            between(0, 1, open_lo=True, open_hi=True)
        ),
    )
    seed: int = 0
    method: str = field(default="multinomial", metadata=rule(one_of("multinomial", "poisson")))


def interval_pairs(value: Any) -> str | None:
    for name, pair in value.items():
        if len(pair) != 2 or levels(pair) or not pair[0] < pair[1]:
            return f"{name} must be a pair [lo, hi] of levels with 0 < lo < hi < 1"
    return None


@dataclass
class Settings:
    """How evaluate and report score runs: the schema of the keys they share (the base of
    ``EvaluateConfig`` and ``ReportConfig`` in :mod:`tailq.config`), and, built by
    :meth:`from_config`, what the scoring code reads.

    Example:
        >>> Settings().intervals["90%"], Settings().crps_grid, Settings().bootstrap.n
        ([0.05, 0.95], 99, 200)
    """

    paths: PathsConfig = field(default_factory=PathsConfig)
    dataset: str | None = None  # score on this prepared dataset instead of each run's own
    subset: str = field(default="test", metadata=rule(one_of("train", "val", "test")))
    baseline: str | None = None  # a run dir or display name: differences are vs it
    quantiles: QuantilesConfig = field(default_factory=QuantilesConfig)  # the levels preset
    # the levels scored (default: the quantiles preset's)
    levels: list[float] = field(default_factory=lambda: list(PAPER_LEVELS), metadata=rule(levels))
    intervals: dict[str, list[float]] = field(  # central intervals from these quantile pairs
        default_factory=lambda: {"98%": [0.01, 0.99], "90%": [0.05, 0.95], "50%": [0.25, 0.75]},
        metadata=rule(interval_pairs),
    )
    # midpoint levels of the CRPS estimate; 0 disables it
    crps_grid: int = field(default=99, metadata=rule(at_least(0)))
    bootstrap: BootstrapConfig = field(default_factory=BootstrapConfig)
    # test rows per model call: bounds memory
    batch_rows: int = field(default=32_768, metadata=rule(at_least(1)))
    device: str = "cpu"  # auto | cpu | cuda | cuda:N | mps
    # torch intra-op threads: a model call on a few rows is ~40x slower with torch's default
    # (one per core) than with one; more help large batches on idle cores
    threads: int = field(default=1, metadata=rule(at_least(1)))
    # false: none; {formats: [png, pdf, svg]}: each figure in these formats
    figures: Any = field(default_factory=figures_default, metadata=rule(check_figures))
    progress: bool = True

    @classmethod
    def from_config(cls, cfg: DictConfig) -> Settings:
        """The typed object of an ``evaluate`` or ``report`` config (range-checked by
        :func:`tailq.validate.check` at the CLI), its levels sorted and its device resolved."""
        from tailq.device import resolve_device  # torch: only when a task starts

        settings = OmegaConf.to_object(cfg)
        settings.levels = sorted(settings.levels)
        settings.device = str(resolve_device(settings.device))
        return settings
