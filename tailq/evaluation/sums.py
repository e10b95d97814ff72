"""Accumulation primitives of the scoring: per-vehicle sums of row statistics, and the ratios of
sums resampled together by the vehicle bootstrap."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from tailq.evaluation.metrics import block_sums, bootstrap_ratio
from tailq.evaluation.plan import Settings

__all__ = ["VehicleBlocks", "VehicleSums", "BootstrapColumns"]


@dataclass
class VehicleBlocks:
    """The vehicles of one batch: their global indices and each row's position among them.

    Example:
        >>> blocks = VehicleBlocks.of(np.array([4, 2, 4]), total=5)
        >>> blocks.ids.tolist(), blocks.local.tolist()
        ([2, 4], [1, 0, 1])
    """

    ids: np.ndarray  # (B,) global vehicle indices present in the batch
    local: np.ndarray  # (N,) each row's index into ids
    total: int  # vehicles seen so far

    @classmethod
    def of(cls, rows: np.ndarray, total: int) -> VehicleBlocks:
        ids, local = np.unique(rows, return_inverse=True)
        return cls(ids, local.reshape(-1), total)


class VehicleSums:
    """Per-vehicle sums of named row statistics, growing with the vehicle index.

    Example:
        >>> sums = VehicleSums()
        >>> sums.add("n", np.ones(3), VehicleBlocks.of(np.array([0, 1, 1]), total=2))
        >>> sums.add("n", np.ones(1), VehicleBlocks.of(np.array([2]), total=3))
        >>> sums.get("n", 3).tolist()
        [1.0, 2.0, 1.0]
    """

    def __init__(self) -> None:
        self.arrays: dict[str, np.ndarray] = {}

    def add(self, name: str, values: np.ndarray, blocks: VehicleBlocks) -> None:
        # Summing per batch vehicle first keeps the work proportional to the batch.
        sums = block_sums(values, blocks.local, len(blocks.ids))  # (B, ...)
        arr = self.arrays.get(name)
        if arr is None or arr.shape[0] < blocks.total:
            size = max(blocks.total, 2 * (0 if arr is None else arr.shape[0]))
            grown = np.zeros((size, *sums.shape[1:]))
            if arr is not None:
                grown[: arr.shape[0]] = arr
            self.arrays[name] = arr = grown
        arr[blocks.ids] += sums

    def get(self, name: str, n_blocks: int) -> np.ndarray:
        return self.arrays[name][:n_blocks]


class BootstrapColumns:
    """Ratios of per-vehicle sums collected from every entry of a dataset, then resampled
    together: all share the same vehicle weights, so their CIs are jointly consistent.

    Example:
        >>> from tailq.evaluation.options import BootstrapConfig
        >>> boot, out = BootstrapColumns(), {}
        >>> boot.add(np.array([1.0, 3.0]), np.array([1.0, 1.0]), out, "0.5")
        >>> boot.run(Settings(bootstrap=BootstrapConfig(n=0)), np.arange(2))
        >>> out["0.5"]["value"]
        2.0
    """

    def __init__(self) -> None:
        self.cols: list[tuple[np.ndarray, np.ndarray, Callable[[float, float, float], None]]] = []

    def add(self, num: np.ndarray, den: np.ndarray, sink: dict, key: str | None = None) -> None:
        """Schedule ``sink[key] = {"value", "ci"}`` (``sink`` itself when ``key`` is None) for the
        ratio of per-vehicle sums ``num / den``, each (V,)."""

        def put(est: float, lo: float, hi: float) -> None:
            value = {"value": est, "ci": [lo, hi]}
            if key is None:
                sink.update(value)
            else:
                sink[key] = value

        self.cols.append((num, den, put))

    def run(self, settings: Settings, order: np.ndarray) -> None:
        """Resample the vehicles, taken in ``order`` (sorted by key: batch-size invariant)."""
        if not self.cols:
            return
        num = np.stack([c[0] for c in self.cols], axis=1)[order]  # (V, K)
        den = np.stack([c[1] for c in self.cols], axis=1)[order]
        est, lo, hi = bootstrap_ratio(
            num,
            den,
            settings.bootstrap.n,
            settings.bootstrap.ci,
            settings.bootstrap.seed,
            settings.bootstrap.method,
        )
        for k, (_, _, put) in enumerate(self.cols):
            put(float(est[k]), float(lo[k]), float(hi[k]))
