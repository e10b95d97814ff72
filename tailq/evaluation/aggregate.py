"""Per-vehicle sums of row statistics, and the metrics.json entries they give with bootstrap CIs."""

from __future__ import annotations

import itertools
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from tailq.data.dataset import Prepared
from tailq.evaluation.metrics import block_sums, bootstrap_ratio
from tailq.evaluation.plan import Method, Plan, Settings, baseline_index, level_key
from tailq.models.base import level_index

if TYPE_CHECKING:
    from tailq.evaluation.oracle import OracleScore

__all__ = ["VehicleBlocks", "VehicleSums", "BootstrapColumns", "method_entry", "differences"]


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
        >>> boot, out = BootstrapColumns(), {}
        >>> boot.add(np.array([1.0, 3.0]), np.array([1.0, 1.0]), out, "0.5")
        >>> boot.run(Settings(bootstrap_n=0), np.arange(2))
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
        est, lo, hi = bootstrap_ratio(num, den, settings.bootstrap_n, settings.bootstrap_ci,
                                      settings.bootstrap_seed, settings.bootstrap_method)
        for k, (_, _, put) in enumerate(self.cols):
            put(float(est[k]), float(lo[k]), float(hi[k]))


def method_entry(method: Method, plan: Plan, store: VehicleSums, v: int, n: np.ndarray,
                 prepared: Prepared, boot: BootstrapColumns,
                 oracle: OracleScore | None, excluded: int = 0) -> dict:
    """One method's entry of metrics.json (``docs/metrics.md``); its ``{value, ci}`` items are
    filled by ``boot.run``.

    Arguments:
        method: The method; its summary gives ``model``, ``coupling`` and ``table_rank``.
        plan: The levels it was scored at.
        store: Its per-vehicle sums (``pin``, ``cov``, ``cross``, ``in``, ``width``, ``crps``,
            ``qerr``), each (V, ...).
        v: The number of vehicles.
        n: The rows scored per vehicle, (V,).
        prepared: The dataset scored.
        boot: Where the ratios to resample are scheduled.
        oracle: The oracle's sums, for the ratio, or None.
        excluded: The override rows left out of every metric.
    """
    actions, total = prepared.action_names, n.sum()
    pin, cov = store.get("pin", v), store.get("cov", v)  # (V, L, D)
    summary = method.summary
    entry: dict[str, Any] = {
        "name": method.name, "run": None if method.run is None else str(method.run),
        "variant": summary.get("variant"),  # None as trained, "GPD" or "conformal"
        "model": summary.get("model", getattr(method.model, "kind", None)),
        "coupling": summary.get("coupling"),
        # runs trained before the summary recorded it: the loaded model knows it
        "table_rank": summary.get("table_rank", getattr(method.model, "table_rank", None)),
        "feature_set": prepared.feature_set, "dataset": str(prepared.path.resolve()),
        "fingerprint": prepared.fingerprint, "actions": actions,
        "rows": int(total), "rows_excluded": excluded, "vehicles": v, "levels": plan.levels,
        "note": plan.note,
        "pinball": {}, "pinball_per_dim": {a: {} for a in actions},
        "coverage": {}, "coverage_per_dim": {a: {} for a in actions}, "intervals": {},
        "crossing_rate": store.get("cross", v).sum() / total,
        "crps": None, "oracle_ratio": None, "quantile_error": None,
        "quantile_error_per_dim": None,
    }
    for i, alpha in enumerate(plan.levels):
        key = level_key(alpha)
        boot.add(pin[:, i].mean(-1), n, entry["pinball"], key)
        c = cov[:, i].sum(0) / total  # (D,)
        entry["coverage"][key] = {"value": c.mean(), "error": c.mean() - alpha}
        for j, name in enumerate(actions):
            if len(actions) > 1:
                boot.add(pin[:, i, j], n, entry["pinball_per_dim"][name], key)
            entry["coverage_per_dim"][name][key] = {"value": c[j], "error": c[j] - alpha}
    if len(actions) == 1:
        entry["pinball_per_dim"][actions[0]] = entry["pinball"]  # same dict: filled once
    if plan.intervals:
        inside, width = store.get("in", v).sum(0) / total, store.get("width", v).sum(0) / total
        for k, (label, (lo, hi)) in enumerate(plan.intervals.items()):
            entry["intervals"][label] = {
                "lo": lo, "hi": hi, "nominal": hi - lo, "coverage": inside[k].mean(),
                "width": width[k].mean(),
                "per_dim": {a: {"coverage": inside[k, j], "width": width[k, j]}
                            for j, a in enumerate(actions)}}
    if plan.grid:
        crps = store.get("crps", v)  # (V, D)
        entry["crps"] = {"grid": plan.grid, "per_dim": {}}
        boot.add(crps.mean(-1), n, entry["crps"])
        for j, name in enumerate(actions):
            boot.add(crps[:, j], n, entry["crps"]["per_dim"], name)
    if oracle is not None:
        qerr = store.get("qerr", v)  # (V, L, D)
        entry["oracle_ratio"], entry["quantile_error"] = {}, {}
        entry["quantile_error_per_dim"] = {a: {} for a in actions}
        for i, alpha in enumerate(plan.levels):
            key = level_key(alpha)
            boot.add(pin[:, i].mean(-1), oracle.pinball_sums(alpha, v),
                     entry["oracle_ratio"], key)
            boot.add(qerr[:, i].mean(-1), n, entry["quantile_error"], key)
            for j, name in enumerate(actions):
                if len(actions) > 1:
                    boot.add(qerr[:, i, j], n, entry["quantile_error_per_dim"][name], key)
        if len(actions) == 1:
            entry["quantile_error_per_dim"][actions[0]] = entry["quantile_error"]
    return entry


def differences(methods: Sequence[Method], plans: Sequence[Plan], sums: Sequence[VehicleSums],
                v: int, n: np.ndarray, baseline: str | None,
                boot: BootstrapColumns) -> list[dict]:
    """Paired differences ``a - b`` on the same rows (negative: ``a`` is better): every pair,
    or each method against ``baseline`` (a display name or run dir)."""
    names = [m.name for m in methods]
    if baseline is not None:
        base = baseline_index(methods, baseline)
        pairs = [(i, base) for i in range(len(methods)) if i != base] if base is not None else []
    else:
        pairs = list(itertools.combinations(range(len(methods)), 2))
    out = []
    for i, k in pairs:
        diff: dict[str, Any] = {"a": names[i], "b": names[k], "pinball": {}, "crps": None}
        pin_i, pin_k = sums[i].get("pin", v), sums[k].get("pin", v)
        for li, alpha in enumerate(plans[i].levels):
            lk = level_index(alpha, plans[k].levels)
            if lk is not None:
                boot.add(pin_i[:, li].mean(-1) - pin_k[:, lk].mean(-1), n, diff["pinball"],
                         level_key(alpha))
        if plans[i].grid and plans[k].grid == plans[i].grid:
            boot.add(sums[i].get("crps", v).mean(-1) - sums[k].get("crps", v).mean(-1), n,
                     diff, "crps")
        out.append(diff)
    return out
