"""Streaming scores of quantile models on a prepared split, with vehicle-bootstrap CIs."""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow.parquet as pq
import torch
from omegaconf import DictConfig

from tailq import metrics as M
from tailq.data.dataset import Prepared
from tailq.device import resolve_device
from tailq.errors import TailqError
from tailq.models.base import PAPER_LEVELS
from tailq.progress import progress

__all__ = ["level_key", "Settings", "Method", "score_dataset", "baseline_index"]


def level_key(alpha: float) -> str:
    """The JSON key of a level, as in ``summary.json``: ``0.001 -> "0.001"``."""
    return f"{alpha:g}"


@dataclass
class Settings:
    """What to compute; the defaults of ``tailq evaluate`` (:mod:`tailq.config`)."""

    levels: list[float] = field(default_factory=lambda: list(PAPER_LEVELS))
    intervals: dict[str, tuple[float, float]] = field(default_factory=lambda: {
        "98%": (0.01, 0.99), "90%": (0.05, 0.95), "50%": (0.25, 0.75)})
    crps_grid: int = 99
    subset: str = "test"
    batch_rows: int = 32_768
    device: str = "cpu"
    bootstrap_n: int = 200
    bootstrap_ci: float = 0.95
    bootstrap_seed: int = 0
    bootstrap_method: str = "multinomial"
    baseline: str | None = None
    progress: bool = False

    @classmethod
    def from_config(cls, cfg: DictConfig) -> Settings:
        levels = sorted({float(x) for x in cfg.levels})
        intervals = {str(k): (float(v[0]), float(v[1])) for k, v in cfg.intervals.items()}
        for alpha in levels + [x for pair in intervals.values() for x in pair]:
            if not 0.0 < alpha < 1.0:
                raise TailqError(f"quantile levels must lie inside (0, 1), got {alpha}")
        if any(lo >= hi for lo, hi in intervals.values()):
            raise TailqError(f"intervals need lo < hi, got {intervals}")
        if not 0.0 < float(cfg.bootstrap.ci) < 1.0 or int(cfg.bootstrap.n) < 0:
            raise TailqError("bootstrap needs n >= 0 and 0 < ci < 1")
        return cls(
            levels=levels, intervals=intervals, crps_grid=int(cfg.crps_grid),
            subset=str(cfg.subset), batch_rows=int(cfg.batch_rows),
            device=str(resolve_device(cfg.device)),
            bootstrap_n=int(cfg.bootstrap.n), bootstrap_ci=float(cfg.bootstrap.ci),
            bootstrap_seed=int(cfg.bootstrap.seed), bootstrap_method=str(cfg.bootstrap.method),
            baseline=None if cfg.baseline is None else str(cfg.baseline),
            progress=bool(cfg.progress),
        )


@dataclass
class Method:
    """A model to score: its display name, run directory and training summary."""

    name: str
    model: Any  # the model interface of docs/architecture.md, or any stand-in with quantiles()
    run: Path | None = None
    summary: dict = field(default_factory=dict)


def _fixed_levels(model: Any) -> list[float] | None:
    """The only levels a model can predict (QR), or None when any level is allowed."""
    levels = getattr(model, "levels", None)
    if levels is None:
        return None
    return [float(x) for x in torch.as_tensor(levels).reshape(-1).tolist()]


def _among(alpha: float, levels: Sequence[float]) -> bool:
    # QR keeps its levels in float32: 0.95 comes back as 0.949999988
    return any(math.isclose(alpha, x, rel_tol=0.0, abs_tol=1e-6) for x in levels)


@dataclass
class _Plan:
    """The levels one method is asked for, in the order of its single quantiles() call."""

    levels: list[float]  # scored levels, sorted
    intervals: dict[str, tuple[float, float]]
    sorted_alphas: list[float]  # levels and interval ends, sorted: crossing is judged here
    grid: int  # CRPS grid size, 0 when the model cannot give it
    note: str | None

    @classmethod
    def of(cls, model: Any, settings: Settings) -> _Plan:
        fixed = _fixed_levels(model)
        if fixed is None:
            levels, intervals, grid, note = settings.levels, settings.intervals, \
                settings.crps_grid, None
        else:
            levels = [x for x in settings.levels if _among(x, fixed)]
            intervals = {k: v for k, v in settings.intervals.items()
                         if _among(v[0], fixed) and _among(v[1], fixed)}
            skipped = [x for x in settings.levels if x not in levels]
            note = (f"{getattr(model, 'kind', 'model')} predicts only its trained levels "
                    f"{fixed}; scored at those among the configured levels"
                    + (f" (not at {skipped})" if skipped else "")
                    + "; no CRPS (a dense level grid is needed)")
            grid = 0
        if not levels:
            raise TailqError(f"no configured level {settings.levels} is among the model's"
                             f" trained levels {fixed}")
        ends = [x for pair in intervals.values() for x in pair]
        sorted_alphas = sorted(set(levels) | set(ends))
        return cls(levels, intervals, sorted_alphas, grid, note)

    def alphas(self) -> np.ndarray:
        return np.concatenate([self.sorted_alphas, M.crps_grid(self.grid)])

    def index(self, alpha: float) -> int:
        return next(i for i, x in enumerate(self.sorted_alphas) if math.isclose(x, alpha))


