"""The ``data`` config group's shared keys: the sample filters, and a directory of recordings."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

from omegaconf import MISSING, DictConfig

from tailq.validate import at_least, positive, rule

__all__ = ["SampleFilters", "FilesConfig"]


@dataclass
class SampleFilters:
    """Which following rows become samples: the schema every ``data`` option starts from (the
    base of :class:`FilesConfig` and of the known-truth source's), and, built by
    :meth:`from_config`, what the sample extraction reads.

    ``drop_overrides``: rows where the known-truth generator overrode its own model (collision
    avoidance, lane keeping, scripted lane changes) are artefacts of the generator, outside the
    law its oracle describes: kept out of train and val (the test split keeps them, and the
    oracle ratio skips them). Real data carries no such flags, so this changes nothing there.
    """

    classes: tuple[str, ...] = ("Car", "Truck")
    min_follow_s: float = field(default=2.0, metadata=rule(at_least(0)))  # s
    thw_min: float = field(default=0.0, metadata=rule(at_least(0)))  # s
    thw_max: float = field(default=10.0, metadata=rule(positive))  # s
    lane_change_margin_s: float = field(default=1.0, metadata=rule(at_least(0)))  # s
    stride: int = field(default=5, metadata=rule(at_least(1)))  # frames
    action_offset: int = field(default=0, metadata=rule(at_least(0)))  # frames
    drop_overrides: bool = True  # known-truth: train/val only

    @classmethod
    def from_config(cls, cfg) -> SampleFilters:
        """The filters of a ``data`` config node (its other keys are ignored), each field
        converted to its default's type (the config's list of classes to a tuple)."""
        return cls(**{f.name: type(f.default)(cfg[f.name]) for f in dataclasses.fields(cls)})

    @staticmethod
    def cross_check(node: DictConfig) -> list[tuple[str, str]]:
        if node.thw_max <= node.thw_min:
            return [("thw_max", f"must be above {{prefix}}thw_min={node.thw_min}")]
        return []


def _recording_ids(value: Any) -> str | None:
    if not len(value):
        return "must name at least one recording id (or null for all)"
    if any(int(v) < 1 for v in value):
        return "recording ids are >= 1"
    return None


@dataclass
class FilesConfig(SampleFilters):
    """A directory of recordings in one format (``kind``): the base of every format's schema."""

    kind: str = MISSING  # the format's name
    root: str | None = None  # the directory holding the recordings
    recordings: list[int] | None = field(  # null = every recording found in root
        default=None, metadata=rule(_recording_ids)
    )
