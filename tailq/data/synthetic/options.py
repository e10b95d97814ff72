"""The ``data=synthetic`` config schema: known-truth recordings generated into the cache."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from tailq.data.options import SampleFilters
from tailq.data.synthetic.writers import writer_names
from tailq.validate import at_least, between, one_of, positive, rule

__all__ = ["generated_format", "SyntheticDataConfig"]


def generated_format(value: Any) -> str | None:
    """A format the known-truth generator has a writer for (by name: the writers import
    pandas and the format readers, so a schema module must not)."""
    return one_of(*writer_names())(value)


@dataclass
class SyntheticDataConfig(SampleFilters):
    """Known-truth recordings generated into the cache, in any format with a writer."""

    kind: str = "synthetic"
    format: str = field(default="highd", metadata=rule(generated_format))
    frame_rate: int | None = field(  # Hz; null = the format's usual rate (highD 25, NGSIM 10)
        default=None, metadata=rule(at_least(1))
    )
    recordings: int = field(default=4, metadata=rule(between(1, 99)))  # generated recordings
    duration: float = field(default=300, metadata=rule(positive))  # s per recording
    seed: int = 0  # generated files are cached by (recordings, duration, seed, format, rate)