@dataclass
class _Blocks:
    """The vehicles of one batch: their global indices and each row's position among them."""

    ids: np.ndarray  # (B,) global vehicle indices present in the batch
    local: np.ndarray  # (N,) each row's index into ids
    total: int  # vehicles seen so far

    @classmethod
    def of(cls, rows: np.ndarray, total: int) -> _Blocks:
        ids, local = np.unique(rows, return_inverse=True)
        return cls(ids, local.reshape(-1), total)


class _Sums:
    """Per-vehicle sums of named row statistics, growing with the vehicle index."""

    def __init__(self) -> None:
        self.arrays: dict[str, np.ndarray] = {}

    def add(self, name: str, values: np.ndarray, blocks: _Blocks) -> None:
        # Summing per batch vehicle first keeps the work proportional to the batch.
        sums = M.block_sums(values, blocks.local, len(blocks.ids))  # (B, ...)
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


def _tensor(x: np.ndarray, dtype: torch.dtype, device: str) -> torch.Tensor:
    return torch.as_tensor(x, dtype=dtype, device=device)


def _model_dtype(model: Any) -> torch.dtype:
    for t in itertools.chain(getattr(model, "parameters", list)(),
                             getattr(model, "buffers", list)()):
        if t.is_floating_point():
            return t.dtype
    return torch.float32


def score_dataset(
    prepared: Prepared, methods: Sequence[Method], settings: Settings, oracle: Any = None,
) -> tuple[list[dict], dict | None, list[dict]]:
    """Score ``methods`` on one prepared dataset in one streaming pass over its split.

    Arguments:
        prepared: The dataset; its ``settings.subset`` split is read in ``batch_rows`` batches.
        methods: The models, all taking this dataset's features.
        settings: Levels, intervals, CRPS grid and bootstrap settings.
        oracle: An object with ``quantiles(features, alphas, a_cond, feature_set)`` giving the
            exact quantiles (N, L, D), or None. Rows flagged ``override`` are excluded from
            both the oracle's and the models' losses in the ratio.

    Returns:
        The method entries, the oracle entry (or None) and the paired differences, as in
        ``docs/metrics.md``.
    """
    features, actions = prepared.feature_names, prepared.action_names
    d = len(actions)
    plans = [_Plan.of(m.model, settings) for m in methods]
    index, sums, oracle_sums = M.VehicleIndex(), [_Sums() for _ in methods], _Sums()
    columns = ["recording_id", "vehicle_id", *features, *actions]
    path = prepared.split_path(settings.subset)
    has_override = "override" in pq.ParquetFile(path).schema_arrow.names
    n_rows = pq.ParquetFile(path).metadata.num_rows
    if n_rows == 0:
        raise TailqError(f"{path}: the {settings.subset} split is empty")
    dtypes = [_model_dtype(m.model) for m in methods]

    with progress(f"evaluate {prepared.path.name}", total=n_rows, unit="rows",
                  enabled=bool(settings.progress)) as bar, torch.no_grad():
        for frame in prepared.batches(settings.subset, settings.batch_rows,
                                      columns + (["override"] if has_override else [])):
            blocks = _Blocks.of(index(frame["recording_id"].to_numpy(),
                                      frame["vehicle_id"].to_numpy()), len(index))

            s = frame[features].to_numpy(np.float64, copy=True)  # (N, F), writable for torch
            a = frame[actions].to_numpy(np.float64, copy=True)  # (N, D) m/s²
            clean = ~frame["override"].to_numpy(bool) if has_override else np.ones(len(s), bool)
            oracle_sums.add("n", np.ones(len(s)), blocks)
            if oracle is not None:
                q_o = np.asarray(oracle.quantiles(s, np.asarray(settings.levels), a,
                                                  prepared.feature_set))  # (N, L, D)
                oracle_sums.add("n_clean", clean.astype(float), blocks)
                oracle_sums.add("pin", M.pinball(a, q_o, settings.levels) * clean[:, None, None],
                                blocks)
                oracle_sums.add("cov", M.covered(a, q_o) & clean[:, None, None], blocks)
            for method, plan, store, dtype in zip(methods, plans, sums, dtypes, strict=True):
                q = method.model.quantiles(
                    _tensor(s, dtype, settings.device), _tensor(plan.alphas(), dtype,
                                                                settings.device),
                    _tensor(a, dtype, settings.device) if d > 1 else None)
                q = q.double().cpu().numpy()  # (N, A, D) m/s²
                q_lv = q[:, [plan.index(x) for x in plan.levels]]  # (N, L, D)
                pin = M.pinball(a, q_lv, plan.levels)
                store.add("pin", pin, blocks)
                store.add("cov", M.covered(a, q_lv), blocks)
                store.add("cross", M.crossing(q[:, : len(plan.sorted_alphas)]), blocks)
                if plan.intervals:
                    lo = q[:, [plan.index(p[0]) for p in plan.intervals.values()]]  # (N, K, D)
                    hi = q[:, [plan.index(p[1]) for p in plan.intervals.values()]]
                    inside, width = M.interval_hits(a, lo, hi)
                    store.add("in", inside, blocks)
                    store.add("width", width, blocks)
                if plan.grid:
                    store.add("crps", M.crps_from_quantiles(a, q[:, len(plan.sorted_alphas):]),
                              blocks)
                if oracle is not None:
                    store.add("pin_clean", pin * clean[:, None, None], blocks)
            bar.advance(len(s))

    v = len(index)
    n = oracle_sums.get("n", v)  # (V,) rows per vehicle
    boot = _Boot()
    entries = []
    for method, plan, store in zip(methods, plans, sums, strict=True):
        entries.append(_method_entry(method, plan, store, v, n, prepared, settings, boot,
                                     oracle_sums if oracle is not None else None))
    oracle_entry = None
    if oracle is not None:
        oracle_entry = _oracle_entry(oracle_sums, v, prepared, settings, boot)
    diffs = _differences(methods, plans, sums, v, n, settings, boot)
    boot.run(settings, index.order())
    return entries, oracle_entry, diffs


