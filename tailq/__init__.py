"""tailq: learn the tail quantiles of driver behaviour from highD or NGSIM trajectories."""

from __future__ import annotations

from importlib.metadata import PackageNotFoundError, version
from typing import TYPE_CHECKING, Any

__all__ = ["__version__", "load", "Run"]

if TYPE_CHECKING:
    from tailq.api import Run, load

try:
    __version__ = version("tailq")  # the one version string: the package metadata's
except PackageNotFoundError:  # imported from a source tree that was never installed
    __version__ = "0+unknown"


def __getattr__(name: str) -> Any:
    """``tailq.load`` and ``tailq.Run`` import torch only when first used, so that ``import
    tailq`` (and ``tailq --help``) stays cheap."""
    if name in ("load", "Run"):
        from tailq import api

        return getattr(api, name)
    raise AttributeError(f"module 'tailq' has no attribute {name!r}")