class _Boot:
    """Bootstrap columns collected from every entry and resampled together (shared weights)."""

    def __init__(self) -> None:
        self.cols: list[tuple[np.ndarray, np.ndarray, Callable[[float, float, float], None]]] = []

    def add(self, num: np.ndarray, den: np.ndarray, sink: dict, key: str | None = None) -> None:
        """Schedule ``sink[key] = {"value", "ci"}`` (``sink`` itself when ``key`` is None) for the
        ratio of per-vehicle sums ``num / den``, each (V,)."""
        def put(est: float, lo: float, hi: float) -> None:
            value = {"value": _num(est), "ci": [_num(lo), _num(hi)]}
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
        est, lo, hi = M.bootstrap_ratio(num, den, settings.bootstrap_n, settings.bootstrap_ci,
                                        settings.bootstrap_seed, settings.bootstrap_method)
        for k, (_, _, put) in enumerate(self.cols):
            put(float(est[k]), float(lo[k]), float(hi[k]))


def _num(x: float) -> float | None:
    return None if x is None or not math.isfinite(x) else float(x)


def _method_entry(method: Method, plan: _Plan, store: _Sums, v: int, n: np.ndarray,
                  prepared: Prepared, settings: Settings, boot: _Boot,
                  oracle_sums: _Sums | None) -> dict:
    actions, total = prepared.action_names, n.sum()
    pin, cov = store.get("pin", v), store.get("cov", v)  # (V, L, D)
    entry: dict[str, Any] = {
        "name": method.name, "run": None if method.run is None else str(method.run),
        "model": method.summary.get("model", getattr(method.model, "kind", None)),
        "coupling": method.summary.get("coupling"),
        "feature_set": prepared.feature_set, "dataset": str(prepared.path.resolve()),
        "fingerprint": prepared.fingerprint, "actions": actions,
        "rows": int(total), "vehicles": v, "levels": plan.levels, "note": plan.note,
        "pinball": {}, "pinball_per_dim": {a: {} for a in actions},
        "coverage": {}, "coverage_per_dim": {a: {} for a in actions}, "intervals": {},
        "crossing_rate": _num(store.get("cross", v).sum() / total),
        "crps": None, "oracle_ratio": None,
    }
    for i, alpha in enumerate(plan.levels):
        key = level_key(alpha)
        boot.add(pin[:, i].mean(-1), n, entry["pinball"], key)
        c = cov[:, i].sum(0) / total  # (D,)
        entry["coverage"][key] = {"value": _num(c.mean()), "error": _num(c.mean() - alpha)}
        for j, name in enumerate(actions):
            if len(actions) > 1:
                boot.add(pin[:, i, j], n, entry["pinball_per_dim"][name], key)
            entry["coverage_per_dim"][name][key] = {"value": _num(c[j]),
                                                    "error": _num(c[j] - alpha)}
    if len(actions) == 1:
        entry["pinball_per_dim"][actions[0]] = entry["pinball"]  # same dict: filled once
    if plan.intervals:
        inside, width = store.get("in", v).sum(0) / total, store.get("width", v).sum(0) / total
        for k, (label, (lo, hi)) in enumerate(plan.intervals.items()):
            entry["intervals"][label] = {
                "lo": lo, "hi": hi, "nominal": hi - lo, "coverage": _num(inside[k].mean()),
                "width": _num(width[k].mean()),
                "per_dim": {a: {"coverage": _num(inside[k, j]), "width": _num(width[k, j])}
                            for j, a in enumerate(actions)}}
    if plan.grid:
        crps = store.get("crps", v)  # (V, D)
        entry["crps"] = {"grid": plan.grid, "per_dim": {}}
        boot.add(crps.mean(-1), n, entry["crps"])
        for j, name in enumerate(actions):
            boot.add(crps[:, j], n, entry["crps"]["per_dim"], name)
    if oracle_sums is not None:
        o_pin = oracle_sums.get("pin", v)  # (V, L_all, D)
        clean = store.get("pin_clean", v)  # (V, L, D)
        entry["oracle_ratio"] = {}
        for i, alpha in enumerate(plan.levels):
            o = next(k for k, x in enumerate(settings.levels) if math.isclose(x, alpha))
            boot.add(clean[:, i].mean(-1), o_pin[:, o].mean(-1), entry["oracle_ratio"],
                     level_key(alpha))
    return entry


def _oracle_entry(sums: _Sums, v: int, prepared: Prepared, settings: Settings,
                  boot: _Boot) -> dict:
    actions, n_clean = prepared.action_names, sums.get("n_clean", v)
    rows = int(sums.get("n", v).sum())
    pin, cov = sums.get("pin", v), sums.get("cov", v).sum(0) / n_clean.sum()
    entry: dict[str, Any] = {
        "name": "oracle", "generator": (prepared.manifest.get("oracle") or {}).get("generator"),
        "feature_set": prepared.feature_set, "dataset": str(prepared.path.resolve()),
        "fingerprint": prepared.fingerprint, "actions": actions, "levels": settings.levels,
        "rows": int(n_clean.sum()), "rows_excluded": rows - int(n_clean.sum()),
        "pinball": {}, "pinball_per_dim": {a: {} for a in actions}, "coverage": {},
        "coverage_per_dim": {a: {} for a in actions},
    }
    for i, alpha in enumerate(settings.levels):
        key = level_key(alpha)
        boot.add(pin[:, i].mean(-1), n_clean, entry["pinball"], key)
        entry["coverage"][key] = {"value": _num(cov[i].mean()),
                                  "error": _num(cov[i].mean() - alpha)}
        for j, name in enumerate(actions):
            boot.add(pin[:, i, j], n_clean, entry["pinball_per_dim"][name], key)
            entry["coverage_per_dim"][name][key] = {"value": _num(cov[i, j]),
                                                    "error": _num(cov[i, j] - alpha)}
    return entry


def _differences(methods: Sequence[Method], plans: Sequence[_Plan], sums: Sequence[_Sums],
                 v: int, n: np.ndarray, settings: Settings, boot: _Boot) -> list[dict]:
    """Paired differences ``a - b`` on the same rows (negative: ``a`` is better)."""
    names = [m.name for m in methods]
    if settings.baseline is not None:
        base = baseline_index(methods, settings.baseline)
        pairs = [(i, base) for i in range(len(methods)) if i != base] if base is not None else []
    else:
        pairs = list(itertools.combinations(range(len(methods)), 2))
    out = []
    for i, k in pairs:
        common = [x for x in plans[i].levels if _among(x, plans[k].levels)]
        diff: dict[str, Any] = {"a": names[i], "b": names[k], "pinball": {}, "crps": None}
        pin_i, pin_k = sums[i].get("pin", v), sums[k].get("pin", v)
        for alpha in common:
            li, lk = plans[i].levels.index(alpha), plans[k].levels.index(
                next(x for x in plans[k].levels if math.isclose(x, alpha)))
            boot.add(pin_i[:, li].mean(-1) - pin_k[:, lk].mean(-1), n, diff["pinball"],
                     level_key(alpha))
        if plans[i].grid and plans[k].grid == plans[i].grid:
            boot.add(sums[i].get("crps", v).mean(-1) - sums[k].get("crps", v).mean(-1), n,
                     diff, "crps")
        out.append(diff)
    return out


def baseline_index(methods: Sequence[Method], baseline: str) -> int | None:
    for i, m in enumerate(methods):
        if m.name == baseline or (m.run is not None and (
                str(m.run) == baseline or m.run == Path(baseline).resolve())):
            return i
    return None
